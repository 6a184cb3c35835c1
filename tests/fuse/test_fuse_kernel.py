"""The compiled fusion kernel (cider_pipeline/fuse/_fusekernel.c via cider_pipeline.fuse.kernel)
gives the numpy path's results bit for bit: each function against the numpy code it replaces,
and whole fusions (colours, masks, noise, uneven sources, views of other sizes, the normal
check) with and without it."""
import numpy as np
import pytest

from cider_pipeline.fuse import consistency, kernel
from cider_pipeline.geometry import Camera, look_at, normals_from_depth

from fuse_scenes import sphere_scene, uneven_sphere_scene

KERNEL = kernel.KERNEL
needs_kernel = pytest.mark.skipif(KERNEL is None, reason="the fusion kernel is not built (no C compiler?)")


def test_switched_off_by_the_environment(monkeypatch):
    monkeypatch.setenv("CIDER_FUSION_KERNEL", "0")
    assert kernel.load() is None


def bumpy_depth(rng, h=37, w=53):
    """A slanted, bumpy surface with a depth step, holes (0), NaN, inf, and a single-pixel island."""
    yy, xx = np.mgrid[0:h, 0:w]
    d = 3.0 + 0.02 * xx + 0.01 * yy + 0.05 * np.sin(xx / 3.0) * np.cos(yy / 4.0)
    d[:, w // 2:] += 0.7  # an edge far beyond EDGE_REL_DEPTH
    d[rng.random((h, w)) < 0.08] = 0
    d[3, 4], d[5, 9], d[7, 7] = np.nan, np.inf, -1.0
    d[20:23, 30:33] = 0
    d[21, 31] = 4.0
    return d.astype(np.float32)


def camera(w=53, h=37, angle=0.3):
    K = np.array([[60.0, 0.0, w / 2 + 0.3], [0.0, 58.0, h / 2 - 0.7], [0.0, 0.0, 1.0]])
    R, t = look_at([4 * np.sin(angle), 0.5, -4 * np.cos(angle)], [0, 0, 0])
    return Camera(K, R, t, w, h)


@needs_kernel
def test_backproject_and_normals_equal_numpys():
    rng = np.random.default_rng(0)
    depth, cam = bumpy_depth(rng), camera()
    valid = consistency._valid_map(depth, None, 0.8, None)
    h, w = depth.shape
    XN = np.zeros((h * w + 1, 6))
    KERNEL.backproject(depth, valid, np.linalg.inv(cam.K), cam.R, cam.t, XN, 0)
    rows, cols = np.nonzero(valid)
    X = consistency._backproject(cam, cols + 0.5, rows + 0.5, depth[rows, cols].astype(np.float64))
    flat = rows * w + cols
    for j in range(3):
        assert np.array_equal(XN[flat, j], X[j])
    assert not XN[np.flatnonzero(~valid.ravel()), :3].any()  # only valid pixels are written

    # normals at every pixel, holes and odd depths included (0 where there is no depth)
    every = np.arange(h * w, dtype=np.int64)
    KERNEL.normals(depth, np.linalg.inv(cam.K), consistency.EDGE_REL_DEPTH, every, cam.R, XN, 0)
    with np.errstate(invalid="ignore"):  # the inf depth
        n_cam = normals_from_depth(depth, cam.K, consistency.EDGE_REL_DEPTH, fallback_to_ray=True).reshape(-1, 3)
    n_cam = n_cam.astype(np.float64)
    for j in range(3):
        expected = n_cam[:, 0] * cam.R[0, j] + n_cam[:, 1] * cam.R[1, j] + n_cam[:, 2] * cam.R[2, j]
        assert np.array_equal(XN[:-1, 3 + j], expected)
    # the cases all occur: central and one-sided differences, the ray fallback, no depth
    assert np.count_nonzero(np.abs(XN[:-1, 3:]).sum(1) == 0) > 0.05 * h * w
    assert np.abs(np.linalg.norm(XN[valid.ravel().nonzero()[0], 3:], axis=1) - 1).max() < 1e-6


@needs_kernel
def test_the_kernel_writes_its_own_views_rows_only():
    """Views share the table: the kernel writes view i's rows only (from offset a)."""
    rng = np.random.default_rng(1)
    depth, cam = bumpy_depth(rng), camera()
    valid = consistency._valid_map(depth, None, 0.8, None)
    n = depth.size
    XN = np.full((3 * n + 1, 6), 7.0)
    KERNEL.backproject(depth, valid, np.linalg.inv(cam.K), cam.R, cam.t, XN, n)
    KERNEL.normals(depth, np.linalg.inv(cam.K), 0.05, np.flatnonzero(valid).astype(np.int64), cam.R, XN, n)
    assert np.all(XN[:n] == 7.0) and np.all(XN[2 * n:] == 7.0)
    assert np.all(XN[n:2 * n][valid.ravel()] != 7.0)


def fuse_both(monkeypatch, *args, **kw):
    with_kernel = consistency.fuse_views(*args, **kw)
    monkeypatch.setattr(kernel, "KERNEL", None)
    without = consistency.fuse_views(*args, **kw)
    monkeypatch.setattr(kernel, "KERNEL", KERNEL)
    return with_kernel, without


def assert_identical(a, b):
    assert a.stats == b.stats
    for name in ("points", "colors", "normals", "num_views", "ref_views"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name


@needs_kernel
@pytest.mark.parametrize("dedup", [True, False])
def test_fusion_with_the_kernel_is_numpys_bit_for_bit(monkeypatch, dedup):
    cams, depths, confs, colors, masks, sources = uneven_sphere_scene()
    for kw in ({}, {"min_views": 2}, {"max_reproj_error": 0.7}, {"max_normal_error": 10.0},
               {"max_normal_error": 25.0, "max_rel_depth_diff": 0.002},
               {"free_space_margin": 0.001, "free_space_views": 1}):
        a, b = fuse_both(monkeypatch, depths, confs, cams, colors, sources, masks=masks, dedup=dedup, **kw)
        assert a.stats["num_points"] > 300
        assert_identical(a, b)


@needs_kernel
def test_fusion_with_the_kernel_views_of_other_sizes_and_many_blocks(monkeypatch):
    """Views of different sizes (flat offsets), and a small block size: a reference's candidates
    in many blocks, checked in threads."""
    cams, depths, confs, _ = sphere_scene(n=6)
    big = sphere_scene(n=6, W=96, H=72)
    for i in (1, 4):
        cams[i], depths[i], confs[i] = big[0][i], big[1][i], big[2][i]
    sources = [[j for j in range(6) if j != i] for i in range(6)]
    monkeypatch.setattr(consistency, "_BLOCK", 1024)
    a, b = fuse_both(monkeypatch, depths, confs, cams, None, sources, max_normal_error=15.0)
    assert a.stats["num_points"] > 300
    assert_identical(a, b)


@needs_kernel
def test_consistent_pairs_equal_numpys():
    """The pairs themselves, in the same order, on one reference of the sphere scene."""
    cams, depths, confs, sources = sphere_scene(n=8)
    valid = [consistency._valid_map(d, c, 0.8, None) for d, c in zip(depths, confs)]
    V = consistency._Views([d.shape for d in depths], len(depths))
    for i, (d, c, cam) in enumerate(zip(depths, confs, cams)):
        V.load(i, consistency._prepared(consistency.ViewMaps(d, c, cam), d.shape, i, 0.8))
    V.normals_at(np.flatnonzero(V.valid))
    geo = consistency._SourceGeometry(V, sources[0])
    flat_r = np.flatnonzero(valid[0])
    args = (V, geo, V.proj[0], flat_r, V.start(0), 64, depths[0].ravel(), 1.0, 0.01, np.cos(np.radians(10)))
    cand, g_s = consistency._consistent_pairs(*args)
    V.kernel = None  # the numpy path, on the same tables
    cand_np, g_np = consistency._consistent_pairs(*args)
    assert len(cand) > 1000 and np.array_equal(cand, cand_np) and np.array_equal(g_s, g_np)


@needs_kernel
def test_free_space_equals_numpys():
    """The points a view sees through, on random points around a bumpy depth map: some behind it,
    some in front, some outside the image or behind the camera, and invalid pixels."""
    rng = np.random.default_rng(11)
    depth = bumpy_depth(rng)
    h, w = depth.shape
    K = np.array([[40.0, 0, w / 2], [0, 40.0, h / 2], [0, 0, 1]])
    cam = Camera(K, np.eye(3), np.zeros(3), w, h)
    valid = (rng.random(depth.shape) > 0.2) & np.isfinite(depth) & (depth > 0)
    XP = np.concatenate([rng.uniform(-3, 3, (20000, 2)), rng.uniform(-1, 6, (20000, 1))], 1)
    hits_np = consistency._in_free_space(XP.T, depth, valid, cam, 0.01)
    hits_c = consistency._in_free_space(XP.T, depth, valid, cam, 0.01, KERNEL, np.ascontiguousarray(XP))
    assert 500 < len(hits_np) < 15000 and np.array_equal(hits_np, hits_c)
