"""The sparse GT reference (cider_pipeline.evaluate.reference) on a rendered sphere and on templeSparseRing."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from cider_pipeline.evaluate.reference import SparseReference, build_sparse_reference
from cider_pipeline.geometry import Camera, look_at
from cider_pipeline.io.gtcams import read_gt_cameras
from cider_pipeline.io.images import write_image
from cider_pipeline.utils import CiderError
from eval_scenes import RADIUS, depth_cams, sphere_depth, sphere_reference

TEMPLE = Path(__file__).resolve().parents[2] / "examples" / "templeSparseRing"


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
def test_sparse_reference_on_temple():
    gt = read_gt_cameras(TEMPLE / "templeSR_par.txt", TEMPLE / "images")
    ref = build_sparse_reference({n: TEMPLE / "images" / n for n in gt}, gt)
    assert len(ref.points) > 400
    assert ref.stats["reproj_error_px"]["median"] < 0.4
    lo, hi = np.array([-0.073568, 0.021728, -0.012445]), np.array([0.028855, 0.181892, 0.062736])
    inside = np.all((ref.points > lo - 0.005) & (ref.points < hi + 0.005), axis=1)
    assert inside.mean() > 0.98   # the points lie in the object's bounding box

