"""Fusion in tiles (cider_pipeline.fuse.tiles): the tiles' points, with their undecided pixels
settled across tiles, are the one-piece run's, the same bytes in the same order, on a scene of
planes and boxes whose tiles cut through surfaces, at any margin; a partition without the doubt
tracking is not, nor is one settled without the links."""
import numpy as np
import pytest

from cider_pipeline.fuse import kernel, tiles
from cider_pipeline.fuse.consistency import Region, ViewMaps, fuse_streamed, link_distance
from cider_pipeline.geometry import Camera
from cider_pipeline.io.ply import write_ply

from fuse_scenes import city_scene, uneven_sphere_scene

FIELDS = ("points", "colors", "normals", "num_views", "ref_views", "ref_pixels")


@pytest.fixture(scope="module")
def city():
    cams, depths, confs, colors, sources = city_scene(n=24)
    shapes = [d.shape for d in depths]

    def load(i):
        return ViewMaps(depths[i], confs[i], cams[i], colors[i])

    return shapes, load, sources


def assert_same(a, b):
    for k in FIELDS:
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
        assert getattr(a, k).dtype == getattr(b, k).dtype, k


@pytest.mark.parametrize("grid, margin", [((2, 2, 1), None), ((3, 3, 1), None), ((2, 2, 2), None),
                                          ((3, 3, 1), 0.0), ((2, 3, 2), 0.05)])
def test_tiles_give_the_one_piece_ply_bytes(city, grid, margin, tmp_path):
    shapes, load, sources = city
    one = fuse_streamed(shapes, load, sources, len(shapes), pixels=True)
    tiled = tiles.fuse_tiled(shapes, load, sources, len(shapes), grid, margin=margin, max_undecided_share=None)
    assert len(one.points) > 5000
    assert_same(one, tiled)
    assert tiled.stats["per_view"] == one.stats["per_view"]
    assert tiled.stats["views_histogram"] == one.stats["views_histogram"]
    write_ply(tmp_path / "one.ply", one.points, one.colors, one.normals)
    write_ply(tmp_path / "tiled.ply", tiled.points, tiled.colors, tiled.normals)
    assert (tmp_path / "one.ply").read_bytes() == (tmp_path / "tiled.ply").read_bytes()
    # the cuts go through the surfaces: at least four tiles hold points (2x2x2: the boxes' tops above)
    assert sum(t["points"] > 0 for t in tiled.stats["tiles"]) >= 4


def test_a_partition_without_the_margin_logic_differs(city):
    """Each tile fused alone (its own pixels the only references, no doubt tracked): points at
    the borders come out twice (the pixels a neighbour's point used are fused again) and some
    are lost (a pixel used here by a point that the one-piece run does not emit)."""
    shapes, load, sources = city
    one = fuse_streamed(shapes, load, sources, len(shapes), pixels=True)
    s = tiles.survey(shapes, load, min_confidence=0.8, max_rel_depth_diff=0.01, max_reproj_error=1.0)
    p = tiles.plan(s, (3, 3, 1))
    naive = []
    for t in p.tiles:
        box = (t.lo, t.hi)
        naive.append(fuse_streamed(shapes, load, sources, len(shapes), refs=tiles.references(s, box),
                                   region=Region(run=box, own=box, link=0.0)))
    assert sum(len(r.points) for r in naive) != len(one.points)
    keys = {(int(r), int(q)) for x in naive for r, q in zip(x.ref_views, x.ref_pixels)}
    one_keys = {(int(r), int(q)) for r, q in zip(one.ref_views, one.ref_pixels)}
    assert keys - one_keys and one_keys - keys


def test_with_no_margin_the_undecided_pixels_are_settled_across_tiles(city):
    """Tiles fused with no margin leave many pixels undecided (their points' fate depends on the
    neighbours'); resolve settles them to the one-piece points.  Settling them without the links
    (every undecided point fused) gives other points: the links carry the decisions."""
    shapes, load, sources = city
    one = fuse_streamed(shapes, load, sources, len(shapes), pixels=True)
    s = tiles.survey(shapes, load, min_confidence=0.8, max_rel_depth_diff=0.01, max_reproj_error=1.0)
    p = tiles.plan(s, (3, 3, 1))
    parts = [tiles.fuse_tile(p, s, t, shapes, load, sources, len(shapes), margin=0.0, max_undecided_share=None)
             for t in p.tiles]
    assert sum(q.undecided for q in parts) > 5000
    settled, _ = tiles.resolve([q.doubt for q in parts], len(shapes))
    assert len(settled.points) > 1000
    merged = [np.concatenate([c[k] for c in tiles.merge(parts + [settled], len(shapes))]) for k in range(6)]
    for k, a in zip(FIELDS, merged):
        assert np.array_equal(a, getattr(one, k)), k
    unlinked = [{**q.doubt, "src": q.doubt["src"][:0], "dst": q.doubt["dst"][:0], "certain": q.doubt["certain"][:0]}
                for q in parts]
    wrong, _ = tiles.resolve(unlinked, len(shapes))
    assert len(wrong.points) > len(settled.points)
    # one link distance of margin: fewer undecided, the same points
    box = tiles.run_box(p, p.tiles[4], p.link)
    r = fuse_streamed(shapes, load, sources, len(shapes), refs=tiles.references(s, box),
                      region=Region(run=box, own=(p.tiles[4].lo, p.tiles[4].hi), link=p.link))
    assert 0 < r.stats["undecided"] < parts[4].undecided


def test_a_tile_with_too_much_undecided_grows_its_margin(city, monkeypatch):
    """Allowed no undecided pixel, the tiles double their margin until they decide everything
    themselves: the same points, none left to resolve."""
    shapes, load, sources = city
    one = fuse_streamed(shapes, load, sources, len(shapes), pixels=True)
    monkeypatch.setattr(tiles, "MIN_UNDECIDED_CAP", 0)
    tiled = tiles.fuse_tiled(shapes, load, sources, len(shapes), (3, 3, 1), margin=0.0, max_undecided_share=0.0)
    assert_same(one, tiled)
    assert all(t["undecided"] == 0 for t in tiled.stats["tiles"])
    assert max(t["tries"] for t in tiled.stats["tiles"]) >= 3


def test_tiles_with_few_views_in_memory_and_without_the_kernel(city, monkeypatch):
    """Views dropped and read again keep their doubt as they keep their used pixels; the numpy
    code gives the same points."""
    shapes, load, sources = city
    one = fuse_streamed(shapes, load, sources, len(shapes), pixels=True)
    assert_same(one, tiles.fuse_tiled(shapes, load, sources, 2, (2, 2, 1), margin=0.0, max_undecided_share=None))
    monkeypatch.setattr(kernel, "KERNEL", None)
    assert_same(one, tiles.fuse_tiled(shapes, load, sources, 2, (3, 2, 1), margin=0.0, max_undecided_share=None))


def test_without_dedup_the_first_margin_suffices(city):
    shapes, load, sources = city
    one = fuse_streamed(shapes, load, sources, len(shapes), dedup=False, pixels=True)
    tiled = tiles.fuse_tiled(shapes, load, sources, len(shapes), (3, 3, 1), dedup=False)
    assert_same(one, tiled)
    assert all(t["undecided"] == 0 for t in tiled.stats["tiles"])


def test_the_link_distance_bounds_the_farthest_consistent_pair():
    """A reference pixel at the image corner at depth d, a source point 0.9999 px from it
    (outward) and 0.9999 % deeper: just consistent, and the distance between them is within the
    bound, and the bound within 25 % of it."""
    f, W, H, d = 50.0, 40, 30, 5.0
    cam = Camera(np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]]), np.eye(3), np.zeros(3), W, H)
    L = link_distance(cam, d, 0.01, 1.0)
    Ki = np.linalg.inv(cam.K)
    c = np.array([0.5, 0.5])
    X_r = Ki @ np.array([*c, 1.0]) * d
    out = (c - [W / 2, H / 2]) / np.linalg.norm(c - [W / 2, H / 2])  # away from the centre
    z = d * (1 + 0.009999)
    X_s = Ki @ np.array([*(c + 0.9999 * out), 1.0]) * z
    dist = np.linalg.norm(X_s - X_r)
    assert dist < L < 1.25 * dist  # the two terms are near orthogonal: their norms add up to more


def test_region_boxes_and_borders():
    reg = Region(run=((-1.0, -np.inf, -np.inf), (1.0, np.inf, 2.0)), own=((0, 0, 0), (1, 1, 1)), link=0.1)
    X = np.array([[0.0, 0.95, -0.95, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1e9, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 1.95]])
    assert reg.inside(X, reg.run).tolist() == [True, True, True, True, False, True]
    assert reg.inside(X, reg.own).tolist() == [True, True, False, False, False, False]
    assert reg.near_border(X).tolist() == [False, True, True, False, True, True]


def test_grid_for_cuts_the_longest_cells():
    assert tiles.grid_for(4, (2.0, 2.0, 0.5)) == (2, 2, 1)
    assert tiles.grid_for(9, (2.0, 2.0, 0.5)) == (3, 3, 1)
    assert tiles.grid_for(2, (1.0, 3.0, 0.5)) == (1, 2, 1)
    assert tiles.grid_for(1, (1.0, 1.0, 1.0)) == (1, 1, 1)
    with pytest.raises(ValueError):
        tiles.grid_for(0, (1.0, 1.0, 1.0))


@pytest.mark.parametrize("rules", [{"max_normal_error": 10.0}, {"min_views": 2, "max_rel_depth_diff": 0.02},
                                   {"min_views": 5, "max_reproj_error": 0.8}])
def test_tiles_under_other_rules(city, rules):
    shapes, load, sources = city
    one = fuse_streamed(shapes, load, sources, len(shapes), pixels=True, **rules)
    assert_same(one, tiles.fuse_tiled(shapes, load, sources, len(shapes), (3, 2, 1), margin=0.0,
                                      max_undecided_share=None, **rules))


def test_tiles_of_the_uneven_sphere():
    """Masks, a noisy view, unconfident regions, a view without colours and one without sources."""
    cams, depths, confs, colors, masks, sources = uneven_sphere_scene()
    shapes = [d.shape for d in depths]

    def load(i):
        return ViewMaps(depths[i], confs[i], cams[i], colors[i], masks[i])

    one = fuse_streamed(shapes, load, sources, len(shapes), pixels=True)
    for grid, margin in (((2, 2, 1), None), ((2, 2, 2), 0.0), (5, 0.1)):
        tiled = tiles.fuse_tiled(shapes, load, sources, len(shapes), grid, margin=margin, max_undecided_share=None)
        assert_same(one, tiled)
        assert tiled.stats["per_view"] == one.stats["per_view"]


def test_reference_pixels_are_the_points_pixels():
    """With min_views 1 and no sources each point is its reference pixel's back-projection:
    ref_pixels names that pixel (a tilted plane, depth varying across the image)."""
    cam = Camera(np.array([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]]), np.eye(3), np.zeros(3), 40, 30)
    rows, cols = np.mgrid[0:30, 0:40]
    depth = (4.0 + 0.05 * cols + 0.02 * rows).astype(np.float32)
    depth[3, 5] = 0  # a hole: the flat pixels after it are not the point positions
    r = fuse_streamed([depth.shape], lambda i: ViewMaps(depth, None, cam), [[]], 1, min_views=1, pixels=True)
    assert len(r.points) == 40 * 30 - 1
    v, u = np.divmod(r.ref_pixels, 40)
    d = depth[v, u].astype(np.float64)
    expected = np.stack([(u + 0.5 - 20) / 50 * d, (v + 0.5 - 15) / 50 * d, d], axis=1)
    assert np.allclose(r.points, expected, rtol=1e-6)


def test_memory_estimate_and_the_grid_for_a_budget(city):
    shapes, load, sources = city
    s = tiles.survey(shapes, load, min_confidence=0.8, max_rel_depth_diff=0.01, max_reproj_error=1.0)
    total = s.valid.sum()
    for grid in ((1, 1, 1), (2, 2, 1), (3, 2, 2)):  # each view's pixels are shared out whole
        assert tiles.own_pixels(s, tiles.plan(s, grid)).sum() == pytest.approx(total)
    # one tile: every view's tables (all 24 fit in 30 resident) and a point per valid pixel
    one = tiles.memory_estimate(s, tiles.plan(s, (1, 1, 1)), sources, shapes, 30)
    assert one[0] == pytest.approx(tiles.BYTES_PER_RESIDENT_PIXEL * 48 * 36 * 24 + tiles.BYTES_PER_POINT * total)
    # at most 10 views resident: their tables only
    assert tiles.memory_estimate(s, tiles.plan(s, (1, 1, 1)), sources, shapes, 10)[0] == pytest.approx(
        tiles.BYTES_PER_RESIDENT_PIXEL * 48 * 36 * 10 + tiles.BYTES_PER_POINT * total)
    assert tiles.grid_for_memory(s, sources, shapes, 30, int(one[0])) == (1, 1, 1)
    grids = [tiles.grid_for_memory(s, sources, shapes, 30, int(f * one[0])) for f in (0.9, 0.6, 0.45)]
    counts = [np.prod(g) for g in grids]
    assert 1 < counts[0] <= counts[1] <= counts[2]
    for g, f in zip(grids, (0.9, 0.6, 0.45)):
        assert tiles.memory_estimate(s, tiles.plan(s, g), sources, shapes, 30).max() <= f * one[0]
    with pytest.raises(ValueError):
        tiles.grid_for_memory(s, sources, shapes, 30, 1000)
