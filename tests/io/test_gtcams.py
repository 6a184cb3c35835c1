"""GT camera readers (cider_pipeline.io.gtcams): synthetic files of every format, and real data
checked against the objects they show: the bundled temple (examples/) always, the other benchmark
sets where the shared data folder holds them (conftest.shared_data)."""
import itertools
from pathlib import Path

import cv2
import numpy as np
import pytest

from cider_pipeline.evaluate.reference import _epipolar_distance, fundamental_from_cameras
from cider_pipeline.geometry import Camera, look_at, rotmat_to_qvec
from cider_pipeline.io.gtcams import (dtu_object_sphere, read_dtu_masks, read_gt_cameras,
                                      read_strecha_camera)
from cider_pipeline.io.images import write_image
from cider_pipeline.utils import CiderError

from conftest import EXAMPLE, EXAMPLE_ROOT, shared_data


def some_cameras(n=3, W=80, H=60):
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n
        K = np.array([[90.0 + i, 0.3, 41.0 - i], [0, 92.0, 29.5 + i], [0, 0, 1]])
        R, t = look_at([3 * np.cos(a), 3 * np.sin(a), 1.0], [0.1, 0.2, 0.0])
        cams.append(Camera(K, R, t, W, H, name=f"img{i:02d}.png"))
    return cams


def assert_same_camera(a: Camera, b: Camera, atol=1e-9):
    np.testing.assert_allclose(a.K, b.K, atol=atol)
    np.testing.assert_allclose(a.R, b.R, atol=atol)
    np.testing.assert_allclose(a.t, b.t, atol=atol)
    assert (a.width, a.height) == (b.width, b.height)
    X = np.array([[0.3, -0.2, 0.1], [1.0, 0.5, -0.4]])
    np.testing.assert_allclose(a.project(X)[0], b.project(X)[0], atol=1e-6)


# --- Middlebury ---------------------------------------------------------------------------------

def write_par(path, cams):
    lines = [str(len(cams))]
    for c in cams:
        lines.append(" ".join([c.name] + [f"{v:.17g}" for v in np.r_[c.K.ravel(), c.R.ravel(), c.t]]))
    path.write_text("\n".join(lines) + "\n")


def test_middlebury(tmp_path):
    cams = some_cameras()
    write_par(tmp_path / "x_par.txt", cams)
    for c in cams[:2]:  # the third image is missing: size from the principal point
        write_image(tmp_path / c.name, np.zeros((c.height, c.width, 3), np.uint8))
    for path in (tmp_path / "x_par.txt", tmp_path):
        got = read_gt_cameras(path)
        assert list(got) == [c.name for c in cams]
        for c in cams[:2]:
            assert_same_camera(got[c.name], c)
        g = got[cams[2].name]
        assert (g.width, g.height) == (round(2 * cams[2].K[0, 2]), round(2 * cams[2].K[1, 2]))
        np.testing.assert_allclose(g.P, cams[2].P, atol=1e-9)


@pytest.mark.parametrize("text, why", [
    ("2\nimg.png 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 1 0 0 0\n", "says 2 images"),
    ("1\nimg.png 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 1 0 0\n", "fields"),
    ("1\nimg.png 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 1 0 0 x\n", "not a number"),
    ("1\nimg.png 1 0 0 0 1 0 0 0 1 2 0 0 0 1 0 0 0 1 0 0 0\n", "rotation"),
    ("img.png 1 0 0\n", "image count"),
])
def test_middlebury_malformed(tmp_path, text, why):
    p = tmp_path / "bad_par.txt"
    p.write_text(text)
    with pytest.raises(CiderError, match=why) as e:
        read_gt_cameras(p)
    assert "bad_par.txt" in str(e.value)


# --- Strecha --------------------------------------------------------------------------------------

def write_strecha(path, c: Camera, dist=(0, 0, 0)):
    rows = [c.K[0], c.K[1], c.K[2], dist, c.R.T[0], c.R.T[1], c.R.T[2], c.center, (c.width, c.height)]
    path.write_text("\n".join(" ".join(f"{v:.17g}" for v in r) for r in rows) + "\n")


def test_strecha(tmp_path):
    cams = some_cameras()
    d = tmp_path / "gt_dense_cameras"
    d.mkdir()
    for i, c in enumerate(cams):
        write_strecha(d / f"{i:04d}.jpg.camera", c)
    got = read_gt_cameras(d)
    assert list(got) == ["0000.jpg", "0001.jpg", "0002.jpg"]
    for i, c in enumerate(cams):
        assert_same_camera(got[f"{i:04d}.jpg"], c)
        # the documented projection x = K [R^T | -R^T C] X with the file's R and C
        Rf, C = c.R.T, c.center
        X = np.array([0.2, 0.1, -0.3])
        x = c.K @ (Rf.T @ X - Rf.T @ C)
        np.testing.assert_allclose(got[f"{i:04d}.jpg"].project(X)[0], x[:2] / x[2], atol=1e-9)
    one = read_gt_cameras(d / "0001.jpg.camera")
    assert list(one) == ["0001.jpg"]
    write_strecha(tmp_path / "dist.camera", cams[0], dist=(0.1, 0, 0))
    with pytest.raises(CiderError, match="dist.camera.*distortion"):
        read_strecha_camera(tmp_path / "dist.camera")
    (tmp_path / "short.camera").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(CiderError, match="short.camera"):
        read_gt_cameras(tmp_path / "short.camera")


# --- DTU --------------------------------------------------------------------------------------------

def test_dtu(tmp_path):
    cams = some_cameras(4)
    arrays = {}
    for i, c in enumerate(cams):
        W = np.eye(4)
        W[:3] = c.P
        arrays[f"world_mat_{i}"] = W
        S = np.diag([2.0, 2.0, 2.0, 1.0])
        S[:3, 3] = [0.1, 0.2, 0.3]
        arrays[f"scale_mat_{i}"] = S
    np.savez(tmp_path / "cameras.npz", **arrays)
    (tmp_path / "images").mkdir()
    for i, c in enumerate(cams):
        write_image(tmp_path / "images" / f"{i:06d}.png", np.zeros((c.height, c.width, 3), np.uint8))
    got = read_gt_cameras(tmp_path)
    assert list(got) == [f"{i:06d}.png" for i in range(4)]
    for i, c in enumerate(cams):
        g = got[f"{i:06d}.png"]
        np.testing.assert_allclose(g.K / g.K[2, 2], c.K, atol=1e-9)
        assert_same_camera(g, c, atol=1e-8)
    centre, radius = dtu_object_sphere(tmp_path / "cameras.npz")
    np.testing.assert_allclose(centre, [0.1, 0.2, 0.3])
    assert radius == 2.0
    # without images: default names, size from the principal point
    alone = tmp_path / "alone"
    alone.mkdir()
    np.savez(alone / "cameras.npz", **arrays)
    got = read_gt_cameras(alone / "cameras.npz")
    assert list(got)[0] == "000000.png"
    np.savez(tmp_path / "bad.npz", something=np.eye(3))
    with pytest.raises(CiderError, match="bad.npz"):
        read_gt_cameras(tmp_path / "bad.npz")


def test_dtu_masks(tmp_path):
    m = np.zeros((6, 8), np.uint8)
    m[:, 4:] = 127
    m[:3, 4:] = 128
    m[:, 6:] = 255
    cv2.imwrite(str(tmp_path / "003.png"), m)
    cv2.imwrite(str(tmp_path / "000.png"), np.dstack([m, m, m]))
    masks = read_dtu_masks(tmp_path)
    assert sorted(masks) == [0, 3]
    expected = m >= 128
    np.testing.assert_array_equal(masks[3], expected)
    np.testing.assert_array_equal(masks[0], expected)
    with pytest.raises(CiderError, match="nothing: mask folder does not exist"):
        read_dtu_masks(tmp_path / "nothing")
    (tmp_path / "none").mkdir()
    (tmp_path / "none" / "notes.txt").write_text("x")
    with pytest.raises(CiderError, match=r"none: no mask images"):
        read_dtu_masks(tmp_path / "none")


# --- COLMAP -----------------------------------------------------------------------------------------

def write_colmap_text(d: Path, cams, model="PINHOLE"):
    d.mkdir(parents=True)
    lines, ims = [], []
    for i, c in enumerate(cams, start=1):
        if model == "PINHOLE":
            params = [c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]]
        else:
            params = [c.K[0, 0], c.K[0, 2], c.K[1, 2], 0.01]
        lines.append(" ".join(map(str, [i, model, c.width, c.height] + [f"{p:.17g}" for p in params])))
        q = rotmat_to_qvec(c.R)
        ims.append(" ".join(map(str, [i] + [f"{v:.17g}" for v in np.r_[q, c.t]] + [i, c.name])))
        ims.append("")
    (d / "cameras.txt").write_text("\n".join(lines) + "\n")
    (d / "images.txt").write_text("\n".join(ims) + "\n")
    (d / "points3D.txt").write_text("")


def test_colmap(tmp_path):
    cams = [c for c in some_cameras()]
    for c in cams:
        c.K[0, 1] = 0.0  # COLMAP has no skew
    write_colmap_text(tmp_path / "ws" / "sparse", cams)
    got = read_gt_cameras(tmp_path / "ws")
    assert list(got) == [c.name for c in cams]
    for c in cams:
        assert_same_camera(got[c.name], c, atol=1e-7)
    write_colmap_text(tmp_path / "distorted", cams, model="SIMPLE_RADIAL")
    with pytest.raises(CiderError, match="undistort"):
        read_gt_cameras(tmp_path / "distorted")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CiderError, match="no GT cameras"):
        read_gt_cameras(tmp_path / "empty")


# --- real data ---------------------------------------------------------------------------------------

def real_set(name) -> tuple[dict[str, Camera], Path]:
    """The GT cameras and the image folder of a real data set: the temple from examples/, the
    others from the shared data folder (the test skips, naming the folder, where it is missing)."""
    if name == "templeSparseRing":
        return read_gt_cameras(EXAMPLE_ROOT, image_dir=EXAMPLE), EXAMPLE
    root = shared_data(name)
    if name == "fountain-P11":
        return read_gt_cameras(root / "gt_dense_cameras"), root / "images"
    return read_gt_cameras(root), (root / "images" if (root / "images").is_dir() else root)


def in_image(cam, uv, z):
    return (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < cam.width) & (uv[..., 1] >= 0) & (uv[..., 1] < cam.height)


MIDDLEBURY_BBOX = {  # from each data set's README.txt
    "templeSparseRing": ((-0.073568, 0.021728, -0.012445), (0.028855, 0.181892, 0.062736)),
    "dinoSparseRing": ((-0.061897, -0.018874, -0.057845), (0.010897, 0.068227, 0.015495)),
}


@pytest.mark.parametrize("name", sorted(MIDDLEBURY_BBOX))
def test_middlebury_real(name):
    gt, img_dir = real_set(name)
    assert len(gt) == 16
    lo, hi = map(np.array, MIDDLEBURY_BBOX[name])
    corners = np.array([np.where(b, hi, lo) for b in itertools.product([0, 1], repeat=3)])
    for n, cam in gt.items():
        assert (cam.width, cam.height) == (640, 480)
        uv, z = cam.project((lo + hi) / 2)
        assert in_image(cam, uv, z), n
        # the object's pixels (README: silhouettes at 0.19 of full scale) lie in the projected box
        img = cv2.imread(str(img_dir / n), cv2.IMREAD_GRAYSCALE)
        obj = np.argwhere(img > 0.19 * 255)[:, ::-1] + 0.5          # (u, v)
        cuv, _ = cam.project(corners)
        hull = cv2.convexHull(cuv.astype(np.float32))
        pts = obj[::7]
        inside = np.array([cv2.pointPolygonTest(hull, (float(u), float(v)), True) > -3 for u, v in pts])
        assert np.mean(inside) > 0.95, n  # the rest: a light stand in the background
        # and the box is tight: the object spans most of it
        span = pts[inside].max(0) - pts[inside].min(0)
        box = cuv.max(0) - cuv.min(0)
        assert np.all(span > 0.5 * np.minimum(box, [cam.width, cam.height])), n


def test_dtu_real():
    root = shared_data("dtu_scan37")
    gt = read_gt_cameras(root)
    assert len(gt) == 49 and list(gt)[0] == "000000.png"
    centre, radius = dtu_object_sphere(root / "cameras.npz")
    masks = read_dtu_masks(root / "mask")
    assert sorted(masks) == list(range(49))
    for i, (n, cam) in enumerate(gt.items()):
        assert (cam.width, cam.height) == masks[i].shape[::-1] == (800, 600)
        uv, z = cam.project(centre)
        assert in_image(cam, uv, z), n
        assert masks[i][int(uv[1]), int(uv[0])], n      # the sphere's centre is on the object
        # every object pixel lies inside the projected bounding sphere
        obj = np.argwhere(masks[i])[::13, ::-1] + 0.5
        rays = np.c_[obj, np.ones(len(obj))] @ np.linalg.inv(cam.K).T @ cam.R   # world directions
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        off = centre - cam.center
        dist = np.linalg.norm(off - (rays @ off)[:, None] * rays, axis=1)      # ray to centre
        assert np.all(dist < radius), n


def test_fountain_real():
    gt, img_dir = real_set("fountain-P11")
    assert len(gt) == 11
    # the point closest (least squares) to all optical axes: what the cameras look at
    A, b = np.zeros((3, 3)), np.zeros(3)
    for cam in gt.values():
        d = cam.viewing_direction
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ cam.center
    X = np.linalg.solve(A, b)
    for n, cam in gt.items():
        assert (cam.width, cam.height) == (1536, 1024)
        uv, z = cam.project(X)
        assert in_image(cam, uv, z), n
        assert z > 2.0  # metres: in front of the camera, not at it
        assert (img_dir / n).is_file()


@pytest.mark.parametrize("name, pair", [
    ("templeSparseRing", ("templeSR0001.png", "templeSR0002.png")),
    ("dtu_scan37", ("000010.png", "000011.png")),
    ("fountain-P11", ("0004.jpg", "0005.jpg")),
])
def test_real_cameras_agree_with_image_matches(name, pair):
    """SIFT matches of two neighbouring views lie on the GT epipolar lines (to ~1 px)."""
    gt, img_dir = real_set(name)
    sift = cv2.SIFT_create(nfeatures=3000)
    feats = []
    for n in pair:
        kp, desc = sift.detectAndCompute(cv2.imread(str(img_dir / n), cv2.IMREAD_GRAYSCALE), None)
        feats.append((np.array([k.pt for k in kp]) + 0.5, desc))
    m = cv2.BFMatcher(cv2.NORM_L2).knnMatch(feats[0][1], feats[1][1], k=2)
    good = [a for a, b in m if a.distance < 0.7 * b.distance]
    x1 = feats[0][0][[g.queryIdx for g in good]]
    x2 = feats[1][0][[g.trainIdx for g in good]]
    assert len(good) > 50
    d = _epipolar_distance(fundamental_from_cameras(gt[pair[0]], gt[pair[1]]), x1, x2)
    assert np.median(d) < 1.0
    assert np.mean(d < 2.0) > 0.7
