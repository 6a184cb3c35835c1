"""Depth metrics (cider_pipeline.evaluate.depth) on analytic sphere depth maps."""
import numpy as np
import pytest

from cider_pipeline import workspace as ws
from cider_pipeline.evaluate.depth import eval_depth, eval_depth_dense
from cider_pipeline.evaluate.reference import SparseReference
from cider_pipeline.geometry import Camera
from cider_pipeline.io import mvsnet
from eval_scenes import depth_cams, make_workspace, sphere_depth, sphere_reference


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
    assert abs(o["median_signed_rel_error"]) < 0.001  # symmetric noise: no bias


def test_eval_depth_signed_error_has_the_sign_of_the_bias(tmp_path):
    cams = depth_cams()
    make_workspace(tmp_path / "near", cams, lambda i, d: d * 0.997)
    make_workspace(tmp_path / "far", cams, lambda i, d: d * 1.002)
    near = eval_depth(tmp_path / "near", sphere_reference(cams))["overall"]
    far = eval_depth(tmp_path / "far", sphere_reference(cams))["overall"]
    assert near["median_signed_rel_error"] == pytest.approx(-0.003, abs=2e-4)
    assert far["median_signed_rel_error"] == pytest.approx(0.002, abs=2e-4)
    assert near["median_rel_error"] == pytest.approx(0.003, abs=2e-4)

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
        est = Camera(cam.K, cam.R @ R, (cam.R @ t + cam.t) / s, cam.width, cam.height)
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
    # low confidence counts as no depth, only when a threshold is given
    conf = np.where(np.arange(120) < 30, 0.1, 0.9)[None] * np.ones(gt.shape)
    assert eval_depth_dense(gt, gt, conf=conf)["no_depth"] == 0
    o = eval_depth_dense(gt, gt, conf=conf, min_confidence=0.5)
    assert o["no_depth"] == pytest.approx(0.25) and o["within_0.5pct"] == pytest.approx(0.75)
    with pytest.raises(ValueError, match="shapes"):
        eval_depth_dense(pred[:50], gt)


def test_eval_depth_follows_a_depth_map_camera_with_a_moved_principal_point(tmp_path):
    """The network's maps: output pixel k looks through image coordinate 4k + 0.5 (its K/4 has the
    principal point moved by 0.375).  Each reference observation must meet the depth pixel whose
    sample point is nearest; taking the map as a plain 1/4 grid is up to 3.5 px off."""
    from cider_pipeline import workspace as ws
    from cider_pipeline.evaluate.reference import SparseReference
    from cider_pipeline.io import mvsnet
    from cider_pipeline.io.pfm import write_pfm
    from cider_pipeline.model import FEATURE_OFFSET
    cams = depth_cams(2)
    make_workspace(tmp_path / "ws", cams)
    rng = np.random.default_rng(0)
    obs, sizes = {}, {}
    for i, cam in enumerate(cams):
        dcam = cam.scaled(0.25)
        dcam.K[0, 2] += FEATURE_OFFSET
        dcam.K[1, 2] += FEATURE_OFFSET
        h, w = cam.height // 4, cam.width // 4
        d = (2.0 + 0.01 * np.arange(w)[None, :] + 0.5 * np.arange(h)[:, None]).astype(np.float32)
        p = ws.depth_paths(tmp_path / "ws", i)
        write_pfm(p["depth"], d)
        mvsnet.write_cam(p["cam"], dcam.extrinsic, dcam.K, 2.0, 6.0)
        r = rng.integers(1, h - 1, 500)
        c = rng.integers(1, w - 1, 500)
        off = rng.uniform(-1.99, 1.99, (500, 2))  # within 2 px of the sample at 4k + 0.5
        o = np.zeros((500, 4))
        o[:, 0] = 4 * c + 0.5 + off[:, 0]
        o[:, 1] = 4 * r + 0.5 + off[:, 1]
        o[:, 2] = d[r, c]
        obs[cam.name] = o
        sizes[cam.name] = (cam.width, cam.height)
    ref = SparseReference([c.name for c in cams], sizes, np.zeros((0, 3)), obs)
    o = eval_depth(tmp_path / "ws", ref)["overall"]
    assert o["median_rel_error"] == 0 and o["within_0.5pct"] == 1.0
