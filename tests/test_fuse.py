"""Fusion (cider_pipeline.fuse) on analytic scenes, and the depth/confidence previews.

Scenes are exact: depth maps of a sphere rendered by ray-sphere intersection at every pixel
centre, and of fronto-parallel planes; so any fused point off the surface is the fusion's fault.
"""
import logging

import numpy as np
import pytest

from cider_pipeline import fuse, workspace as ws
from cider_pipeline.fuse import fuse_views
from cider_pipeline.geometry import Camera, look_at
from cider_pipeline.io import mvsnet
from cider_pipeline.io.images import write_image
from cider_pipeline.io.pfm import write_pfm
from cider_pipeline.io.ply import read_ply
from cider_pipeline.preview import confidence_preview, depth_preview
from cider_pipeline.utils import CiderError

RADIUS = 1.0


# --- scenes ---------------------------------------------------------------------------------

def ring_cameras(n, W=64, H=48, dist=4.0):
    """n cameras on a (slightly wavy) ring of radius ``dist`` looking at the origin."""
    f = 1.2 * W
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n
        C = [dist * np.cos(a), dist * np.sin(a), 0.3 * np.sin(3 * a)]
        R, t = look_at(C, [0, 0, 0])
        cams.append(Camera(K, R, t, W, H, name=f"v{i}"))
    return cams


def sphere_hits(cam, r=RADIUS):
    """(depth HxW float32, 0 off the sphere; world points HxWx3) of a sphere at the origin."""
    uv = cam.pixel_grid().reshape(-1, 2)
    # world directions whose camera-z component is 1: the ray parameter is the depth
    rays = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(cam.K).T @ cam.R
    C = cam.center
    a, b, c = np.sum(rays * rays, 1), rays @ C, C @ C - r * r
    disc = b * b - a * c
    d = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    X = C + rays * d[:, None]
    return d.reshape(cam.height, cam.width).astype(np.float32), X.reshape(cam.height, cam.width, 3)


def sphere_scene(n=8, W=64, H=48):
    cams = ring_cameras(n, W, H)
    depths = [sphere_hits(c)[0] for c in cams]
    confs = [(d > 0).astype(np.float32) for d in depths]
    sources = [[j for j in range(n) if j != i] for i in range(n)]
    return cams, depths, confs, sources


def plane_cameras(xs, W=40, H=30, f=50.0):
    """Cameras with R = I at (x, 0, 0) for x in xs: the image's top half sees world y < 0."""
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    return [Camera(K, np.eye(3), [-x, 0.0, 0.0], W, H) for x in xs]


def plane_depth(cam, z=5.0):
    return np.full((cam.height, cam.width), z, np.float32)


def radial_error(points):
    return np.abs(np.linalg.norm(points, axis=1) - RADIUS) / RADIUS


# --- sphere ---------------------------------------------------------------------------------

def test_sphere_points_on_surface_and_cover_it():
    cams, depths, confs, sources = sphere_scene()
    res = fuse_views(depths, confs, cams, None, sources)
    P = res.points
    assert P.dtype == np.float32 and P.shape[1] == 3
    assert res.colors.dtype == np.uint8 and res.colors.shape == P.shape
    assert res.stats["num_points"] == len(P) > 2500  # of 9824 sphere pixels over 8 views
    # every point is an average of exact surface points less than ~1 px apart
    assert radial_error(P).max() < 2e-3
    assert np.all(res.num_views >= 3)
    assert sum(res.stats["views_histogram"].values()) == len(P)
    assert min(res.stats["views_histogram"]) >= 3
    # the ring sees the whole equator: every 30-degree azimuth sector has points
    az = np.degrees(np.arctan2(P[:, 1], P[:, 0])) % 360
    assert np.all(np.bincount((az // 30).astype(int), minlength=12) > 50)
    # normals point outward (toward the cameras) and match the sphere's
    cos = np.sum(res.normals * P / np.linalg.norm(P, axis=1, keepdims=True), 1)
    assert np.allclose(np.linalg.norm(res.normals, axis=1), 1, atol=1e-5)
    assert np.median(cos) > 0.999 and np.mean(cos > 0.95) > 0.97 and cos.min() > 0.5


def test_inconsistent_view_is_dropped():
    cams, depths, confs, sources = sphere_scene()
    clean = fuse_views(depths, confs, cams, None, sources, dedup=False)
    bad = 2
    depths[bad] = depths[bad] * 1.1  # a view whose depths are 10 % too far
    res = fuse_views(depths, confs, cams, None, sources, dedup=False)
    fused = [v["fused"] for v in res.stats["per_view"]]
    clean_fused = [v["fused"] for v in clean.stats["per_view"]]
    # the bad view keeps only a few limb pixels, where rays graze the sphere and 10 % along the
    # ray stays within ~1 % of the surface; views opposite it are (nearly) unaffected
    assert fused[bad] < 0.1 * clean_fused[bad]
    assert np.sum(res.ref_views == bad) == fused[bad]
    assert np.allclose(fused[5:], clean_fused[5:], rtol=0.02) and fused[0] > 0.6 * clean_fused[0]
    err = radial_error(res.points)
    assert np.mean(err < 2e-3) > 0.95 and err.max() < 0.02  # 1 % of depth (~3.5 r) bounds the rest
    # the scene is sensitive: without the consistency tests the bad view's points appear, off the sphere
    loose = fuse_views(depths, confs, cams, None, sources, max_rel_depth_diff=np.inf,
                       max_reproj_error=np.inf, dedup=False)
    assert np.sum(radial_error(loose.points[loose.ref_views == bad]) > 0.05) > 500


def test_dedup_reduces_duplicates_and_is_deterministic():
    cams, depths, confs, sources = sphere_scene()
    a = fuse_views(depths, confs, cams, None, sources, dedup=True)
    b = fuse_views(depths, confs, cams, None, sources, dedup=True)
    c = fuse_views(depths, confs, cams, None, sources, dedup=False)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.num_views, b.num_views)
    assert len(c.points) > 1.5 * len(a.points)
    assert sum(v["already_fused"] for v in a.stats["per_view"]) > 0
    assert all(v["already_fused"] == 0 for v in c.stats["per_view"])


def assert_same_fusion(a, b, atol=1e-6):
    """Two fusion results equal: the same points in the same order (positions within ``atol``, the
    last bits of the projections may differ), views, colours, and stats."""
    assert a.stats == b.stats
    assert np.array_equal(a.ref_views, b.ref_views) and np.array_equal(a.num_views, b.num_views)
    assert np.allclose(a.points, b.points, rtol=0, atol=atol)
    assert np.allclose(a.normals, b.normals, rtol=0, atol=atol)
    assert np.array_equal(a.colors, b.colors)


def uneven_sphere_scene():
    """The sphere scene made harder: a noisy view, an unconfident region, random colours and a
    view without, a mask, uneven source lists and a view without sources."""
    cams, depths, confs, sources = sphere_scene(n=8)
    rng = np.random.default_rng(3)
    depths[3] = depths[3] * (1 + 0.01 * rng.standard_normal(depths[3].shape)).astype(np.float32)
    confs[5] = np.where(rng.random(confs[5].shape) < 0.3, 0.5, confs[5]).astype(np.float32)
    colors = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in cams]
    colors[2] = None
    masks = [None] * len(cams)
    masks[1] = np.ones((48, 64), bool)
    masks[1][:, :20] = False
    sources = [s[: 3 + i % 5] for i, s in enumerate(sources)]
    sources[6] = []
    return cams, depths, confs, colors, masks, sources


@pytest.mark.parametrize("dedup", [True, False])
def test_batched_fusion_equals_the_plain_loop(dedup):
    """fuse_views checks all sources of a reference at once and sums at the end; the plain
    per-(reference, source) loop (tests/fuse_reference.py, the fuser before that rewrite) gives
    the same cloud: with colours, masks, a noisy view, an unconfident region, uneven source lists."""
    from fuse_reference import fuse_views_plain

    cams, depths, confs, colors, masks, sources = uneven_sphere_scene()
    for kw in ({}, {"min_views": 2}, {"min_views": 1, "max_reproj_error": 0.7}, {"max_normal_error": 10.0}):
        a = fuse_views_plain(depths, confs, cams, colors, sources, masks=masks, dedup=dedup, **kw)
        b = fuse_views(depths, confs, cams, colors, sources, masks=masks, dedup=dedup, **kw)
        assert a.stats["num_points"] > (500 if "max_normal_error" in kw else 1000)
        assert_same_fusion(a, b)
    # colours may be futures, resolved at the end
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(2) as pool:
        futures = [pool.submit(lambda c=c: c) for c in colors]
        assert_same_fusion(b, fuse_views(depths, confs, cams, futures, sources, masks=masks, dedup=dedup, **kw))


def test_batched_fusion_equals_the_plain_loop_views_of_different_sizes():
    """Sources of other sizes than the reference (and than each other): the flat indices into
    the concatenated views stay in each view's own grid."""
    from fuse_reference import fuse_views_plain

    cams = ring_cameras(6)
    cams = [c if i % 2 == 0 else c.scaled(0.75) for i, c in enumerate(cams)]
    cams[3] = cams[3].cropped(4.0, 2.0, cams[3].width - 10, cams[3].height - 6)
    depths = [sphere_hits(c)[0] for c in cams]
    confs = [(d > 0).astype(np.float32) for d in depths]
    sources = [[j for j in range(6) if j != i] for i in range(6)]
    colors = [np.full((c.height, c.width, 3), 40 * i, np.uint8) for i, c in enumerate(cams)]
    a = fuse_views_plain(depths, confs, cams, colors, sources, min_views=2)
    b = fuse_views(depths, confs, cams, colors, sources, min_views=2)
    assert a.stats["num_points"] > 1000
    assert_same_fusion(a, b)


def test_fusion_colour_future_of_the_wrong_shape():
    from concurrent.futures import Future

    cams = plane_cameras([0.0, 0.2])
    depths = [plane_depth(c) for c in cams]
    f = Future()
    f.set_result(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="colour image 1"):
        fuse_views(depths, None, cams, [np.zeros((30, 40, 3), np.uint8), f], [[1], [0]], min_views=2)


# --- each criterion alone ---------------------------------------------------------------------

def test_relative_depth_check():
    # two cameras at the same centre: reprojection error is ~0 for any depth, only the depth test can reject
    K = np.array([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]])
    ref = Camera(K, np.eye(3), np.zeros(3), 40, 30)
    ang = np.radians(2.0)
    Ry = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    src = Camera(K, Ry, np.zeros(3), 40, 30)
    # exact depth of the plane z = 5 (ref frame) seen by the rotated camera
    uv = src.pixel_grid().reshape(-1, 2)
    rays = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(K).T @ src.R
    d_src = (5.0 / rays[:, 2]).reshape(30, 40).astype(np.float32)
    ones = np.ones((30, 40), np.float32)
    kw = dict(min_views=2, dedup=False)
    good = fuse_views([plane_depth(ref), d_src], [ones, ones], [ref, src], None, [[1], []], **kw)
    assert np.sum(good.ref_views == 0) > 0.8 * 40 * 30
    off = fuse_views([plane_depth(ref), d_src * 1.03], [ones, ones], [ref, src], None, [[1], []], **kw)
    assert off.stats["num_points"] == 0
    # 3 % is accepted with a looser threshold, so the rejection above was the depth test's
    ok = fuse_views([plane_depth(ref), d_src * 1.03], [ones, ones], [ref, src], None, [[1], []],
                    max_rel_depth_diff=0.05, **kw)
    assert ok.stats["num_points"] > 0.8 * 40 * 30


def test_reprojection_check():
    # fronto-parallel plane, every depth agrees, so only the reprojection test can reject: the
    # 0.25 m baseline is a 2.5 px disparity, so the nearest source pixel is 0.5 px off in the reference
    ref, src = plane_cameras([0.0, 0.25])
    d = [plane_depth(ref), plane_depth(src)]
    ones = [np.ones((30, 40), np.float32)] * 2
    kw = dict(min_views=2, dedup=False)
    good = fuse_views(d, ones, [ref, src], None, [[1], []], max_reproj_error=0.6, **kw)
    assert good.stats["num_points"] > 0.8 * 40 * 30
    assert np.allclose(good.points[:, 2], 5.0, atol=1e-5)
    strict = fuse_views(d, ones, [ref, src], None, [[1], []], max_reproj_error=0.4, **kw)
    assert strict.stats["num_points"] == 0


def test_normal_check():
    """A source whose depth map is a plane tilted by 20 deg about the line x = 0 of the true plane
    z = 5 agrees in depth near that line only; there the normal check decides: 10 deg rejects it,
    30 deg and no check keep it.  The other source sees the true plane (normals equal)."""
    cams = plane_cameras([0.0, 0.2, 0.4])
    tilt = np.radians(20.0)
    src = cams[2]
    uv = src.pixel_grid().reshape(-1, 2)
    rays = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(src.K).T @ src.R  # camera z = 1
    C = src.center
    # the tilted plane z = 5 + tan(tilt) x (world): C_z + d r_z = 5 + tan(tilt) (C_x + d r_x)
    d_tilted = (5 + np.tan(tilt) * C[0] - C[2]) / (rays[:, 2] - np.tan(tilt) * rays[:, 0])
    depths = [plane_depth(cams[0]), plane_depth(cams[1]), d_tilted.reshape(30, 40).astype(np.float32)]
    kw = dict(min_views=3, dedup=False)
    sources = [[1, 2], [], []]
    none = fuse_views(depths, None, cams, None, sources, **kw)
    wide = fuse_views(depths, None, cams, None, sources, max_normal_error=30.0, **kw)
    narrow = fuse_views(depths, None, cams, None, sources, max_normal_error=10.0, **kw)
    assert none.stats["num_points"] >= 30   # a band along x = 0, every row
    assert np.all(np.abs(none.points[:, 0]) < 0.2)
    assert wide.stats["num_points"] == none.stats["num_points"]
    assert narrow.stats["num_points"] == 0
    with pytest.raises(ValueError, match="max_normal_error"):
        fuse_views(depths, None, cams, None, sources, max_normal_error=-1.0, **kw)
    # 180 deg or more is no check
    assert fuse_views(depths, None, cams, None, sources, max_normal_error=180.0, **kw).stats == none.stats


@pytest.mark.parametrize("low_in", ["all", "sources"])
def test_min_confidence(low_in):
    cams = plane_cameras([0.0, 0.2, 0.4])
    depths = [plane_depth(c) for c in cams]
    confs = []
    for i in range(3):
        c = np.ones((30, 40), np.float32)
        if low_in == "all" or i > 0:
            c[:15] = 0.5  # top half: world y < 0
        confs.append(c)
    sources = [[1, 2], [0, 2], [0, 1]]
    res = fuse_views(depths, confs, cams, None, sources, min_confidence=0.8, min_views=2)
    assert res.stats["num_points"] > 0.4 * 40 * 30
    assert np.all(res.points[:, 1] > 0)  # nothing from the low-confidence half
    # and the same scene with a lower threshold fuses the top half too
    res = fuse_views(depths, confs, cams, None, sources, min_confidence=0.4, min_views=2)
    assert np.sum(res.points[:, 1] < 0) > 0.3 * 40 * 30


def test_min_views_counts_the_reference():
    cams = plane_cameras([0.0, 0.2])
    depths = [plane_depth(c) for c in cams]
    ones = [np.ones((30, 40), np.float32)] * 2
    colors = [np.full((30, 40, 3), 100, np.uint8), np.full((30, 40, 3), 200, np.uint8)]
    none = fuse_views(depths, ones, cams, colors, [[1], [0]], min_views=3)
    assert none.stats["num_points"] == 0 and none.points.shape == (0, 3)
    two = fuse_views(depths, ones, cams, colors, [[1], [0]], min_views=2)
    assert two.stats["num_points"] > 0.8 * 40 * 30
    assert np.all(two.num_views == 2) and two.stats["views_histogram"] == {2: len(two.points)}
    assert np.all(two.colors == 150)  # the mean of both views' colours
    assert np.allclose(two.normals, [0, 0, -1], atol=1e-5)  # plane facing the cameras


def test_masks_exclude_pixels():
    cams = plane_cameras([0.0, 0.2])
    depths = [plane_depth(c) for c in cams]
    ones = [np.ones((30, 40), np.float32)] * 2
    mask = np.ones((30, 40), bool)
    mask[:15] = False
    res = fuse_views(depths, ones, cams, None, [[1], [0]], min_views=2, masks=[mask, None])
    assert res.stats["num_points"] > 0 and np.all(res.points[:, 1] > 0)


def test_bad_inputs():
    cams = plane_cameras([0.0, 0.2])
    d = [plane_depth(c) for c in cams]
    with pytest.raises(ValueError, match="depth resolution"):
        fuse_views([d[0][:, :20], d[1]], None, cams, None, [[1], [0]])
    with pytest.raises(ValueError, match="invalid source"):
        fuse_views(d, None, cams, None, [[0], [0]])


# --- the stage ------------------------------------------------------------------------------

def make_workspace(root, n=8, W=64, H=48):
    """A workspace of n sphere views: images at 2x the depth resolution, top hemisphere red."""
    cams = ring_cameras(n, W, H)
    (root / "images").mkdir(parents=True)
    pairs = []
    for i, cam in enumerate(cams):
        big = cam.scaled(2.0)
        d_big, X_big = sphere_hits(big)
        img = np.zeros((big.height, big.width, 3), np.uint8)
        img[(d_big > 0) & (X_big[..., 2] > 0)] = (230, 20, 20)
        img[(d_big > 0) & (X_big[..., 2] <= 0)] = (20, 20, 230)
        write_image(root / "images" / f"{i:08d}.png", img)
        mvsnet.write_cam(root / "cams" / mvsnet.cam_filename(i), big.extrinsic, big.K, 2.0, 6.0)
        p = ws.depth_paths(root, i)
        depth = sphere_hits(cam)[0]
        write_pfm(p["depth"], depth)
        write_pfm(p["conf"], (depth > 0).astype(np.float32))
        mvsnet.write_cam(p["cam"], cam.extrinsic, cam.K, 2.0, 6.0)
        order = sorted((j for j in range(n) if j != i), key=lambda j: -cam.viewing_direction @ cams[j].viewing_direction)
        pairs.append([(j, float(n - k)) for k, j in enumerate(order)])
    mvsnet.write_pair(root / "pair.txt", pairs)
    return cams


def expected_fusion(root, n, **kw):
    depths, confs, cams = [], [], []
    from cider_pipeline.geometry import camera_from_mvsnet
    from cider_pipeline.io.pfm import read_pfm
    for i in range(n):
        p = ws.depth_paths(root, i)
        depths.append(read_pfm(p["depth"]))
        confs.append(read_pfm(p["conf"]))
        E, K, _ = mvsnet.read_cam(p["cam"])
        cams.append(camera_from_mvsnet(E, K, depths[-1].shape[1], depths[-1].shape[0]))
    pairs = mvsnet.read_pair(root / "pair.txt")
    sources = [[s for s, _ in pairs[i]] for i in range(n)]
    return fuse_views(depths, confs, cams, None, sources, **kw)


def test_main_writes_ply_and_resumes(tmp_path):
    root = tmp_path / "ws"
    make_workspace(root)
    s = fuse.main(root, progress=False)
    out = root / "fused.ply"
    expected = expected_fusion(root, 8)
    assert s["skipped"] is False and s["output"] == str(out)
    assert s["num_points"] == expected.stats["num_points"] > 1000
    assert s["views_histogram"] == expected.stats["views_histogram"]
    pts, cols, nrm = read_ply(out)
    assert len(pts) == s["num_points"]
    assert radial_error(pts).max() < 2e-3
    # colours come from the images (2x larger, resized to the depth grid, not flipped)
    top, bottom = pts[:, 2] > 0.15, pts[:, 2] < -0.15
    assert top.sum() > 100 and bottom.sum() > 100
    # (limb pixels are blended with the black background, so compare channels, not values)
    assert np.all(cols[top, 0] > 3 * cols[top, 2]) and np.median(cols[top, 0]) > 200
    assert np.all(cols[bottom, 2] > 3 * cols[bottom, 0]) and np.median(cols[bottom, 2]) > 200
    assert ws.read_record(root, "fuse")["settings"]["min_views"] == 3
    # without the normal check, the record's settings are those written before the option existed
    assert "max_normal_error" not in ws.read_record(root, "fuse")["settings"]
    assert s["settings"]["max_normal_error"] is None

    mtime = out.stat().st_mtime_ns
    again = fuse.main(root, progress=False)
    assert again["skipped"] is True and again["num_points"] == s["num_points"]
    assert again["views_histogram"] == s["views_histogram"]
    assert out.stat().st_mtime_ns == mtime
    assert fuse.main(root, progress=False, overwrite=True)["skipped"] is False
    changed = fuse.main(root, progress=False, min_views=4)
    assert changed["skipped"] is False
    assert changed["num_points"] == expected_fusion(root, 8, min_views=4).stats["num_points"]
    assert changed["num_points"] < s["num_points"]


def test_main_skips_views_without_depth(tmp_path, caplog):
    root = tmp_path / "ws"
    make_workspace(root)
    ws.depth_paths(root, 3)["depth"].unlink()
    with caplog.at_level(logging.WARNING, logger="cider_pipeline.fuse"):
        s = fuse.main(root, progress=False)
    assert s["skipped_views"] == ["00000003.png"] and s["num_views"] == 7
    assert "view 3" in caplog.text and s["num_points"] > 0


def test_main_without_depth_maps(tmp_path):
    root = tmp_path / "ws"
    make_workspace(root, n=4)
    for i in range(4):
        ws.depth_paths(root, i)["depth"].unlink()
    with pytest.raises(CiderError, match="no depth maps in .*run 'cider depth' first"):
        fuse.main(root, progress=False)


def test_main_empty_result_writes_valid_ply(tmp_path):
    root = tmp_path / "ws"
    make_workspace(root, n=4)
    s = fuse.main(root, progress=False, min_confidence=2.0, output=tmp_path / "empty.ply")
    assert s["num_points"] == 0 and s["views_histogram"] == {}
    pts, cols, nrm = read_ply(tmp_path / "empty.ply")
    assert pts.shape == (0, 3) and cols.shape == (0, 3)


def test_presets_and_unknown_preset(tmp_path):
    assert set(fuse.confs) >= {"fast", "default", "normals", "high"}
    assert fuse.confs["default"]["min_confidence"] == 0.8 and fuse.confs["default"]["min_views"] == 3
    assert fuse.confs["default"]["max_normal_error"] is None      # the paper's rules: no normal check
    assert fuse.confs["normals"]["max_normal_error"] == 10.0      # COLMAP's
    root = tmp_path / "ws"
    make_workspace(root, n=4)
    with pytest.raises(CiderError, match="unknown fusion preset"):
        fuse.main(root, "nope", progress=False)
    # the normal check: fewer points; 0 turns the preset's check off; a new angle refuses the old result
    root = tmp_path / "ws8"
    make_workspace(root, n=8)
    base = fuse.main(root, progress=False)
    normals = fuse.main(root, "normals", progress=False)
    assert not normals["skipped"] and normals["settings"]["max_normal_error"] == 10.0
    assert normals["num_points"] < base["num_points"]
    wide = fuse.main(root, "normals", max_normal_error=30, progress=False)
    assert normals["num_points"] < wide["num_points"] < base["num_points"]
    off = fuse.main(root, "normals", max_normal_error=0, progress=False)
    assert off["settings"]["max_normal_error"] is None and off["num_points"] == base["num_points"]
    assert fuse.main(root, "normals", max_normal_error=0, progress=False)["skipped"]
    assert not fuse.main(root, max_normal_error=45, progress=False)["skipped"]
    with pytest.raises(CiderError, match="max_normal_error"):
        fuse.main(root, max_normal_error=-3, progress=False)


# --- previews (cider_pipeline.preview) ---------------------------------------------------------

def test_depth_preview():
    depth = np.array([[1.0, 2.0, 4.0, 0.0], [1.0, np.nan, 4.0, -1.0]], np.float32)
    img = depth_preview(depth)
    assert img.shape == (2, 4, 3) and img.dtype == np.uint8
    assert np.all(img[:, 3] == 0) and np.all(img[1, 1] == 0)  # invalid: black
    near, far = img[0, 0].astype(int), img[0, 2].astype(int)
    assert near[0] > near[2] and far[2] > far[0]  # TURBO: near red, far blue
    # a fixed range gives the same colour to the same depth whatever else is in the map
    a = depth_preview(np.array([[2.0, 3.0]]), dmin=1.0, dmax=4.0)
    b = depth_preview(np.array([[2.0, 100.0]]), dmin=1.0, dmax=4.0)
    assert np.array_equal(a[0, 0], b[0, 0])
    assert not np.any(depth_preview(np.zeros((3, 3))))


def test_confidence_preview():
    conf = np.array([[0.0, 0.5, 1.0, np.nan]], np.float32)
    img = confidence_preview(conf)
    assert img.shape == (1, 4, 3) and img.dtype == np.uint8
    assert np.all(img[0, 3] == 0)
    assert len({tuple(p) for p in img[0, :3]}) == 3
    assert img[0, 2].astype(int).sum() > img[0, 0].astype(int).sum()  # confident is brighter


def test_colors_follow_a_scaled_and_cropped_depth_camera():
    H, W = 48, 64
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = 2 * np.arange(W)[None, :]
    img[..., 1] = 2 * np.arange(H)[:, None]
    cam = Camera(np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]]), np.eye(3), np.zeros(3), W, H)
    # plain half-size: depth pixel c averages image columns 2c, 2c+1
    half = fuse.colors_at_depth_resolution(img, cam, cam.scaled(0.5))
    assert half.shape == (24, 32, 3)
    assert np.allclose(half[0, :, 0], 4 * np.arange(32) + 1, atol=1)
    # half size, then cropped by (3, 2) depth pixels: depth pixel (r, c) is image pixel (2r+4.5, 2c+6.5)
    crop = fuse.colors_at_depth_resolution(img, cam, cam.scaled(0.5).cropped(3, 2, 20, 16))
    assert crop.shape == (16, 20, 3)
    assert np.allclose(crop[..., 0], (4 * np.arange(20) + 13)[None, :], atol=1)
    assert np.allclose(crop[..., 1], (4 * np.arange(16) + 9)[:, None], atol=1)


def test_main_with_object_masks(tmp_path, caplog):
    root = tmp_path / "ws"
    cams = make_workspace(root)
    full = fuse.main(root, progress=False)
    mdir = tmp_path / "masks"
    mdir.mkdir()
    for i, cam in enumerate(cams[:-1]):  # DTU-style names (000.png for 00000000.png); the last view has none
        big = cam.scaled(2.0)
        d_big, X_big = sphere_hits(big)
        write_image(mdir / f"{i:03d}.png", np.repeat(((d_big > 0) & (X_big[..., 2] > 0.1))[..., None] * 255,
                                                      3, -1).astype(np.uint8))
    with caplog.at_level(logging.WARNING, logger="cider_pipeline.fuse"):
        s = fuse.main(root, progress=False, masks=mdir)
    assert "no mask for view 7" in caplog.text
    pts, _, _ = read_ply(root / "fused.ply")
    assert 0 < s["num_points"] < full["num_points"]
    # only the last view (no mask) can add points below z = 0.1; masked pixels are no evidence either
    below = pts[:, 2] < 0.05
    assert below.mean() < 0.1
    assert fuse.main(root, progress=False, masks=mdir)["skipped"] is True
    write_image(mdir / "000.png", np.zeros((96, 128, 3), np.uint8))  # a changed mask: fused again
    assert fuse.main(root, progress=False, masks=mdir)["skipped"] is False
    assert set(fuse.find_masks(mdir, ["00000001.png", "x.png"])) == {"00000001.png"}
    with pytest.raises(CiderError, match="does not exist"):
        fuse.main(root, progress=False, masks=tmp_path / "nope")


def test_read_mask_keeps_only_depth_pixels_wholly_inside(tmp_path):
    # a 32x16 image whose object is the columns x < 13: at 1/4 resolution (8x4 depth pixels of 4x4
    # image pixels) depth columns 0-2 (image x 0-11) are wholly object, column 3 (x 12-15)
    # straddles the silhouette and is dropped, as are all columns beyond
    img = np.zeros((16, 32, 3), np.uint8)
    img[:, :13] = 255
    write_image(tmp_path / "m.png", img)
    cam = Camera(np.array([[40.0, 0, 16], [0, 40.0, 8], [0, 0, 1]]), np.eye(3), np.zeros(3), 32, 16)
    m = fuse.read_mask(tmp_path / "m.png", cam, cam.scaled(0.25))
    assert m.shape == (4, 8)
    np.testing.assert_array_equal(m[0], [1, 1, 1, 0, 0, 0, 0, 0])
    assert (m == m[0]).all()
    # a depth grid cropped by one depth pixel on the left sees the same columns shifted by one
    crop = fuse.read_mask(tmp_path / "m.png", cam, cam.scaled(0.25).cropped(1, 0, 6, 4))
    np.testing.assert_array_equal(crop[0], [1, 1, 0, 0, 0, 0])
    # a mask file at twice the image size gives the same result; soft grey >= 128 is object
    big = np.repeat(np.repeat(img, 2, 0), 2, 1)
    big[:, 26:] = 127
    write_image(tmp_path / "big.png", big)
    np.testing.assert_array_equal(fuse.read_mask(tmp_path / "big.png", cam, cam.scaled(0.25)), m)


def test_jpeg_colours_decoded_reduced_match_full_decoding(tmp_path):
    """colors_of_view decodes a JPEG at 1/2, 1/4 or 1/8 (libjpeg's DCT scaling) where the depth
    map is that small: within 8 grey levels (mean < 0.5) of decoding whole + INTER_AREA; a PNG
    is decoded whole, identical."""
    import cv2

    from conftest import EXAMPLE
    from cider_pipeline.io.images import read_image

    rgb = read_image(sorted(EXAMPLE.iterdir())[0])  # 640x480
    jpg, png = tmp_path / "a.jpg", tmp_path / "a.png"
    cv2.imwrite(str(jpg), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    write_image(png, rgb)
    K = np.array([[700.0, 0, 320], [0, 700, 240], [0, 0, 1]])
    image_cam = Camera(K, np.eye(3), np.zeros(3), 640, 480)
    for depth_cam, factor in [(image_cam.scaled(0.25), 4), (image_cam.scaled(0.3), 1), (image_cam.scaled(1 / 6), 2),
                              (image_cam.scaled(0.125), 8), (image_cam.scaled(0.6), 1),
                              (image_cam.scaled(0.25).cropped(0.375, 0.375, 159, 119), 4)]:
        assert fuse.jpeg_reduction(jpg, image_cam, depth_cam) == factor
        full = fuse.colors_at_depth_resolution(read_image(jpg), image_cam, depth_cam).astype(int)
        diff = np.abs(fuse.colors_of_view(jpg, image_cam, depth_cam).astype(int) - full)
        assert diff.max() <= 8 and diff.mean() < 0.5, (factor, diff.max(), diff.mean())
        assert fuse.jpeg_reduction(png, image_cam, depth_cam) == 1
        assert np.array_equal(fuse.colors_of_view(png, image_cam, depth_cam),
                              fuse.colors_at_depth_resolution(rgb, image_cam, depth_cam))


def test_main_checks_the_sources_depth_uses(tmp_path, monkeypatch):
    # view 0's sources after the first two score 1-2 % of the best: fusion leaves them out, as
    # `cider depth` does; min_source_score=0 brings them back (and the PLY is out of date)
    root = tmp_path / "ws"
    n = 8
    make_workspace(root, n)
    pairs = mvsnet.read_pair(root / "pair.txt")
    pairs[0] = [(s, sc if k < 2 else 0.1 / k) for k, (s, sc) in enumerate(pairs[0])]
    mvsnet.write_pair(root / "pair.txt", [pairs[i] for i in range(n)])
    seen = []
    orig = fuse.fuse_views

    def recording(depths, confs, cameras, colors, sources, *a, **k):
        seen.append([list(s) for s in sources])
        return orig(depths, confs, cameras, colors, sources, *a, **k)

    monkeypatch.setattr(fuse, "fuse_views", recording)
    fuse.main(root, progress=False)
    assert seen[-1][0] == [s for s, _ in pairs[0][:2]]
    assert all(seen[-1][i] == [s for s, _ in pairs[i]] for i in range(1, n))  # scores 8..2 of 8: all kept
    s = fuse.main(root, progress=False, min_source_score=0.0)
    assert not s["skipped"] and seen[-1][0] == [s_ for s_, _ in pairs[0]]
    with pytest.raises(CiderError, match="min_source_score"):
        fuse.main(root, progress=False, min_source_score=-1)
