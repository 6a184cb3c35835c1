"""Measurement instruments (cider_pipeline.evaluate) on scenes whose answers are known exactly."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from cider_pipeline import evaluate as ev
from cider_pipeline import workspace as ws
from cider_pipeline.evaluate import (SparseReference, build_sparse_reference, eval_cloud, eval_depth,
                                     eval_depth_dense, eval_poses, robust_sim3, umeyama_sim3)
from cider_pipeline.geometry import Camera, look_at
from cider_pipeline.io import mvsnet
from cider_pipeline.io.images import write_image
from cider_pipeline.io.pfm import write_pfm
from cider_pipeline.utils import CiderError

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def rotation(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return cv2.Rodrigues(axis * np.radians(deg))[0]


S_TRUE, R_TRUE, T_TRUE = 2.5, rotation([1, 2, 3], 40), np.array([3.0, -1.0, 7.0])


# --- similarity ---------------------------------------------------------------------------------

def test_umeyama_recovers_a_similarity():
    X = np.random.default_rng(0).normal(size=(20, 3))
    s, R, t = umeyama_sim3(X, S_TRUE * X @ R_TRUE.T + T_TRUE)
    assert s == pytest.approx(S_TRUE, rel=1e-10)
    np.testing.assert_allclose(R, R_TRUE, atol=1e-10)
    np.testing.assert_allclose(t, T_TRUE, atol=1e-9)
    # a reflection is never returned
    s, R, t = umeyama_sim3(X, X * [1, 1, -1])
    assert np.linalg.det(R) == pytest.approx(1.0)


@pytest.mark.parametrize("thresh", [None, 0.05])
def test_robust_sim3_with_20_percent_outliers(thresh):
    rng = np.random.default_rng(1)
    n = 40
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    C = np.stack([4 * np.cos(a), 4 * np.sin(a), 0.5 * np.sin(3 * a)], 1)   # a ring of centres
    dst = S_TRUE * C @ R_TRUE.T + T_TRUE + rng.normal(0, 0.002, (n, 3))
    out = rng.choice(n, n // 5, replace=False)
    dst[out] += rng.normal(0, 3.0, (len(out), 3)) + 2.0
    s, R, t, inl = robust_sim3(C, dst, thresh=thresh)
    assert s == pytest.approx(S_TRUE, rel=1e-3)
    assert ev.angle_between_rotations(R, R_TRUE) < 0.05
    np.testing.assert_allclose(t, T_TRUE, atol=0.02)
    expected = np.ones(n, bool)
    expected[out] = False
    np.testing.assert_array_equal(inl, expected)
    # plain least squares is pulled off by the outliers
    s_ls, _, _ = umeyama_sim3(C, dst)
    assert abs(s_ls - S_TRUE) > 0.01
    # deterministic
    assert robust_sim3(C, dst, thresh=thresh)[0] == s


# --- poses --------------------------------------------------------------------------------------

def ring_cameras(n=12, W=64, H=48, dist=4.0, ext=".png"):
    f = 1.2 * W
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    cams = {}
    for i in range(n):
        a = 2 * np.pi * i / n
        R, t = look_at([dist * np.cos(a), dist * np.sin(a), 0.3 * np.sin(3 * a)], [0, 0, 0])
        cams[f"v{i:02d}{ext}"] = Camera(K, R, t, W, H, name=f"v{i:02d}{ext}")
    return cams


def to_other_frame(cam: Camera, s, Ra, ta, name=None) -> Camera:
    """The camera in the frame X_est with X_gt = s Ra X_est + ta (depths divided by s)."""
    return Camera(cam.K, cam.R @ Ra, (cam.R @ ta + cam.t) / s, cam.width, cam.height,
                  name=name or cam.name)


def test_eval_poses_finds_the_perturbed_camera():
    gt = ring_cameras()
    est = {}
    for n, c in gt.items():
        e = to_other_frame(c, S_TRUE, R_TRUE, T_TRUE, n.replace(".png", ".jpg"))
        est[e.name] = e
    bad = "v03.jpg"
    C = est[bad].center
    Rp = rotation([0.3, -1, 0.2], 7.0) @ est[bad].R       # rotated about its own centre
    est[bad] = Camera(est[bad].K, Rp, -Rp @ C, 64, 48, name=bad)
    del est["v07.jpg"]                                      # one camera not registered
    rep = eval_poses(est, gt)
    assert rep["registered"] == 11 and rep["total"] == 12
    assert rep["missing"] == ["v07.png"]
    assert rep["sim3"]["scale"] == pytest.approx(S_TRUE, rel=1e-9)
    for n, r in rep["per_camera"].items():
        assert r["gt_name"] == n.replace(".jpg", ".png")
        assert r["center_error"] < 1e-9
        if n == bad:
            assert r["rotation_error_deg"] == pytest.approx(7.0, abs=1e-6)
        else:
            assert r["rotation_error_deg"] < 1e-5
    assert rep["rotation_error_deg"]["max"] == pytest.approx(7.0, abs=1e-6)
    assert rep["scene_size"] == pytest.approx(4.0, rel=0.02)
    # pairs with the perturbed camera are off by up to 7 degrees, the others not at all
    rr = rep["relative_rotation_error_deg"]
    assert rr["max"] == pytest.approx(7.0, abs=1e-6) and rr["median"] < 1e-5
    import json
    json.dumps(rep)


def test_eval_poses_centre_error_is_relative_to_scene_size():
    gt = ring_cameras()
    est = {n: to_other_frame(c, 1.0, np.eye(3), np.zeros(3)) for n, c in gt.items()}
    # one centre moved by 0.4 (10 % of the ring radius), orientation kept
    c = est["v05.png"]
    C = c.center + np.array([0.0, 0.0, 0.4])
    est["v05.png"] = Camera(c.K, c.R, -c.R @ C, 64, 48)
    rep = eval_poses(est, gt)
    r = rep["per_camera"]["v05.png"]
    assert not r["inlier"]
    assert r["center_error"] == pytest.approx(0.4, rel=1e-6)
    assert r["center_error_rel"] == pytest.approx(0.4 / rep["scene_size"], rel=1e-9)
    assert rep["center_error"]["median"] < 1e-9


def test_eval_poses_needs_matching_names():
    gt = ring_cameras()
    est = {f"other{i}.png": c for i, c in enumerate(gt.values())}
    with pytest.raises(CiderError, match="match"):
        eval_poses(est, gt)


# --- depth ------------------------------------------------------------------------------------------

RADIUS = 1.0


def sphere_depth(cam: Camera, uv: np.ndarray) -> np.ndarray:
    """Depth along the optical axis of the unit sphere at pixels uv (..., 2); 0 where missed."""
    rays = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], -1) @ np.linalg.inv(cam.K).T @ cam.R
    C = cam.center
    a, b, c = np.sum(rays * rays, -1), rays @ C, C @ C - RADIUS ** 2
    disc = b * b - a * c
    return np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)


def make_workspace(root: Path, cams: list[Camera], depth_fn=lambda i, d: d, conf_fn=None):
    """A workspace of ``cams`` with analytic sphere depth maps at 1/4 resolution."""
    for sub in ("images", "cams", "depth"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    names = []
    for i, cam in enumerate(cams):
        names.append(cam.name)
        write_image(root / "images" / cam.name, np.full((cam.height, cam.width, 3), 128, np.uint8))
        mvsnet.write_cam(root / "cams" / mvsnet.cam_filename(i), cam.extrinsic, cam.K, 2.0, 6.0)
        dcam = cam.scaled(0.25)
        d = sphere_depth(dcam, dcam.pixel_grid()).astype(np.float32)
        p = ws.depth_paths(root, i)
        write_pfm(p["depth"], depth_fn(i, d).astype(np.float32))
        conf = np.ones_like(d) if conf_fn is None else conf_fn(i, d)
        write_pfm(p["conf"], conf.astype(np.float32))
        mvsnet.write_cam(p["cam"], dcam.extrinsic, dcam.K, 2.0, 6.0)
    (root / "image_names.txt").write_text("".join(n + "\n" for n in names))
    mvsnet.write_pair(root / "pair.txt", [[((i + 1) % len(cams), 1.0)] for i in range(len(cams))])


def sphere_reference(cams: list[Camera], scale: float = 1.0) -> SparseReference:
    """A reference whose observations sit on depth-map pixel centres (exact depths).

    ``scale``: the reference images are ``scale`` times the size of the workspace's.
    """
    obs, sizes = {}, {}
    for cam in cams:
        dcam = cam.scaled(0.25)
        uv_d = dcam.pixel_grid().reshape(-1, 2)
        uv_full = uv_d * 4 * scale
        d = sphere_depth(dcam, uv_d)
        hit = d > 0
        o = np.zeros((hit.sum(), 4))
        o[:, :2] = uv_full[hit]
        o[:, 2] = d[hit]
        obs[cam.name] = o
        sizes[cam.name] = (int(cam.width * scale), int(cam.height * scale))
    return SparseReference([c.name for c in cams], sizes, np.zeros((0, 3)), obs)


def depth_cams(n=6):
    return list(ring_cameras(n, W=160, H=120).values())


def test_eval_depth_perfect_maps(tmp_path):
    cams = depth_cams()
    make_workspace(tmp_path, cams)
    rep = eval_depth(tmp_path, sphere_reference(cams))
    o = rep["overall"]
    assert rep["views"] == 6 and o["count"] > 2000
    assert o["median_rel_error"] < 1e-6 and o["no_depth"] == 0
    assert o["within_0.5pct"] == 1.0
    # a reference made on images twice the size maps to the same pixels
    rep2 = eval_depth(tmp_path, sphere_reference(cams, scale=2.0))
    assert rep2["overall"]["within_0.5pct"] == 1.0
    # the pixel mapping matters: a reference that is off by one depth pixel is not perfect
    shifted = sphere_reference(cams)
    for o_ in shifted.obs.values():
        o_[:, 0] += 4.0
    assert eval_depth(tmp_path, shifted)["overall"]["within_0.5pct"] < 0.9


def test_eval_depth_noise_invalid_and_scale(tmp_path):
    cams = depth_cams()
    rng = np.random.default_rng(0)
    noise = {}

    def noisy(i, d):
        noise[i] = rng.uniform(-0.015, 0.015, d.shape)
        return d * (1 + noise[i])

    make_workspace(tmp_path / "noisy", cams, noisy)
    o = eval_depth(tmp_path / "noisy", sphere_reference(cams))["overall"]
    assert o["within_0.5pct"] == pytest.approx(1 / 3, abs=0.015)
    assert o["within_1pct"] == pytest.approx(2 / 3, abs=0.015)
    assert o["within_2pct"] == 1.0
    assert o["median_rel_error"] == pytest.approx(0.0075, abs=0.0005)

    # left half of every map invalid: counted as no depth, and as misses
    def holes(i, d):
        d = d.copy()
        d[:, :20] = 0
        return d

    make_workspace(tmp_path / "holes", cams, holes)
    ref = sphere_reference(cams)
    rep = eval_depth(tmp_path / "holes", ref)
    left = sum(int(np.sum(o_[:, 0] < 80)) for o_ in ref.obs.values())
    total = sum(len(o_) for o_ in ref.obs.values())
    assert rep["overall"]["no_depth"] == pytest.approx(left / total)
    assert rep["overall"]["within_0.5pct"] == pytest.approx(1 - left / total)
    assert rep["overall"]["median_rel_error"] < 1e-6

    # low confidence counts as no depth when asked
    make_workspace(tmp_path / "conf", cams, conf_fn=lambda i, d: np.where(np.arange(40) < 20, 0.1, 0.9)[None]
                   * np.ones_like(d))
    assert eval_depth(tmp_path / "conf", ref)["overall"]["no_depth"] == 0
    assert eval_depth(tmp_path / "conf", ref, min_confidence=0.5)["overall"]["no_depth"] == \
        pytest.approx(left / total)

    # an SfM workspace: depths in units 1/s of GT's
    s = 2.5
    make_workspace(tmp_path / "sfm", cams, lambda i, d: d / s)
    assert eval_depth(tmp_path / "sfm", ref)["overall"]["within_2pct"] == 0
    rep = eval_depth(tmp_path / "sfm", ref, sim3={"sim3": {"scale": s}})
    assert rep["overall"]["within_0.5pct"] == 1.0


def test_eval_depth_in_an_sfm_frame(tmp_path):
    """A workspace whose cameras and depths differ from GT by a known similarity."""
    from cider_pipeline.geometry import Camera as Cam

    cams = depth_cams()
    # a reference with 3D points: every depth-map pixel centre on the sphere
    pts, obs, sizes = [], {}, {}
    for cam in cams:
        dcam = cam.scaled(0.25)
        uv_d = dcam.pixel_grid().reshape(-1, 2)
        d = sphere_depth(dcam, uv_d)
        hit = d > 0
        X = dcam.backproject(uv_d[hit], d[hit])
        o = np.zeros((hit.sum(), 4))
        o[:, :2] = uv_d[hit] * 4
        o[:, 2] = d[hit]
        o[:, 3] = np.arange(hit.sum()) + sum(len(p_) for p_ in pts)
        pts.append(X)
        obs[cam.name] = o
        sizes[cam.name] = (cam.width, cam.height)
    ref = SparseReference([c.name for c in cams], sizes, np.concatenate(pts), obs)
    # X_gt = s R X_est + t: cameras R_e = R_g R, t_e = (R_g t + t_g) / s, depths / s
    s, a = 2.5, np.deg2rad(30)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    t = np.array([1.0, -2.0, 0.5])
    root = tmp_path / "sfm"
    make_workspace(root, cams, lambda i, d: d / s)
    for i, cam in enumerate(cams):
        est = Cam(cam.K, cam.R @ R, (cam.R @ t + cam.t) / s, cam.width, cam.height)
        mvsnet.write_cam(root / "cams" / mvsnet.cam_filename(i), est.extrinsic, est.K, 2.0 / s, 6.0 / s)
        dcam = est.scaled(0.25)
        mvsnet.write_cam(ws.depth_paths(root, i)["cam"], dcam.extrinsic, dcam.K, 2.0 / s, 6.0 / s)
    rep = eval_depth(root, ref, sim3=(s, R, t))
    assert rep["overall"]["within_0.5pct"] > 0.999
    assert rep["overall"]["median_rel_error"] < 1e-5
    # the wrong similarity (rotation left out) puts the points elsewhere
    bad = eval_depth(root, ref, sim3=(s, np.eye(3), t))
    assert bad["overall"]["within_2pct"] < 0.5


def test_eval_depth_dense():
    rng = np.random.default_rng(3)
    gt = rng.uniform(1, 3, (100, 120))
    gt[:10] = 0                                   # no GT there: ignored
    pred = gt * (1 + rng.uniform(-0.015, 0.015, gt.shape))
    pred[50:60] = 0                               # 10 of 90 GT rows without prediction
    o = eval_depth_dense(pred, gt)
    assert o["count"] == 90 * 120
    assert o["no_depth"] == pytest.approx(10 / 90)
    assert o["within_1pct"] == pytest.approx(2 / 3 * 80 / 90, abs=0.015)
    mask = np.zeros(gt.shape, bool)
    mask[20:40] = True
    assert eval_depth_dense(pred, gt, mask)["count"] == 20 * 120
    assert eval_depth_dense(gt, gt)["within_0.5pct"] == 1.0


def test_reference_save_load(tmp_path):
    ref = sphere_reference(depth_cams(2))
    ref.stats = {"key": "abc", "points": 0}
    ref.save(tmp_path / "r.npz")
    back = SparseReference.load(tmp_path / "r.npz")
    assert back.names == ref.names and back.sizes == ref.sizes and back.stats == ref.stats
    for n in ref.names:
        np.testing.assert_array_equal(back.obs[n], ref.obs[n])
    (tmp_path / "bad.npz").write_bytes(b"nonsense")
    with pytest.raises(CiderError, match="bad.npz"):
        SparseReference.load(tmp_path / "bad.npz")


# --- the sparse reference on rendered images ---------------------------------------------------------

def render_textured_sphere(cam: Camera, tex: np.ndarray) -> np.ndarray:
    """Image of the unit sphere whose texture ``tex`` is mapped by longitude and latitude."""
    uv = cam.pixel_grid()
    d = sphere_depth(cam, uv)
    X = cam.backproject(uv, d)
    th, tw = tex.shape
    lon = (np.arctan2(X[..., 1], X[..., 0]) / (2 * np.pi) + 0.5) * tw - 0.5
    lat = np.arccos(np.clip(X[..., 2] / RADIUS, -1, 1)) / np.pi * th - 0.5
    val = cv2.remap(tex, lon.astype(np.float32), lat.astype(np.float32), cv2.INTER_CUBIC,
                    borderMode=cv2.BORDER_WRAP)
    img = np.where(d > 0, val, 0.05)
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def test_build_sparse_reference_on_a_rendered_sphere(tmp_path):
    rng = np.random.default_rng(5)
    tex = cv2.GaussianBlur(rng.random((512, 1024)).astype(np.float32), (0, 0), 2.5)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    gt, paths = {}, {}
    for i in range(6):
        a = np.radians(12 * i)
        R, t = look_at([4 * np.cos(a), 4 * np.sin(a), 0.5], [0, 0, 0])
        name = f"{i:03d}.png"
        gt[name] = Camera(K, R, t, 320, 240, name=name)
        paths[name] = tmp_path / name
        write_image(paths[name], np.repeat(render_textured_sphere(gt[name], tex)[..., None], 3, -1))
    cache = tmp_path / "ref.npz"
    ref = build_sparse_reference(paths, gt, cache=cache)
    assert len(ref.points) > 300
    # the points lie on the sphere: SIFT's localisation limits this to ~0.1 % (a few tenths
    # of a pixel; more at grazing angles); no point is grossly off (e.g. inside the sphere)
    radial = np.abs(np.linalg.norm(ref.points, axis=1) - RADIUS)
    assert np.median(radial) < 0.002 and np.quantile(radial, 0.95) < 0.01 and radial.max() < 0.03
    per_point = np.zeros(len(ref.points), int)
    rel = []
    for n in ref.names:
        o = ref.obs[n]
        per_point[o[:, 3].astype(int)] += 1
        # the stored depths are the analytic depths at the stored pixels (up to the above)
        rel.append(np.abs(o[:, 2] / sphere_depth(gt[n], o[:, :2]) - 1))
        # the stored pixels are the projections of the points, within 1 px of the keypoints
        uv, z = gt[n].project(ref.points[o[:, 3].astype(int)])
        np.testing.assert_allclose(uv, o[:, :2], atol=1e-6)
        np.testing.assert_allclose(z, o[:, 2], rtol=1e-9)
        assert np.all(np.linalg.norm(ref.keypoints[n] - o[:, :2], axis=1) < 1.0)
    rel = np.concatenate(rel)
    assert np.median(rel) < 0.001 and np.quantile(rel, 0.95) < 0.004 and rel.max() < 0.03
    assert per_point.min() >= 3
    assert ref.stats["reproj_error_px"]["median"] < 0.3
    # cached: same result without recomputation; other settings rebuild
    again = build_sparse_reference(paths, gt, cache=cache)
    assert again.stats["seconds"] == ref.stats["seconds"]
    other = build_sparse_reference(paths, gt, cache=cache, min_track=4)
    assert other.stats["key"] != ref.stats["key"]
    for n in other.names:
        assert np.all(np.bincount(other.obs[n][:, 3].astype(int)) <= 1)


@pytest.mark.slow
def test_sparse_reference_on_temple(tmp_path):
    from cider_pipeline.io.gtcams import read_gt_cameras

    root = DATA / "templeSparseRing"
    if not root.is_dir():
        pytest.skip("templeSparseRing not available")
    gt = read_gt_cameras(root)
    ref = build_sparse_reference({n: root / n for n in gt}, gt)
    assert len(ref.points) > 400
    assert ref.stats["reproj_error_px"]["median"] < 0.4
    lo, hi = np.array([-0.073568, 0.021728, -0.012445]), np.array([0.028855, 0.181892, 0.062736])
    inside = np.all((ref.points > lo - 0.005) & (ref.points < hi + 0.005), axis=1)
    assert inside.mean() > 0.98   # the points lie in the object's bounding box


# --- point clouds -----------------------------------------------------------------------------------

def grid(n=60, spacing=0.01):
    x, y = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    return np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)


def test_eval_cloud_shifted_copy():
    ref = grid()
    d = 0.003
    pred = ref + [0, 0, d]
    hi = eval_cloud(pred, ref, threshold=0.004)
    lo = eval_cloud(pred, ref, threshold=0.002)
    assert hi["fscore"] == 1.0 and hi["precision"] == 1.0 and hi["recall"] == 1.0
    assert lo["fscore"] == 0.0
    assert hi["mean_accuracy"] == pytest.approx(d) and hi["mean_completeness"] == pytest.approx(d)
    assert hi["overall"] == pytest.approx(d)
    # half the cloud missing: precision stays, recall halves
    half = pred[pred[:, 0] < 0.295]
    r = eval_cloud(half, ref, threshold=0.004)
    assert r["precision"] == 1.0 and r["recall"] == pytest.approx(0.5)
    assert r["fscore"] == pytest.approx(2 * 0.5 / 1.5)
    # outliers: a far point lowers precision; max_dist keeps it out of the DTU mean
    out = np.vstack([pred, [[5.0, 5.0, 5.0]]])
    r = eval_cloud(out, ref, threshold=0.004, max_dist=0.02)
    assert r["precision"] == pytest.approx(len(pred) / len(out))
    assert r["mean_accuracy"] == pytest.approx(d)
    assert eval_cloud(out, ref, threshold=0.004)["mean_accuracy"] > 0.001
    empty = eval_cloud(np.zeros((0, 3)), ref, threshold=0.004)
    assert empty["fscore"] == 0.0 and empty["recall"] == 0.0 and empty["points"] == 0


def test_visual_hull_precision():
    # three cameras looking down at the plane z = 0 from above; masks keep x < 0.3 (world)
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    cams = []
    for cx in (0.2, 0.3, 0.4):
        R, t = look_at([cx, 0.3, 2.0], [cx, 0.3, 0.0], up=(0, 1, 0))
        cams.append(Camera(K, R, t, 100, 100))
    def mask_x_below(c, xmax):
        return c.backproject(c.pixel_grid(), np.full((100, 100), 2.0))[..., 0] < xmax

    masks = [mask_x_below(cams[0], 0.3), mask_x_below(cams[1], 0.3), mask_x_below(cams[2], 0.35)]
    pts = np.array([[0.25, 0.3, 0.0],   # inside all three masks
                    [0.32, 0.3, 0.0],   # inside only the third
                    [0.5, 0.3, 0.0],    # outside all
                    [50.0, 0.3, 0.0]])  # seen by no camera
    n_img, n_mask = ev.hull_counts(pts, list(zip(cams, masks)))
    np.testing.assert_array_equal(n_img, [3, 3, 3, 0])
    np.testing.assert_array_equal(n_mask, [3, 1, 0, 0])
    r = eval_cloud(pts, pts, threshold=0.01, masks_and_cams=list(zip(cams, masks)))
    assert r["hull_precision"] == pytest.approx(1 / 4)
    assert r["hull_seen"] == pytest.approx(3 / 4)
    # 1 px = 0.02 world units here: the point at x = 0.32 is a pixel outside two masks, so it passes
    # the tolerant test (2 px); x = 0.5 is 10 px outside and fails it
    np.testing.assert_array_equal(ev.hull_counts(pts, list(zip(cams, masks)), tolerance_px=2)[1], [3, 3, 0, 0])
    assert r["hull_tolerance_px"] == ev.HULL_TOLERANCE_PX == 2
    assert r["hull_precision_tol"] == pytest.approx(2 / 4)
    assert eval_cloud(pts, pts, threshold=0.01, masks_and_cams=zip(cams, masks),
                      hull_tolerance_px=0)["hull_precision_tol"] == pytest.approx(1 / 4)
    pts2 = np.array([[0.25, 0.3, 0.0], [0.32, 0.3, 0.0]])
    masks[1] = mask_x_below(cams[1], 0.35)  # now the second point is inside 2 of 3
    r = eval_cloud(pts2, pts2, threshold=0.01, masks_and_cams=list(zip(cams, masks)))
    assert r["hull_precision"] == pytest.approx(0.5)
    assert r["hull_precision_majority"] == pytest.approx(1.0)
    # masks at half the camera resolution are handled
    small = [(c, cv2.resize(m.astype(np.uint8), (50, 50), interpolation=cv2.INTER_NEAREST) > 0)
             for c, m in zip(cams, masks)]
    assert ev.hull_counts(pts2, small)[1].tolist() == [3, 2]
