"""fuse_views (cider_pipeline.fuse.consistency) on analytic scenes (tests/fuse/fuse_scenes.py):
the points lie on the surface and cover it, each criterion of the consistency rule rejects what
it should, and the batched fuser equals the plain per-pair loop (tests/fuse/fuse_reference.py)."""
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np
import pytest

from cider_pipeline.fuse import fuse_views
from cider_pipeline.geometry import Camera

from fuse_reference import fuse_views_plain
from fuse_scenes import (floater_scene, plane_cameras, plane_depth, radial_error, ring_cameras, sphere_hits,
                         sphere_scene, uneven_sphere_scene)


# --- sphere --------------------------------------------------------------------------------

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


@pytest.mark.parametrize("dedup", [True, False])
def test_batched_fusion_equals_the_plain_loop(dedup):
    """fuse_views checks all sources of a reference at once and sums at the end; the plain
    per-(reference, source) loop (tests/fuse/fuse_reference.py) gives the same cloud: with
    colours, masks, a noisy view, an unconfident region, uneven source lists."""
    cams, depths, confs, colors, masks, sources = uneven_sphere_scene()
    for kw in ({}, {"min_views": 2}, {"min_views": 1, "max_reproj_error": 0.7}, {"max_normal_error": 10.0},
               {"free_space_margin": 0.001, "free_space_views": 1}):  # (drops a few of the noisy view's)
        a = fuse_views_plain(depths, confs, cams, colors, sources, masks=masks, dedup=dedup, **kw)
        b = fuse_views(depths, confs, cams, colors, sources, masks=masks, dedup=dedup, **kw)
        assert a.stats["num_points"] > (500 if "max_normal_error" in kw else 1000)
        assert_same_fusion(a, b)
    # colours may be futures, resolved at the end
    with ThreadPoolExecutor(2) as pool:
        futures = [pool.submit(lambda c=c: c) for c in colors]
        assert_same_fusion(b, fuse_views(depths, confs, cams, futures, sources, masks=masks, dedup=dedup, **kw))


def test_batched_fusion_equals_the_plain_loop_views_of_different_sizes():
    """Sources of other sizes than the reference (and than each other): the flat indices into
    the concatenated views stay in each view's own grid."""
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
    cams = plane_cameras([0.0, 0.2])
    depths = [plane_depth(c) for c in cams]
    f = Future()
    f.set_result(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="colour image 1"):
        fuse_views(depths, None, cams, [np.zeros((30, 40, 3), np.uint8), f], [[1], [0]], min_views=2)


# --- each criterion alone ------------------------------------------------------------------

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


def test_free_space_check_drops_a_floater_and_keeps_the_plane():
    """A square at z = 4 in the depth maps of views 0-2 only, over the plane z = 5 that views 3
    and 4 see through it: the consistency check fuses the square from view 0 (views 1 and 2
    agree); the free-space check drops exactly those points, since views 3 and 4 (not sources
    of view 0) see the plane behind them; every plane point stays.  The plain loop agrees."""
    cams, depths = floater_scene()
    sources = [[1, 2], [], [], [], []]
    kw = dict(min_views=3, dedup=False)
    off = fuse_views(depths, None, cams, None, sources, **kw)
    on = fuse_views(depths, None, cams, None, sources, free_space_margin=0.0075, **kw)
    square = np.abs(off.points[:, 2] - 4.0) < 1e-3
    assert square.sum() > 100 and np.all(np.abs(off.points[~square, 2] - 5.0) < 1e-3)
    assert off.stats["free_space_dropped"] is None
    assert on.stats["free_space_dropped"] == square.sum()
    assert on.points.tobytes() == off.points[~square].tobytes()
    assert np.array_equal(on.ref_views, off.ref_views[~square]) and np.array_equal(on.colors, off.colors[~square])
    assert_same_fusion(on, fuse_views_plain(depths, None, cams, None, sources, free_space_margin=0.0075, **kw))
    # one view seeing through is not enough with two required, and is with one
    cams, depths = floater_scene(seen_by=(0, 1, 2, 3))
    assert fuse_views(depths, None, cams, None, sources, free_space_margin=0.0075, **kw).stats["free_space_dropped"] == 0
    one = fuse_views(depths, None, cams, None, sources, free_space_margin=0.0075, free_space_views=1, **kw)
    assert one.stats["free_space_dropped"] == square.sum()
    # a margin larger than the gap (20 % of the plane's depth) is no evidence
    cams, depths = floater_scene()
    assert fuse_views(depths, None, cams, None, sources, free_space_margin=0.25, **kw).stats["free_space_dropped"] == 0


def test_free_space_check_skips_views_that_cannot_see_a_reference(monkeypatch):
    """Two groups of views 8 m apart: a reference's points are not projected into the views of
    the other group (their bounding box falls outside those images), with the same result as
    the plain loop, which projects every point into every view."""
    from cider_pipeline.fuse import consistency

    cams, depths = floater_scene(xs=(0.0, 0.2, 0.4, 0.6, 0.8, 8.0, 8.2, 8.4))
    sources = [[1, 2], [], [], [], [], [6, 7], [], []]
    kw = dict(min_views=3, dedup=False, free_space_margin=0.0075)
    projected = []
    real = consistency._in_free_space
    monkeypatch.setattr(consistency, "_in_free_space", lambda X, *a: projected.append(X.shape[1]) or real(X, *a))
    res = fuse_views(depths, None, cams, None, sources, **kw)
    total = res.stats["num_points"] + res.stats["free_space_dropped"]
    assert res.stats["free_space_dropped"] > 100 and np.sum(res.ref_views == 5) > 300
    assert len(projected) == 8 and max(projected) < total  # no view sees both groups
    assert_same_fusion(res, fuse_views_plain(depths, None, cams, None, sources, **kw))
    # the test itself: a box wholly right of the image, one straddling it, one behind the camera
    P = consistency._projection(cams[0])
    box = lambda lo, hi: np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), -1).reshape(1, 8, 3)  # noqa: E731
    assert not consistency._may_fall_inside(box((3.0, 0, 4), (4.0, 1, 6)), (30, 40), P)[0]
    assert consistency._may_fall_inside(box((1.0, 0, 4), (3.0, 1, 6)), (30, 40), P)[0]
    assert consistency._may_fall_inside(box((3.0, 0, -6), (4.0, 1, -4)), (30, 40), P)[0]


def test_free_space_check_needs_confident_evidence_in_front_not_behind():
    """Views that see through the square but are not confident there give no evidence; a
    view whose surface lies *in front of* a point (an occluder) is no evidence against it."""
    cams, depths = floater_scene()
    sources = [[1, 2], [], [], [], []]
    kw = dict(min_views=3, dedup=False, free_space_margin=0.0075)
    confs = [np.ones(d.shape, np.float32) for d in depths]
    for i in (3, 4):  # unconfident where they see the plane behind the square
        seen = floater_scene(seen_by=(i,))[1][i] < 4.5
        confs[i][seen] = 0.5
    assert fuse_views(depths, confs, cams, None, sources, **kw).stats["free_space_dropped"] == 0
    # an occluder at z = 3 in views 3 and 4 only, in front of the whole plane: the plane's points
    # lie behind their surfaces, so nothing is dropped (the square's included: behind too)
    occluded = [d if i < 3 else np.full(d.shape, 3.0, np.float32) for i, d in enumerate(depths)]
    res = fuse_views(occluded, None, cams, None, sources, **kw)
    assert res.stats["free_space_dropped"] == 0 and res.stats["num_points"] > 600


def test_free_space_check_keeps_a_clean_surface():
    """The sphere seen by 8 views: no point lies in front of any view's surface (the window's
    minimum covers the silhouettes, where the nearest pixel may miss the sphere), so the
    free-space check drops nothing, and bad settings are refused."""
    cams, depths, confs, sources = sphere_scene()
    off = fuse_views(depths, confs, cams, None, sources)
    on = fuse_views(depths, confs, cams, None, sources, free_space_margin=0.0075, free_space_views=1)
    assert on.stats["free_space_dropped"] == 0 and on.points.tobytes() == off.points.tobytes()
    for bad in ({"free_space_margin": 0.0}, {"free_space_margin": 1.5}, {"free_space_margin": 0.01, "free_space_views": 0}):
        with pytest.raises(ValueError, match="free_space"):
            fuse_views(depths, confs, cams, None, sources, **bad)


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


def test_free_space_keep_on_pieces_of_the_cloud_keeps_what_the_whole_run_keeps():
    """Tiles fuse without the free-space check and check their merged points chunk by chunk
    (fuse.main): a rule per point, so the points kept from any split of the unchecked cloud are
    exactly those the checked run in one piece keeps."""
    from cider_pipeline.fuse.consistency import ViewMaps, free_space_keep

    cams, depths = floater_scene()
    sources = [[1, 2], [], [], [], []]
    kw = dict(min_views=3, dedup=False)
    off = fuse_views(depths, None, cams, None, sources, **kw)
    on = fuse_views(depths, None, cams, None, sources, free_space_margin=0.0075, **kw)
    assert 0 < on.stats["free_space_dropped"] < len(off.points)
    shapes = [d.shape for d in depths]
    load = lambda i: ViewMaps(depths[i], None, cams[i])  # noqa: E731
    cut = len(off.points) // 3  # pieces of unequal size, the square in one of them
    keep = np.concatenate([free_space_keep(off.points[a:b], shapes, load, min_confidence=0.8, margin=0.0075)
                           for a, b in ((0, cut), (cut, 2 * cut + 7), (2 * cut + 7, len(off.points)))])
    assert off.points[keep].tobytes() == on.points.tobytes()
    assert np.count_nonzero(~keep) == on.stats["free_space_dropped"]
