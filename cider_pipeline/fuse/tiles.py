"""Fusion in parts of space (tiles): each part an independent task, the parts' points together
exactly the points of one run over all of space (:func:`~cider_pipeline.fuse.consistency.fuse_streamed`),
the same bytes in the same order.

Why a plain partition is not enough: with *dedup* a pixel that contributed to a fused point is
not a reference later, so whether a pixel is fused depends on the points of the views before
it, and through them on other pixels, in chains.  What makes an exact partition possible:

- whether a reference pixel has enough consistent sources does not depend on dedup (used pixels
  remain evidence), and within one reference view the candidates are chosen before any of its
  points marks a pixel: a pixel is fused iff it has enough consistent sources and no point of
  an earlier reference view used it;
- a point uses only pixels near it: a consistent source pixel's point lies within the *link
  distance* ``L`` of the reference pixel's
  (:func:`~cider_pipeline.fuse.consistency.link_distance`: 1 % depth and 1 px make it about
  2 % of the depth), so dependence is local, though it can chain.

The scheme:

1. :func:`survey`: one pass over the views' depth maps: each view's box of back-projected
   points and its largest depth, hence ``L`` (the largest over the views) and the scene's box;
2. :func:`plan`: the scene's box cut into a grid of tiles; a tile *owns* the points whose
   reference pixel's back-projected point lies in it (the outer tiles reach to infinity, so
   every point has exactly one owner);
3. :func:`fuse_tile`: fusion of the reference pixels in the tile grown by a margin (the
   views whose boxes meet it are the references; their sources are read whole, so every count
   is exact), tracking which decisions could depend on points outside
   (:class:`~cider_pipeline.fuse.consistency.Region`: pixels within ``L`` of the grown box's
   border may have been used from outside, and the doubt travels along the used-by links).
   The tile's own points whose decision is certain are the one-piece run's; for its own
   undecided pixels it keeps their counts, points and used-by links, and for its certain points
   their links to pixels of other tiles.  Where too much is undecided (chains of dependence
   longer than the margin: many views over one region), it runs again with twice the margin;
4. :func:`resolve`: the undecided pixels of all tiles settled in the order of the views from
   those links, as the one-piece run decides them (pure bookkeeping: no depth map is read);
5. :func:`merge`: the tiles' points and the settled ones in the one-piece order (reference
   view, then pixel).

The tiles are independent: run one after another (bounded memory: a tile's views and points)
or as cluster tasks (:mod:`cider_pipeline.fuse.cluster`).  The margin changes only how much is
left to :func:`resolve` (nothing where chains of dependence are shorter than it), never the
points.  Without dedup no decision depends on another and nothing is undecided.
"""
from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import numpy as np

from .consistency import (THREADS, FusionResult, Region, TooUndecided, ViewMaps, _backproject, _valid_map,
                          fuse_streamed, link_distance)

#: the margin around a tile, in link distances (first; doubled while too much is undecided)
MARGIN_LINKS = 4.0
#: a tile whose undecided pixels are more than this share of its views' pixels (or than
#: MIN_UNDECIDED_CAP, the larger) is fused again with twice the margin: chains of dependence
#: longer than the margin (many views over one region) are then decided in the tile, and what
#: is left to resolve() stays small
MAX_UNDECIDED_SHARE = 0.01
MIN_UNDECIDED_CAP = 10_000
#: relative padding of the views' boxes (they are found with numpy, the tile runs may use the
#: compiled kernel: the same bytes, padded all the same)
_PAD = 1e-9


@dataclass
class Survey:
    """The views' extents: ``lo``, ``hi`` (n, 3) the box of each view's back-projected valid
    pixels (NaN for a view without one), ``max_depth`` (n,), ``link`` (n,) the link distance of
    each view as a reference, ``valid`` (n,) its valid pixels."""

    lo: np.ndarray
    hi: np.ndarray
    max_depth: np.ndarray
    link: np.ndarray
    valid: np.ndarray  # (n,) each view's valid pixels

    @property
    def has_pixels(self) -> np.ndarray:
        return ~np.isnan(self.lo[:, 0])

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """The scene's box: of every view's valid pixels' points."""
        has = self.has_pixels
        if not has.any():
            return np.zeros(3), np.zeros(3)
        return self.lo[has].min(axis=0), self.hi[has].max(axis=0)


@dataclass(frozen=True)
class Tile:
    """Tile ``index`` of the grid: it owns the points in ``[lo, hi)`` (+-inf at the grid's outer sides)."""

    index: int
    lo: tuple
    hi: tuple


@dataclass
class Plan:
    """The tiles, the link distance ``link``, the scene's box (``scene_lo``, ``scene_hi``) and the grid's shape."""

    tiles: list[Tile]
    link: float
    scene_lo: tuple
    scene_hi: tuple
    grid: tuple


@dataclass
class TileResult:
    """One tile's certain points (its own, in the one-piece order), ``ref_views`` / ``ref_pixels``
    their reference view and flat pixel, ``per_view`` ``{view: {candidates, already_fused,
    fused}}`` of its own pixels (the undecided counted by :func:`resolve`), its ``margin``, the
    views it read (``loads``), its ``undecided`` pixels and the ``doubt`` that settles them
    (:attr:`~cider_pipeline.fuse.consistency.FusionResult.doubt`)."""

    index: int
    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    num_views: np.ndarray
    ref_views: np.ndarray
    ref_pixels: np.ndarray
    per_view: dict = field(default_factory=dict)
    margin: float = 0.0
    loads: int = 0
    undecided: int = 0  # own pixels left undecided (settled by resolve)
    doubt: dict = field(default_factory=lambda: empty_doubt())
    tries: int = 1  # runs (the margin doubled after each but the last)
    whole: bool = False  # the last run covered all of space (the margin grew past the scene's box)

    def view_counts(self, n_views: int) -> np.ndarray:
        """(n_views,) points per reference view."""
        return np.bincount(np.asarray(self.ref_views, np.int64), minlength=n_views)[:n_views]

    def rows(self, a: int, b: int) -> tuple:
        """Points ``a .. b - 1``: (points, colors, normals, num_views, ref_views, ref_pixels)."""
        return (self.points[a:b], self.colors[a:b], self.normals[a:b], self.num_views[a:b], self.ref_views[a:b],
                self.ref_pixels[a:b])


def survey(shapes: Sequence[tuple[int, int]], load: Callable[[int], ViewMaps], *, min_confidence: float,
           max_rel_depth_diff: float, max_reproj_error: float) -> Survey:
    """One pass over the views (``load(i)``; colours are not read): the extents of :class:`Survey`."""
    n = len(shapes)
    lo, hi = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    max_depth, link, count = np.zeros(n), np.zeros(n), np.zeros(n, np.int64)

    def one(i):
        m = load(i)
        depth = np.ascontiguousarray(m.depth, dtype=np.float32)
        valid = _valid_map(depth, None if m.conf is None else np.asarray(m.conf), min_confidence, m.mask)
        rows, cols = np.nonzero(valid)
        count[i] = rows.size
        if not rows.size:
            return
        d = depth[rows, cols].astype(np.float64)
        X = np.stack(_backproject(m.camera, cols + 0.5, rows + 0.5, d))
        pad = _PAD * (1.0 + np.abs(X).max())
        lo[i], hi[i] = X.min(axis=1) - pad, X.max(axis=1) + pad
        max_depth[i] = float(d.max())
        link[i] = link_distance(m.camera, max_depth[i], max_rel_depth_diff, max_reproj_error)

    with ThreadPoolExecutor(max_workers=THREADS) as pool:
        list(pool.map(one, range(n)))
    return Survey(lo, hi, max_depth, link, count)


def grid_for(count: int, extent: Sequence[float]) -> tuple[int, int, int]:
    """A grid of at least ``count`` tiles over a box of ``extent``: the axis whose cells are the
    longest is cut once more until there are enough (4 on a square: 2x2x1; 9: 3x3x1)."""
    if count < 1:
        raise ValueError(f"tiles: need at least 1 tile, got {count}")
    cuts = [1, 1, 1]
    ext = [max(float(e), 0.0) for e in extent]
    while math.prod(cuts) < count:
        j = max(range(3), key=lambda k: (ext[k] / cuts[k], -k))
        cuts[j] += 1
    return tuple(cuts)


#: memory of fusion per depth pixel of the views it holds (its tables: a point and a normal in
#: float64, colours, flags) and per point it holds (the points, colours, normals and counts, and
#: their concatenation), measured: 440 MiB for 8.4 million pixels, 84-88 bytes a point beyond
#: them (docs/BENCHMARKS.md, "Fusion in tiles"; 1,000 views of 160x120)
BYTES_PER_RESIDENT_PIXEL = 55
BYTES_PER_POINT = 90


def own_pixels(s: Survey, p: Plan) -> np.ndarray:
    """An estimate of each tile's own valid pixels: every view's spread evenly over its box."""
    has = s.has_pixels
    lo, hi, count = s.lo[has], s.hi[has], s.valid[has].astype(np.float64)
    out = np.zeros(len(p.tiles))
    ext = hi - lo
    for k, t in enumerate(p.tiles):
        frac = np.ones(len(count))
        for j in range(3):
            a, b = np.maximum(lo[:, j], t.lo[j]), np.minimum(hi[:, j], t.hi[j])
            flat = ext[:, j] <= 1e-12 * (1 + np.abs(lo[:, j]))
            with np.errstate(invalid="ignore", divide="ignore"):
                f = np.where(flat, (lo[:, j] >= t.lo[j]) & (lo[:, j] < t.hi[j]), np.clip(b - a, 0, None) / ext[:, j])
            frac *= f
        out[k] = float(np.sum(count * frac))
    return out


def memory_estimate(s: Survey, p: Plan, sources: Sequence[Sequence[int]], shapes: Sequence[tuple[int, int]],
                    resident: int) -> np.ndarray:
    """Each tile's estimated peak memory (bytes) at its first margin: the tables of the views it
    holds (its references and their sources, at most ``resident`` of the largest view's size) and
    at most one point per own valid pixel (:func:`own_pixels`; dedup makes far fewer)."""
    slot = max([h * w for h, w in shapes] + [1])
    pts = own_pixels(s, p)
    out = np.zeros(len(p.tiles))
    for k, t in enumerate(p.tiles):
        refs = references(s, run_box(p, t, MARGIN_LINKS * p.link))
        views = set(refs).union(*[sources[r] for r in refs]) if refs else set()
        need = max([len(set([r] + list(sources[r]))) for r in refs] + [1])
        out[k] = BYTES_PER_RESIDENT_PIXEL * slot * min(len(views), max(resident, need)) + BYTES_PER_POINT * pts[k]
    return out


def grid_for_memory(s: Survey, sources: Sequence[Sequence[int]], shapes: Sequence[tuple[int, int]], resident: int,
                    budget: int, max_tiles: int = 4096) -> tuple[int, int, int]:
    """The grid (:func:`grid_for`) of the fewest of 1, 2, 4, 8, ... tiles whose every tile's
    :func:`memory_estimate` fits ``budget`` bytes; ValueError where ``max_tiles`` tiles do not
    (the views' tables of a reference and its sources are the least)."""
    lo, hi = s.box()
    n, best = 1, None
    while n <= max_tiles:
        grid = grid_for(n, hi - lo)
        est = memory_estimate(s, plan(s, grid), sources, shapes, resident).max(initial=0)
        best = est if best is None else min(best, est)
        if est <= budget:
            return grid
        n *= 2
    raise ValueError(f"a tile takes at least about {best / 2**20:.0f} MiB (up to {max_tiles} tiles tried)")


def plan(s: Survey, grid: tuple[int, int, int]) -> Plan:
    """The tiles of a ``grid`` (cells along x, y, z) over the scene's box of ``s``."""
    if len(grid) != 3 or any(int(g) < 1 for g in grid):
        raise ValueError(f"tiles: the grid must be 3 positive counts, got {grid}")
    lo, hi = s.box()
    edges = []
    for j in range(3):
        e = np.linspace(lo[j], hi[j], int(grid[j]) + 1)
        e[0], e[-1] = -np.inf, np.inf
        edges.append(e)
    tiles = []
    for ix in range(grid[0]):
        for iy in range(grid[1]):
            for iz in range(grid[2]):
                tiles.append(Tile(len(tiles), (float(edges[0][ix]), float(edges[1][iy]), float(edges[2][iz])),
                                  (float(edges[0][ix + 1]), float(edges[1][iy + 1]), float(edges[2][iz + 1]))))
    link = float(s.link.max()) if len(s.link) else 0.0
    return Plan(tiles, link, tuple(float(x) for x in lo), tuple(float(x) for x in hi), tuple(int(g) for g in grid))


def run_box(p: Plan, tile: Tile, margin: float) -> tuple[tuple, tuple]:
    """The tile grown by ``margin``; a side past the scene's box becomes +-inf (nothing lies beyond it)."""
    lo = tuple(-np.inf if tile.lo[j] - margin < p.scene_lo[j] else tile.lo[j] - margin for j in range(3))
    hi = tuple(np.inf if tile.hi[j] + margin > p.scene_hi[j] else tile.hi[j] + margin for j in range(3))
    return lo, hi


def references(s: Survey, box: tuple[tuple, tuple]) -> list[int]:
    """The views with a valid pixel whose point may lie in ``box``."""
    lo, hi = np.asarray(box[0]), np.asarray(box[1])
    meets = s.has_pixels & np.all(s.hi >= lo, axis=1) & np.all(s.lo <= hi, axis=1)
    return [int(i) for i in np.flatnonzero(meets)]


def fuse_tile(p: Plan, s: Survey, tile: Tile, shapes: Sequence[tuple[int, int]], load: Callable[[int], ViewMaps],
              sources: Sequence[Sequence[int]], resident: int, *, dedup: bool = True, margin: float | None = None,
              max_undecided_share: float | None = -1.0, **rules) -> TileResult:
    """The points ``tile`` owns that are certain, exactly as
    :func:`~cider_pipeline.fuse.consistency.fuse_streamed` over all the views makes them (the
    same ``shapes``, ``load``, ``sources``, ``resident``, ``dedup`` and ``rules``:
    min_confidence, max_rel_depth_diff, max_reproj_error, min_views, max_normal_error), and in
    ``doubt`` what :func:`resolve` needs to settle the undecided ones.  ``margin``: how far
    around the tile reference pixels are fused first (default :data:`MARGIN_LINKS` link
    distances): a wider one leaves fewer pixels undecided and costs more.  Where more than
    ``max_undecided_share`` of the pixels of the views read (at least :data:`MIN_UNDECIDED_CAP`)
    would be undecided, the run stops and starts again with twice the margin (None: never;
    negative: :data:`MAX_UNDECIDED_SHARE`); over all of space nothing is undecided, so this ends."""
    margin = MARGIN_LINKS * p.link if margin is None else float(margin)
    margin = max(margin, 0.0)
    if max_undecided_share is not None and max_undecided_share < 0:
        max_undecided_share = MAX_UNDECIDED_SHARE
    tries, loads = 0, 0
    while True:
        tries += 1
        box = run_box(p, tile, margin)
        refs = references(s, box)
        cap = None
        if max_undecided_share is not None and not all(math.isinf(x) for x in box[0] + box[1]):
            cap = max(MIN_UNDECIDED_CAP, int(max_undecided_share * s.valid[refs].sum()))
        region = Region(run=box, own=(tile.lo, tile.hi), link=p.link, max_undecided=cap)
        try:
            r = fuse_streamed(shapes, load, sources, resident, dedup=dedup, refs=refs, region=region, **rules)
        except TooUndecided:
            margin = max(2 * margin, p.link)
            continue
        break
    per_view = {v: st for v, st in zip(refs, r.stats["per_view"]) if st["candidates"]}
    # (loads: the views the last run read)
    return TileResult(tile.index, r.points, r.colors, r.normals, r.num_views, r.ref_views, r.ref_pixels,
                      per_view, margin, r.loads, r.stats["undecided"], r.doubt or empty_doubt(), tries,
                      all(math.isinf(x) for x in box[0] + box[1]))


def empty_doubt() -> dict:
    """A :attr:`TileResult.doubt` with nothing undecided."""
    return {"points": np.zeros((0, 3), np.float32), "colors": np.zeros((0, 3), np.uint8),
            "normals": np.zeros((0, 3), np.float32), "count": np.zeros(0, np.int32), "ids": np.zeros(0, np.int64),
            "low": np.zeros(0, np.int64), "src": np.zeros(0, np.int64), "dst": np.zeros(0, np.int64),
            "certain": np.zeros(0, bool)}


def resolve(doubts: Sequence[dict], n_views: int) -> tuple[TileResult, dict]:
    """Settle the tiles' undecided pixels as the run over all of space decides them.

    A pixel is fused iff it has enough consistent sources and no point of an earlier view used
    it.  Every tile's certain decisions are that run's; an undecided pixel ``q`` of one tile can
    only have been used by a point whose owner lists the link (an undecided point lists all its
    links, a certain one those to pixels of other tiles: a certain point of ``q``'s own tile
    would have made ``q`` certain).  So, in the order of the views: ``q`` is used iff a link to
    it comes from an earlier view's point that is fused (certain, or settled so before); it is
    fused iff its count is enough (it is among ``ids``, not ``low``) and it is not used.

    Returns the settled points (a :class:`TileResult`, index -1, in the one-piece order) and
    ``{view: {"already_fused": k, "fused": m}}`` to add to the tiles' statistics."""
    cat = {k: np.concatenate([d[k] for d in doubts]) if doubts else empty_doubt()[k] for k in empty_doubt()}
    U = np.concatenate([cat["ids"], cat["low"]])
    enough = np.concatenate([np.ones(len(cat["ids"]), bool), np.zeros(len(cat["low"]), bool)])
    order = np.argsort(U, kind="stable")
    U, enough = U[order], enough[order]
    if len(U) > 1 and np.any(U[1:] == U[:-1]):
        raise ValueError("resolve: a pixel is undecided in two tiles")
    # the links to undecided pixels; their sources' place in U where undecided themselves
    pos = np.searchsorted(U, cat["dst"])
    hit = pos < len(U)
    hit[hit] = U[pos[hit]] == cat["dst"][hit]
    dst, src, certain = pos[hit], cat["src"][hit], cat["certain"][hit]
    src_pos = np.searchsorted(U, src)
    if not np.all(certain | ((src_pos < len(U)) & (U[np.minimum(src_pos, max(len(U) - 1, 0))] == src))):
        raise ValueError("resolve: an undecided point's link without the point")
    src_view, dst_view = src >> 32, U[dst] >> 32
    by_dst = np.argsort(dst, kind="stable")
    dst, src_pos, certain, src_view, dst_view = dst[by_dst], src_pos[by_dst], certain[by_dst], src_view[by_dst], \
        dst_view[by_dst]
    fused, used = np.zeros(len(U), bool), np.zeros(len(U), bool)
    views = U >> 32
    starts = np.searchsorted(views, np.arange(n_views + 1))
    lstarts = np.searchsorted(dst_view, np.arange(n_views + 1))
    for v in np.unique(views):
        a, b = starts[v], starts[v + 1]
        la, lb = lstarts[v], lstarts[v + 1]
        if lb > la:
            live = (src_view[la:lb] < v) & (certain[la:lb] | fused[np.minimum(src_pos[la:lb], len(U) - 1)])
            used[dst[la:lb][live]] = True
        fused[a:b] = enough[a:b] & ~used[a:b]
    stats = {}
    for v in np.unique(views):
        a, b = starts[v], starts[v + 1]
        stats[int(v)] = {"already_fused": int(np.count_nonzero(used[a:b])), "fused": int(np.count_nonzero(fused[a:b]))}
    # the settled points, in the order of U (view, then pixel)
    point_of = np.argsort(cat["ids"], kind="stable")  # ids sorted, as in U
    chosen = point_of[fused[enough]]
    ids = cat["ids"][chosen]
    part = TileResult(-1, cat["points"][chosen], cat["colors"][chosen], cat["normals"][chosen],
                      cat["count"][chosen], (ids >> 32).astype(np.int32), ids & 0xFFFFFFFF)
    return part, stats


def merge(parts: Sequence, n_views: int, chunk_points: int = 1 << 20) -> Iterable[tuple]:
    """The points of ``parts`` in the one-piece order: by reference view, then pixel.  A part is a
    :class:`TileResult` or anything with ``view_counts(n_views)`` (its points per reference view)
    and ``rows(a, b)`` (its points ``a .. b - 1`` as a tuple like :meth:`TileResult.rows`), its
    points in the one-piece order within it.  Yields ``(points, colors, normals, num_views,
    ref_views, ref_pixels)`` chunks of runs of reference views, about ``chunk_points`` points
    each, so that only a chunk is in memory at once."""
    counts = [np.asarray(q.view_counts(n_views), np.int64) for q in parts]
    bounds = [np.concatenate([[0], np.cumsum(c)]) for c in counts]
    per_view = np.sum(counts, axis=0) if parts else np.zeros(n_views, np.int64)
    r = 0
    while r < n_views:
        end, size = r, 0
        while end < n_views and (end == r or size + per_view[end] <= chunk_points):
            size += per_view[end]
            end += 1
        if size:
            pieces = [q.rows(int(b[r]), int(b[end])) for q, b in zip(parts, bounds) if b[end] > b[r]]
            cols = [np.concatenate([x[k] for x in pieces]) for k in range(6)]
            ref, pix = cols[4].astype(np.int64), cols[5].astype(np.int64)
            order = np.lexsort((pix, ref))
            if len(order) > 1 and np.any((ref[order][1:] == ref[order][:-1]) & (pix[order][1:] == pix[order][:-1])):
                raise ValueError("merge: a reference pixel is in two parts")
            yield tuple(c[order] for c in cols)
        r = end


def merged_stats(parts: Sequence[TileResult], n_views: int) -> dict:
    """``per_view`` (a list over the views: the sums of the tiles' own statistics),
    ``num_points`` and ``views_histogram``, as :func:`fuse_streamed`'s stats."""
    per_view = [{"candidates": 0, "already_fused": 0, "fused": 0} for _ in range(n_views)]
    hist: dict[int, int] = {}
    for q in parts:
        for v, st in q.per_view.items():
            for k in per_view[int(v)]:
                per_view[int(v)][k] += int(st[k])
        ks, cnt = np.unique(np.asarray(q.num_views), return_counts=True)
        for a, b in zip(ks, cnt):
            hist[int(a)] = hist.get(int(a), 0) + int(b)
    return {"num_points": int(sum(hist.values())), "views_histogram": dict(sorted(hist.items())),
            "per_view": per_view}


def fuse_tiled(shapes: Sequence[tuple[int, int]], load: Callable[[int], ViewMaps], sources: Sequence[Sequence[int]],
               resident: int, grid: tuple[int, int, int] | int, *, dedup: bool = True, margin: float | None = None,
               max_undecided_share: float | None = -1.0, **rules) -> FusionResult:
    """:func:`fuse_streamed` (same arguments) in the tiles of ``grid`` (cells along x, y, z, or a
    count for :func:`grid_for`), one after another, in memory, their undecided pixels settled by
    :func:`resolve`: the same points in the same order.  ``margin``, ``max_undecided_share``:
    :func:`fuse_tile`'s.
    ``stats`` also has ``tiles``: per tile its ``margin``, ``undecided`` pixels and certain points."""
    rules_survey = {k: rules[k] for k in ("max_rel_depth_diff", "max_reproj_error") if k in rules}
    s = survey(shapes, load, min_confidence=rules.get("min_confidence", 0.8),
               max_rel_depth_diff=rules_survey.get("max_rel_depth_diff", 0.01),
               max_reproj_error=rules_survey.get("max_reproj_error", 1.0))
    if isinstance(grid, int):
        lo, hi = s.box()
        grid = grid_for(grid, hi - lo)
    p = plan(s, grid)
    parts = [fuse_tile(p, s, t, shapes, load, sources, resident, dedup=dedup, margin=margin,
                       max_undecided_share=max_undecided_share, **rules) for t in p.tiles]
    n = len(shapes)
    settled, settled_stats = resolve([q.doubt for q in parts], n)
    stats = merged_stats(parts + [settled], n)
    for v, st in settled_stats.items():
        for k, x in st.items():
            stats["per_view"][v][k] += x
    stats["tiles"] = [{"index": q.index, "margin": q.margin, "tries": q.tries, "undecided": q.undecided,
                       "points": len(q.points)} for q in parts]
    chunks = list(merge(parts + [settled], n))
    if not chunks:
        z = np.zeros((0, 3), np.float32)
        return FusionResult(z, np.zeros((0, 3), np.uint8), z.copy(), np.zeros(0, np.int32), stats,
                            loads=sum(q.loads for q in parts))
    pts, col, nrm, cnt, ref, pix = (np.concatenate([c[k] for c in chunks]) for k in range(6))
    return FusionResult(pts, col, nrm, cnt.astype(np.int32), stats, ref.astype(np.int32),
                        sum(q.loads for q in parts), pix.astype(np.int64))
