"""The sparse GT reference (cider_pipeline.evaluate.reference): a rendered sphere, templeSparseRing."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from cider_pipeline.evaluate.reference import (SparseReference, _epipolar_distance, build_sparse_reference,
                                              fundamental_from_cameras, select_pairs)
from cider_pipeline.geometry import Camera, look_at
from cider_pipeline.io.gtcams import read_gt_cameras
from cider_pipeline.io.images import write_image
from cider_pipeline.utils import CiderError
from eval_scenes import RADIUS, depth_cams, ring_cameras, sphere_depth, sphere_reference

TEMPLE = Path(__file__).resolve().parents[2] / "examples" / "templeSparseRing"


def test_reference_save_load(tmp_path):
    ref = sphere_reference(depth_cams(2))
    rng = np.random.default_rng(0)
    ref.points = rng.normal(size=(7, 3))
    ref.keypoints = {n: rng.normal(size=(len(o), 2)) for n, o in ref.obs.items()}
    ref.stats = {"key": "abc", "points": 7, "reproj_error_px": {"median": 0.1, "mean": None, "max": 0.5}}
    ref.save(tmp_path / "r.npz")
    back = SparseReference.load(tmp_path / "r.npz")
    assert back.names == ref.names and back.sizes == ref.sizes and back.stats == ref.stats
    np.testing.assert_array_equal(back.points, ref.points)
    for n in ref.names:
        np.testing.assert_array_equal(back.obs[n], ref.obs[n])
        np.testing.assert_array_equal(back.keypoints[n], ref.keypoints[n])
    # without keypoints they load as None
    ref.keypoints = None
    ref.save(tmp_path / "r2.npz")
    assert SparseReference.load(tmp_path / "r2.npz").keypoints is None
    (tmp_path / "bad.npz").write_bytes(b"nonsense")
    with pytest.raises(CiderError, match="bad.npz"):
        SparseReference.load(tmp_path / "bad.npz")


# --- GT geometry: pairs and epipolar lines -------------------------------------------------------------

def test_select_pairs_takes_the_nearest_axes_within_the_angle():
    cams = list(ring_cameras(12).values())   # optical axes about 30 degrees apart around the ring
    assert select_pairs(cams, 45.0, 2) == sorted([(i, i + 1) for i in range(11)] + [(0, 11)])
    # the second neighbours (about 60 degrees) join when allowed; a limit of 2 keeps the nearest only
    assert len(select_pairs(cams, 65.0, None)) == 24
    assert select_pairs(cams, 65.0, 2) == select_pairs(cams, 45.0, 2)
    assert select_pairs(cams, 20.0, None) == []


def test_fundamental_from_cameras_puts_matches_on_epipolar_lines():
    cams = ring_cameras(12, W=320, H=240)
    c1, c2 = cams["v00.png"], cams["v01.png"]
    X = np.random.default_rng(1).uniform(-0.5, 0.5, (50, 3))
    x1, _ = c1.project(X)
    x2, _ = c2.project(X)
    F = fundamental_from_cameras(c1, c2)
    h1, h2 = np.hstack([x1, np.ones((50, 1))]), np.hstack([x2, np.ones((50, 1))])
    assert np.abs(np.sum(h2 * (h1 @ F.T), axis=1)).max() < 1e-9 * np.abs(F).max() * 320 ** 2
    assert _epipolar_distance(F, x1, x2).max() < 1e-6
    # a point moved 3 px across its epipolar line is 3 px off
    line = h1[0] @ F.T
    moved = x2[:1] + 3.0 * line[:2] / np.hypot(line[0], line[1])
    assert _epipolar_distance(F, x1[:1], moved)[0] == pytest.approx(3.0, rel=1e-3)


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
def test_sparse_reference_on_temple():
    gt = read_gt_cameras(TEMPLE / "templeSR_par.txt", TEMPLE / "images")
    ref = build_sparse_reference({n: TEMPLE / "images" / n for n in gt}, gt)
    assert len(ref.points) > 400
    assert ref.stats["reproj_error_px"]["median"] < 0.4
    lo, hi = np.array([-0.073568, 0.021728, -0.012445]), np.array([0.028855, 0.181892, 0.062736])
    inside = np.all((ref.points > lo - 0.005) & (ref.points < hi + 0.005), axis=1)
    assert inside.mean() > 0.98   # the points lie in the object's bounding box

