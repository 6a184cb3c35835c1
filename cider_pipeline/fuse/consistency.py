"""Geometric-consistency fusion: per-view depth maps to one coloured point cloud with normals.

Fusion's consistency rule lives here: :func:`_consistent_pairs` checks it (steps 2-3 below) for
a block of a reference view's pixels against all its sources, :func:`fuse_streamed` runs it over
the views in order, with a bounded number of views in memory, and turns the pixels that pass into
points (step 4); :func:`fuse_views` does the same on views already in memory.

Geometric-consistency fusion of MVSNet (Yao et al., ECCV 2018, sec. 4.2), which CIDER reuses:
a reference pixel survives when its depth is confident and agrees with enough source views.

For every reference view ``r`` (in order) and every pixel with ``conf >= min_confidence`` and
``depth > 0`` (and inside ``masks[r]``, and not already fused, see *dedup*):

1. back-project it to the world point ``X_r`` (:meth:`Camera.backproject`);
2. for every source ``s`` in ``sources[r]``: project ``X_r`` into ``s`` and take the source
   pixel that *contains* the projection (**nearest sampling**: column ``floor(u)``, row
   ``floor(v)``, pixel centres at +0.5 as in :mod:`cider_pipeline.geometry`).  No bilinear
   interpolation: it would invent depths across depth edges and between valid and invalid
   pixels.  The source pixel must itself have ``conf >= min_confidence`` and ``depth > 0``;
3. back-project that source pixel (its centre, at its own depth) to ``X_s`` and project
   ``X_s`` into ``r``; the pair is consistent when the distance to the reference pixel centre is
   ``< max_reproj_error`` pixels (at the depth maps' resolution) and
   ``|z_r(X_s) - d_r| / d_r < max_rel_depth_diff``; with ``max_normal_error`` set (degrees;
   not part of the MVSNet/CIDER rules, off in the ``default`` preset), also the angle between
   the source pixel's and the reference pixel's normals (below) must be below it, as in
   COLMAP's fusion (``StereoFusion.max_normal_error``, 10 deg there).

   Because ``X_s`` is a real measurement (a pixel centre at its stored depth, as in COLMAP's
   fusion) rather than an interpolated one, the reprojection error of a perfect surface is the
   quantisation offset between the two pixel grids, up to ~0.7 px; thresholds below ~0.7 px
   reject true matches.
4. A pixel consistent with at least ``min_views - 1`` sources (``min_views`` counts the
   reference itself: 3 = the reference and two sources, as in the MVSNet paper; MVSNet's
   PyTorch ``eval.py`` instead asks for 3 *sources*) becomes one point: the mean of ``X_r``
   and the consistent ``X_s``; its colour is the mean of those pixels' colours in their
   own images (rounded to uint8); its normal the normalised mean of their normals.

5. With ``free_space_margin`` set (the ``default`` preset: 0.75 %, at least 2 views; off in
   :func:`fuse_views` unless given), the **free-space check** runs on the fused cloud, against
   *every* view with a depth map, not only the sources: a point is dropped when in at least
   ``free_space_views`` views it projects onto a valid pixel (confident, inside the mask) and
   lies in front of the depth of every valid pixel of the 3 x 3 window there,
   ``z_v(X) < (1 - free_space_margin) min d_v``: those views see a surface *behind* the point
   through the space it claims to fill, as in the visibility-based fusion of Merrell et al.
   (ICCV 2007) and OpenMVS.  A point *behind* a view's surface (occluded there) is no evidence
   against it.  What it drops are the halos along silhouettes (mixed foreground/background
   pixels, consistent across neighbouring views, so the consistency check keeps them, but seen
   through by views at wider angles) and floaters (docs/BENCHMARKS.md, "The free-space check":
   DTU's silhouette consistency 94.7 -> 97.3 %, the temple 6 % fewer points and a higher
   F-score).  The window's minimum makes a point at a view's depth edge, which the nearest
   pixel may miss by one, no evidence; two views, so that one view's hole is not.

Normals come from the depth maps: the cross product of the back-projected horizontal and
vertical neighbours (central differences; one-sided where a neighbour is missing or is across a
depth edge, i.e. differs by more than ``EDGE_REL_DEPTH`` relative depth), oriented toward the
camera that measured it; where neither side exists, the unit vector toward the camera.

*dedup* (default on, like COLMAP's fusion): a source pixel that contributed to a fused point is
marked used and is not taken as a reference pixel later, so a surface seen by n views is not
emitted n times.  Used pixels remain valid *evidence* for later references.  The result depends
on the order of the views and is deterministic.

The per-pixel work (back-projection, normals, the consistency check, each reference's
bookkeeping, the points' sums, the free-space check's projections) runs in a small compiled
kernel where the install built it (:mod:`cider_pipeline.fuse.kernel`; its timings in
docs/BENCHMARKS.md), in numpy otherwise:
the same bytes either way.
"""
from __future__ import annotations

import bisect
import os
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from ..geometry import Camera, normals_from_depth
from . import kernel

EDGE_REL_DEPTH = 0.05  # neighbours farther apart than this (relative depth) are across an edge
THREADS = min(8, os.cpu_count() or 1)  # per-view work (reading, decoding, normals) in threads
_BLOCK = 65536  # (sources x candidates) checked at once: temporaries of 512 KiB, within L2
_THREADED_BLOCKS = 4  # a reference's blocks are checked in threads when it has at least this many
_THREADED_NORMALS = 32768  # normals of the views in threads when the views need this many on average
_FREE_SPACE_CHUNK = 1 << 19  # points projected at once by the free-space check (temporaries of 4 MiB each)


@dataclass
class FusionResult:
    points: np.ndarray     # (P, 3) float32 world coordinates
    colors: np.ndarray     # (P, 3) uint8 RGB
    normals: np.ndarray    # (P, 3) float32 unit normals
    num_views: np.ndarray  # (P,) int32: consistent views of each point, the reference included
    stats: dict = field(default_factory=dict)
    ref_views: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))  # (P,) reference view (list position)
    loads: int = 0  # views read (a view read again after it was dropped counts again)
    ref_pixels: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (P,) flat reference pixel
    doubt: dict | None = None  # with a Region and dedup: what settles its undecided pixels (Region)


@dataclass(frozen=True)
class Region:
    """A part of space for :func:`fuse_streamed` (``region=``): a box ``run`` whose reference
    pixels are fused and a box ``own`` inside it whose points are kept, each ``(lo, hi)`` of 3
    world coordinates (a point X is inside when ``lo <= X < hi`` on every axis; +-inf for no
    bound), and ``link``: a bound on the distance between the points of a reference pixel and of
    a source pixel consistent with it (:func:`link_distance`).

    With *dedup*, whether a pixel is still a reference depends on the points emitted before it,
    and those outside ``run`` are not computed: a pixel within ``link`` of ``run``'s border may
    have been used by one of them.  Such pixels start *perhaps used*; a candidate that is perhaps
    used is *undecided*, and the source pixels of an undecided point become perhaps used in turn.
    Every decision not marked undecided is the one a run over all of space makes, so the kept
    points (``own``'s points whose decision is certain) are exactly its points there.
    ``stats["undecided"]`` counts the pixels of ``own`` whose state (fused, or already fused)
    could not be decided (past ``max_undecided`` the run stops with :class:`TooUndecided`,
    before their records take much memory); ``FusionResult.doubt`` holds what settles them
    together with the other parts' (:func:`cider_pipeline.fuse.tiles.resolve`): the undecided pixels (``ids``:
    with enough consistent sources, their points in ``points``, ``colors``, ``normals``,
    ``count``; ``low``: without), and used-by links ``src`` -> ``dst`` (pixels as ``view << 32 |
    flat pixel``; ``certain``: from a point emitted for certain): all of the undecided points',
    and the certain points' to pixels outside ``own``."""

    run: tuple
    own: tuple
    link: float
    max_undecided: int | None = None  # more undecided pixels of ``own`` than this: TooUndecided, at once

    def inside(self, X: np.ndarray, box: tuple) -> np.ndarray:
        """(N,) whether each column of the (3, N) points ``X`` lies in ``box``."""
        lo, hi = box
        ok = np.ones(X.shape[1], bool)
        for j in range(3):
            ok &= (X[j] >= lo[j]) & (X[j] < hi[j])
        return ok

    def near_border(self, X: np.ndarray) -> np.ndarray:
        """(N,) whether each point lies within ``link`` of the border of ``run`` (a point of
        another part may then have used it); +-inf sides have no border."""
        lo, hi = self.run
        near = np.zeros(X.shape[1], bool)
        with np.errstate(invalid="ignore"):
            for j in range(3):
                near |= (X[j] - lo[j] <= self.link) | (hi[j] - X[j] <= self.link)
        return near


class TooUndecided(Exception):
    """A :class:`Region`'s run left more pixels undecided than its ``max_undecided``."""


def link_distance(camera: Camera, max_depth: float, max_rel_depth_diff: float, max_reproj_error: float) -> float:
    """An upper bound on ``|X_r - X_s|`` for a reference pixel of ``camera`` at depth at most
    ``max_depth`` and a source pixel consistent with it (steps 2-3 of the module docstring).

    The source point projects into the reference within ``e = max_reproj_error`` pixels of the
    pixel centre ``c``, at a depth ``z`` with ``|z - d| < delta d`` (``delta =
    max_rel_depth_diff``).  In the reference camera's frame ``X_r - X_s = K^-1 ([c, 1] (d - z) +
    [c - c', 0] z)``, so ``|X_r - X_s| < d (rho delta + sigma e (1 + delta))``, with ``rho`` the
    largest ``|K^-1 [u, v, 1]|`` over the image (at a corner) and ``sigma`` the spectral norm of
    the upper-left 2x2 of ``K^-1``.  (The normal check only removes pairs.)  Padded by 0.1 %
    against rounding."""
    Ki = np.linalg.inv(camera.K)
    corners = np.array([[u, v, 1.0] for u in (0, camera.width) for v in (0, camera.height)])
    rho = float(np.max(np.linalg.norm(corners @ Ki.T, axis=1)))
    sigma = float(np.linalg.norm(Ki[:2, :2], 2))
    d = max_rel_depth_diff
    return 1.001 * float(max_depth) * (rho * d + sigma * max_reproj_error * (1 + d))


@dataclass
class ViewMaps:
    """One view's inputs to fusion: ``depth`` (HxW, 0 = no depth), ``conf`` (HxW; None = all
    confident), ``camera`` at the depth map's resolution, ``color`` (HxWx3 uint8 at the depth
    resolution, or a ``concurrent.futures.Future`` of one; None = grey), ``mask`` (HxW bool; None
    = everywhere)."""

    depth: np.ndarray
    conf: np.ndarray | None
    camera: Camera
    color: np.ndarray | Future | None = None
    mask: np.ndarray | None = None


def fuse_views(depths: Sequence[np.ndarray], confs: Sequence[np.ndarray] | None,
               cameras: Sequence[Camera], colors: Sequence[np.ndarray | Future | None] | None,
               sources: Sequence[Sequence[int]], min_confidence: float = 0.8,
               max_rel_depth_diff: float = 0.01, max_reproj_error: float = 1.0,
               min_views: int = 3, masks: Sequence[np.ndarray | None] | None = None, *,
               dedup: bool = True, max_normal_error: float | None = None,
               free_space_margin: float | None = None, free_space_views: int = 2,
               progress: Callable[[int], None] | None = None) -> FusionResult:
    """Fuse depth maps by geometric consistency (see the module docstring for the method), all
    views in memory: :func:`fuse_streamed` with every view resident.

    ``depths[i]``, ``confs[i]``, ``cameras[i]``, ``colors[i]`` and ``masks[i]`` as the fields of
    :class:`ViewMaps` (``confs``, ``colors``, ``masks``: None for none), ``sources[i]``:
    positions in these lists of the views to check view i against.  The rest as for
    :func:`fuse_streamed`.
    """
    n = len(depths)
    _check_inputs(depths, confs, cameras, colors, sources, masks)

    def load(i):
        return ViewMaps(depths[i], None if confs is None else confs[i], cameras[i],
                        None if colors is None else colors[i], None if masks is None else masks[i])

    return fuse_streamed([np.shape(d) for d in depths], load, sources, n, min_confidence=min_confidence,
                         max_rel_depth_diff=max_rel_depth_diff, max_reproj_error=max_reproj_error,
                         min_views=min_views, dedup=dedup, max_normal_error=max_normal_error,
                         free_space_margin=free_space_margin, free_space_views=free_space_views, progress=progress)


def fuse_streamed(shapes: Sequence[tuple[int, int]], load: Callable[[int], ViewMaps],
                  sources: Sequence[Sequence[int]], resident: int, *, min_confidence: float = 0.8,
                  max_rel_depth_diff: float = 0.01, max_reproj_error: float = 1.0, min_views: int = 3,
                  dedup: bool = True, max_normal_error: float | None = None,
                  free_space_margin: float | None = None, free_space_views: int = 2,
                  load_depth: Callable[[int], ViewMaps] | None = None,
                  progress: Callable[[int], None] | None = None, refs: Sequence[int] | None = None,
                  region: Region | None = None, pixels: bool = False) -> FusionResult:
    """Fuse the views ``0 .. len(shapes) - 1`` (view ``i``: an HxW depth map of ``shapes[i]``,
    its maps read by ``load(i)``) with at most ``resident`` views in memory at a time (at least
    a reference and its sources are).

    The references run in order.  Before a run of consecutive references, the views they need
    (themselves and their ``sources``) that are not in memory are loaded, in threads; to make
    room, the views needed again the latest (or never) are dropped: a view is read again only
    where ``resident`` is smaller than the neighbourhoods.  What a dropped view keeps is which of
    its pixels are fused already (*dedup*, a bit per pixel), so the result is the same bytes
    whatever ``resident`` is.

    Each reference view is checked against all its sources in one batched pass (arrays of
    sources x candidates); its points' sums (position, normal, colour) are taken over the
    reference pixel first and then the consistent source pixels in the order of the sources,
    as the plain per-pair loop does (``tests/fuse/fuse_reference.py``).
    ``max_normal_error``: degrees, or None (no normal check).  ``free_space_margin`` (relative
    depth, or None: no free-space check) and ``free_space_views``: the free-space check on the
    cloud (module docstring, step 5), view by view after the references: a view still in memory
    from its tables, the others read again by ``load_depth(i)`` (default ``load``; its colours
    are not needed).  ``progress(i)`` is called after reference view ``i``.

    ``refs``: the reference views, ascending (default: all); the others are read only as
    sources.  ``region`` (a :class:`Region`): only the reference pixels whose points lie in
    ``region.run`` are fused and only the points in ``region.own`` kept, exactly as a run over
    all of space makes them there where ``stats["undecided"]`` is 0 (see :class:`Region`); the
    ``per_view`` statistics then count the pixels in ``region.own``.  A view left out of
    ``refs`` makes no points and so marks no pixel used: with dedup, leave out only views without
    pixels in ``region.run`` (as :mod:`cider_pipeline.fuse.tiles` does).

    ``stats``: ``num_points``, ``views_histogram`` ``{k: points seen by k views}``, and per
    reference view, in order (``per_view``): ``candidates`` (confident pixels), ``already_fused``
    (skipped by dedup), ``fused`` (points emitted with this view as reference).  ``ref_pixels``
    (each point's flat reference pixel) is filled with ``pixels`` or a ``region``;
    ``free_space_dropped``: the points the free-space check dropped (None when off).  The check
    is for runs over all of space: not with a ``region`` (tiles check their merged points,
    :func:`free_space_keep`).
    """
    n = len(shapes)
    if min_views < 1:
        raise ValueError(f"fuse_views: min_views must be >= 1, got {min_views}")
    min_cos_normal = _min_cos_normal(max_normal_error)
    _check_free_space(free_space_margin, free_space_views)
    if free_space_margin is not None and region is not None:
        raise ValueError("fuse_streamed: the free-space check needs all of space, not a region "
                         "(check the merged points with free_space_keep)")
    refs = list(range(n)) if refs is None else [int(r) for r in refs]
    if any(b <= a for a, b in zip(refs, refs[1:])):
        raise ValueError("fuse_streamed: refs must be ascending, without repeats")
    need = [[r] + [int(s) for s in sources[r]] for r in refs]  # per position in refs
    needed = set().union(*need) if need else set()
    capacity = max(1, min(len(needed), max([resident] + [len(set(x)) for x in need])))  # no slot for a view never read
    V = _Views(shapes, capacity, region if dedup else None)
    uses: list[list[int]] = [[] for _ in range(n)]  # the positions in refs that need each view, in order
    for k, x in enumerate(need):
        for i in set(x):
            uses[i].append(k)
    m = len(refs)

    out = {"points": [], "colors": [], "normals": [], "count": [], "ref": [], "pix": [],
           "doubt": {k: [] for k in ("points", "colors", "normals", "count", "ids", "low", "src", "dst", "certain")}}
    per_view, loads = [], 0
    with ThreadPoolExecutor(max_workers=THREADS) as pool:
        r = 0
        while r < m:
            # the next references whose views fit in memory together
            want, end = set(need[r]), r + 1
            while end < m and len(want | set(need[end])) <= capacity:
                want |= set(need[end])
                end += 1
            missing = sorted(i for i in want if not V.resident(i))

            def next_use(i):
                k = bisect.bisect_left(uses[i], end)
                return uses[i][k] if k < len(uses[i]) else m

            V.make_room(len(missing), keep=want, next_use=next_use)
            maps = list(pool.map(lambda i: _prepared(load(i), shapes[i], i, min_confidence), missing))
            list(pool.map(lambda im: V.load(*im), zip(missing, maps)))
            del maps
            if min_cos_normal is not None and missing:  # every pixel may be a reference or a source
                V.normals_at(np.concatenate([V.start(i) + np.flatnonzero(V.valid[V.start(i):V.start(i) + V.slot_size])
                                             for i in missing]), views=missing)
            loads += len(missing)
            for k in range(r, end):
                per_view.append(_fuse_reference(V, pool, refs[k], need[k][1:], min_views, dedup, max_reproj_error,
                                                max_rel_depth_diff, min_cos_normal, out, region,
                                                pixels or region is not None))
                if progress is not None:
                    progress(refs[k])
            r = end

        dropped = None
        if free_space_margin is not None:
            dropped, reads = _free_space_check(V, pool, out, shapes, load if load_depth is None else load_depth,
                                               min_confidence, free_space_margin, free_space_views)
            loads += reads

    num_views = np.concatenate(out["count"]) if out["count"] else np.zeros(0, np.int32)
    ks, cnt = np.unique(num_views, return_counts=True)
    stats = {
        "num_points": int(num_views.size),
        "views_histogram": {int(a): int(b) for a, b in zip(ks, cnt)},
        "per_view": [{k: v for k, v in p.items() if not k.startswith("undecided")} for p in per_view],
        "free_space_dropped": dropped,
    }
    if region is not None:
        stats["undecided"] = int(sum(p.get("undecided", 0) for p in per_view))
        stats["undecided_points"] = int(sum(p.get("undecided_points", 0) for p in per_view))
    doubt = None
    if region is not None and dedup:
        empty = {"points": ((0, 3), np.float32), "colors": ((0, 3), np.uint8), "normals": ((0, 3), np.float32),
                 "count": (0, np.int32), "ids": (0, np.int64), "low": (0, np.int64), "src": (0, np.int64),
                 "dst": (0, np.int64), "certain": (0, bool)}
        doubt = {k: np.concatenate(v) if v else np.zeros(*empty[k]) for k, v in out["doubt"].items()}
    if not out["points"]:
        z = np.zeros((0, 3), np.float32)
        return FusionResult(z, np.zeros((0, 3), np.uint8), z.copy(), num_views.astype(np.int32), stats, loads=loads,
                            doubt=doubt)
    return FusionResult(np.concatenate(out["points"]), np.concatenate(out["colors"]), np.concatenate(out["normals"]),
                        num_views.astype(np.int32), stats, np.concatenate(out["ref"]), loads,
                        np.concatenate(out["pix"]) if out["pix"] else np.zeros(0, np.int64), doubt)


def _fuse_reference(V: _Views, pool, r: int, src: list[int], min_views: int, dedup: bool, max_reproj_error: float,
                    max_rel_depth_diff: float, min_cos_normal: float | None, out: dict,
                    region: Region | None = None, pixels: bool = False) -> dict:
    """The points of reference view ``r`` (its sources ``src`` in memory), appended to ``out``
    (with ``pixels`` their reference pixels too); returns the view's statistics.  ``region``: see
    :class:`Region`."""
    H, W = V.shape[r]
    a = V.start(r)
    valid_r = V.valid[a:a + H * W]
    used_r = V.used[a:a + H * W]
    if region is None:
        flat_r = np.flatnonzero(valid_r & ~used_r)
        already = int(np.count_nonzero(valid_r & used_r))
        stat = {"candidates": int(np.count_nonzero(valid_r))}
    else:  # the candidates in region.run; the statistics of region.own
        flat_v = np.flatnonzero(valid_r)
        X_v = V.X[:, a + flat_v]
        in_run, own_v, used_v = region.inside(X_v, region.run), region.inside(X_v, region.own), used_r[flat_v]
        flat_r, own_r = flat_v[in_run & ~used_v], own_v[in_run & ~used_v]
        maybe_r = V.maybe[a + flat_r] if V.maybe is not None else np.zeros(len(flat_r), bool)
        already = int(np.count_nonzero(own_v & used_v))
        stat = {"candidates": int(np.count_nonzero(own_v)), "undecided": int(np.count_nonzero(own_r & maybe_r))}
        V.undecided += stat["undecided"]
        if region.max_undecided is not None and V.undecided > region.max_undecided:
            raise TooUndecided(f"more than {region.max_undecided} pixels undecided")
    g_r = a + flat_r
    N = len(flat_r)
    if src and N:
        geo = _SourceGeometry(V, src)
        depth_r = V.depth[r].ravel()
        # in blocks of candidates, so that the (sources x block) temporaries stay in cache;
        # every candidate's pairs lie in one block, by source: the order of the sums holds
        # (independent: in threads where there are many, numpy releases the GIL; with a
        # few short blocks the threads' handing over of the GIL costs more than it gains)
        step = max(256, _BLOCK // len(src))
        starts = range(0, N, step)
        Pr = V.proj[r]
        found = list((pool.map if len(starts) >= _THREADED_BLOCKS else map)(lambda i: _consistent_pairs(
            V, geo, Pr, flat_r[i:i + step], a, W, depth_r, max_reproj_error, max_rel_depth_diff,
            min_cos_normal), starts))
        cand = np.concatenate([c + i for (c, _), i in zip(found, starts)])
        g_s = np.concatenate([g for _, g in found])
    else:
        cand = g_s = np.zeros(0, np.int64)
    # contributions of the kept points: pixel and point, the reference pixels first, then the
    # consistent source pixels in source order
    if V.kernel is not None and region is None:  # the same, in one pass
        count, pix, pt = V.kernel.collect(cand, g_s, N, g_r, min_views, 0, dedup, V.used)
        nk = len(count)
    else:
        count = 1 + np.bincount(cand, minlength=N)  # the reference and its consistent pairs
        keep = count >= min_views
        nk = int(np.count_nonzero(keep))
        rank = np.cumsum(keep) - 1  # candidate position -> kept position
        kept = keep[cand]
        g_src = g_s[kept]
        pix = np.concatenate([g_r[keep], g_src])
        pt = np.concatenate([np.arange(nk), rank[cand[kept]]])
        count = count[keep].astype(np.int32)
        if region is None:
            if dedup:
                V.used[g_src] = True
                V.used[g_r[keep]] = True
        else:
            certain = ~maybe_r[keep]  # per kept point: emitted for certain, or undecided
            if dedup:
                V.used[pix[certain[pt]]] = True
                if V.maybe is not None:
                    V.maybe[pix[~certain[pt]]] = True
            own_k = own_r[keep]
            stat["undecided_points"] = int(np.count_nonzero(~certain & own_k))
            if V.maybe is not None:
                _record_doubt(V, region, r, a, flat_r, keep, own_r & maybe_r, own_k, certain, pix[nk:], pt[nk:], out)
            # the points of own pixels: those certain kept, the undecided ones put aside (doubt)
            sel = own_k[pt]
            pix, pt = pix[sel], (np.cumsum(own_k) - 1)[pt[sel]]
            count = count[own_k]
            nk = len(count)
            doubt = ~certain[own_k]
            if nk and doubt.any():
                points, normals, col = _point_values(V, pix, pt, count, nk, [r] + src)
                d = out["doubt"]
                for key, val in (("points", points), ("colors", col), ("normals", normals), ("count", count)):
                    d[key].append(val[doubt])  # the undecided ones aside, the certain ones out
                    out[key].append(val[~doubt])
                d["ids"].append((np.int64(r) << 32) + flat_r[keep][own_k][doubt])
                out["ref"].append(np.full(int(np.count_nonzero(~doubt)), r, np.int32))
                out["pix"].append(flat_r[keep][own_k][~doubt])
                return {**stat, "already_fused": already, "fused": int(np.count_nonzero(~doubt))}
    if nk:
        points, normals, col = _point_values(V, pix, pt, count, nk, [r] + src)
        out["points"].append(points)
        out["colors"].append(col)
        out["normals"].append(normals)
        out["count"].append(count)
        out["ref"].append(np.full(nk, r, np.int32))
        if pixels:
            out["pix"].append(pix[:nk] - a)  # the kept reference pixels come first
    return {**stat, "already_fused": already, "fused": nk}


def _point_values(V: _Views, pix: np.ndarray, pt: np.ndarray, count: np.ndarray, nk: int, views: list[int]):
    """Points (float32), normals (float32) and colours (uint8) of ``nk`` points from their
    contributions (pixel ``pix[i]`` to point ``pt[i]``, in order) and ``count`` s."""
    V.normals_at(pix, views=views)
    if V.kernel is not None:  # the same sums in the same order, and the same arithmetic, in C
        return V.kernel.finish(V.kernel.point_sums(pt, pix, V.XN, V.color, nk), count)

    def sums(table):  # (P, 3): per point, in the order of the contributions (bincount adds in order)
        return np.stack([np.bincount(pt, weights=table[j, pix], minlength=nk) for j in range(3)], axis=1)

    k = count.astype(np.float64)[:, None]
    sum_nrm = sums(V.normal)
    points = (sums(V.X) / k).astype(np.float32)
    norm = np.linalg.norm(sum_nrm, axis=1, keepdims=True)
    normals = (sum_nrm / np.where(norm > 0, norm, 1.0)).astype(np.float32)
    col = np.clip(np.round(sums(V.color) / k), 0, 255).astype(np.uint8)
    return points, normals, col


def _record_doubt(V: _Views, region: Region, r: int, a: int, flat_r, keep, undecided_r, own_k, certain, src_pix,
                  src_pt, out: dict) -> None:
    """What a run over all of space needs to settle a region's undecided pixels (:class:`Region`,
    ``FusionResult.doubt``): the own undecided pixels whose count is too low (they are only
    fused already or not), and the used-by links of the own points: all of an undecided point's,
    and those of a certain point to pixels this region does not own.  Pixels are named by
    ``view << 32 | flat pixel``."""
    d = out["doubt"]
    ids_r = (np.int64(r) << 32) + flat_r
    d["low"].append(ids_r[undecided_r & ~keep])
    kept_ids = ids_r[keep]
    slot = src_pix // V.slot_size
    view = V.slot_view[slot]
    dst = (view.astype(np.int64) << 32) + (src_pix - V.offset[view])
    own_p, cert_p = own_k[src_pt], certain[src_pt]
    link = own_p & (~cert_p | ~region.inside(V.X[:, src_pix], region.own))
    d["src"].append(kept_ids[src_pt[link]])
    d["dst"].append(dst[link])
    d["certain"].append(cert_p[link])


# --- the rule: a block of reference pixels against the sources ------------------------------

def _consistent_pairs(V: _Views, geo: _SourceGeometry, Pr: np.ndarray, flat_r: np.ndarray, a: int, W: int,
                      depth_r: np.ndarray, max_reproj_error: float, max_rel_depth_diff: float,
                      min_cos_normal: float | None = None):
    """The consistent (candidate, source pixel) pairs of reference candidates ``flat_r`` (flat
    pixels of the reference, which starts at ``a`` in ``V`` and is ``W`` wide): candidate
    positions in ``flat_r`` and global source pixels, ordered by source, then candidate.
    ``min_cos_normal``: also require this cosine between the two pixels' normals (``V.normal``
    filled at every valid pixel).  The compiled kernel (:mod:`~cider_pipeline.fuse.kernel`), where
    built, gives the same pairs in the same order."""
    if V.kernel is not None:
        return V.kernel.consistent_pairs(V.XN, V.valid, geo.P34, geo.W1, geo.H1, geo.offset1, Pr, flat_r, int(a),
                                         int(W), depth_r, max_reproj_error * max_reproj_error, max_rel_depth_diff,
                                         min_cos_normal)
    g_r = a + flat_r
    x, y, z = V.X[0, g_r], V.X[1, g_r], V.X[2, g_r]
    P = geo.P
    # (one division per projection, and squared distances: the compiled kernel's arithmetic)
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = P[2][0] * x + P[2][1] * y + P[2][2] * z + P[2][3]  # (m, n): depth in each source
        izs = 1.0 / zs
        us = np.floor((P[0][0] * x + P[0][1] * y + P[0][2] * z + P[0][3]) * izs)
        vs = np.floor((P[1][0] * x + P[1][1] * y + P[1][2] * z + P[1][3]) * izs)
        inside = (zs > 0) & (us >= 0) & (us < geo.W) & (vs >= 0) & (vs < geo.H)
    g_s = np.where(inside, vs * geo.W + us + geo.offset, V.sentinel).astype(np.int64).ravel()
    pair = np.flatnonzero(V.valid[g_s])  # pairs whose source pixel is valid, by source then candidate
    g_s = g_s[pair]
    cand = pair % len(flat_r)
    # the source pixels' points, back into the reference
    xs, ys, zs = V.X[0, g_s], V.X[1, g_s], V.X[2, g_s]
    f = flat_r[cand]
    with np.errstate(divide="ignore", invalid="ignore"):
        zb = Pr[2, 0] * xs + Pr[2, 1] * ys + Pr[2, 2] * zs + Pr[2, 3]
        izb = 1.0 / zb
        du = (Pr[0, 0] * xs + Pr[0, 1] * ys + Pr[0, 2] * zs + Pr[0, 3]) * izb - (f % W + 0.5)
        dv = (Pr[1, 0] * xs + Pr[1, 1] * ys + Pr[1, 2] * zs + Pr[1, 3]) * izb - (f // W + 0.5)
        d = depth_r[f].astype(np.float64)
        good = (du * du + dv * dv < max_reproj_error * max_reproj_error) & (np.abs(zb - d) < max_rel_depth_diff * d)
    cand, g_s = cand[good], g_s[good]
    if min_cos_normal is not None:
        n, g_c = V.normal, a + flat_r[cand]
        ok = n[0, g_c] * n[0, g_s] + n[1, g_c] * n[1, g_s] + n[2, g_c] * n[2, g_s] >= min_cos_normal
        cand, g_s = cand[ok], g_s[ok]
    return cand, g_s


# --- the free-space check: the fused cloud against every view -------------------------------

def _free_space_check(V: _Views, pool, out: dict, shapes, load_depth: Callable[[int], ViewMaps],
                      min_confidence: float, margin: float, min_views: int) -> tuple[int, int]:
    """Drops from ``out`` (in place) the points that lie in the free space of at least
    ``min_views`` views (module docstring, step 5); returns how many it dropped and how many
    views it read.  Each view's depth and validity from memory where it is still there, else
    from ``load_depth``."""
    if not out["points"]:
        return 0, 0
    XP = np.concatenate(out["points"]).astype(np.float64)  # (P, 3): the kernel's layout
    X = XP.T  # (3, P): numpy's
    # each reference's points are one piece; a piece whose bounding box lies wholly outside a
    # view's image is not projected into it (none of its points could fall on a pixel)
    sizes = [len(p) for p in out["points"]]
    starts = np.cumsum([0] + sizes)
    corners = np.stack([np.stack(np.meshgrid(*zip(p.min(0), p.max(0)), indexing="ij"), -1).reshape(8, 3)
                        if len(p) else np.zeros((8, 3)) for p in out["points"]]).astype(np.float64)  # (pieces, 8, 3)
    nonempty = np.array(sizes) > 0

    def seen_through(i):  # the points lying in view i's free space (indices into the cloud), and whether it was read
        pieces = np.flatnonzero(nonempty & _may_fall_inside(corners, shapes[i], _projection(V.cameras[i])))
        if not len(pieces):
            return np.zeros(0, np.int64), False
        if V.resident(i):
            a, (h, w) = V.start(i), V.shape[i]
            depth, valid, cam = V.depth[i], V.valid[a:a + h * w].reshape(h, w), V.camera[i]
        else:
            depth, valid, cam = _prepared(load_depth(i), shapes[i], i, min_confidence, colors=False)[:3]
        if len(pieces) == int(np.count_nonzero(nonempty)):
            return _in_free_space(X, depth, valid, cam, margin, V.kernel, XP), not V.resident(i)
        idx = np.concatenate([np.arange(starts[j], starts[j + 1]) for j in pieces])
        return idx[_in_free_space(X[:, idx], depth, valid, cam, margin, V.kernel,
                                  None if V.kernel is None else XP[idx])], not V.resident(i)

    found = list(pool.map(seen_through, range(len(shapes))))
    hits = [h for h, _ in found]
    counts = np.bincount(np.concatenate(hits), minlength=X.shape[1]) if hits else np.zeros(X.shape[1], np.int64)
    keep = counts < min_views
    start = 0
    for j, c in enumerate(out["count"]):  # the per-reference pieces, filtered
        k = keep[start:start + len(c)]
        start += len(c)
        for key in ("points", "colors", "normals", "count", "ref") + (("pix",) if out["pix"] else ()):
            out[key][j] = out[key][j][k]
    return int(np.count_nonzero(~keep)), sum(read for _, read in found)


def free_space_keep(points: np.ndarray, shapes: Sequence[tuple[int, int]], load_depth: Callable[[int], ViewMaps],
                    *, min_confidence: float, margin: float, min_views: int = 2) -> np.ndarray:
    """(P,) bool: which of the fused ``points`` (P, 3) the free-space check keeps (module
    docstring, step 5), against the views ``0 .. len(shapes) - 1`` read one at a time by
    ``load_depth(i)`` (colours not needed).  The check is a rule per point, so a cloud checked
    in pieces (tiles' merged chunks) keeps what :func:`fuse_streamed` keeps over all of it."""
    _check_free_space(margin, min_views)
    points = np.asarray(points, dtype=np.float32)
    counts = np.zeros(len(points), np.int64)
    if not len(points):
        return counts < min_views
    XP = np.ascontiguousarray(points.astype(np.float64))
    X = XP.T
    corners = np.stack(np.meshgrid(*zip(points.min(0), points.max(0)), indexing="ij"), -1).reshape(1, 8, 3)
    kern = kernel.KERNEL
    for i in range(len(shapes)):
        m = load_depth(i)
        if not _may_fall_inside(corners.astype(np.float64), shapes[i], _projection(m.camera))[0]:
            continue
        depth, valid, cam = _prepared(m, shapes[i], i, min_confidence, colors=False)[:3]
        hit = _in_free_space(X, depth, valid, cam, margin, kern, XP if kern is not None else None)
        counts += np.bincount(hit, minlength=len(points))
    return counts < min_views


def _may_fall_inside(corners: np.ndarray, shape: tuple[int, int], P: np.ndarray) -> np.ndarray:
    """Per box (its 8 ``corners``, (boxes, 8, 3)): False where the box surely projects outside
    the image of ``shape`` through the projection ``P`` (3x4): every corner in front of the camera
    and all of them beyond one side of the image (the projection of a box is the hull of its
    corners' there)."""
    h, w = shape
    x, y, z = corners[..., 0], corners[..., 1], corners[..., 2]
    zs = P[2, 0] * x + P[2, 1] * y + P[2, 2] * z + P[2, 3]
    front = np.all(zs > 0, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        us = (P[0, 0] * x + P[0, 1] * y + P[0, 2] * z + P[0, 3]) / zs
        vs = (P[1, 0] * x + P[1, 1] * y + P[1, 2] * z + P[1, 3]) / zs
    beyond = np.all(us < 0, 1) | np.all(us >= w, 1) | np.all(vs < 0, 1) | np.all(vs >= h, 1)
    return ~(front & beyond)


def _in_free_space(X: np.ndarray, depth: np.ndarray, valid: np.ndarray, cam: Camera, margin: float,
                   kern=None, XP: np.ndarray | None = None) -> np.ndarray:
    """The indices of the points ``X`` (3, P) that project onto a ``valid`` pixel of the view
    and lie in front of every valid depth of its 3 x 3 window by more than ``margin`` of it.
    With the compiled kernel ``kern`` the same from ``XP``, the same points as C-contiguous (P, 3)."""
    h, w = depth.shape
    Pm = _projection(cam)
    # the nearest surface of each pixel's 3 x 3 window (invalid pixels: none, +inf)
    near = np.pad(np.where(valid, depth, np.float32(np.inf)).astype(np.float32), 1, constant_values=np.inf)
    wmin = near[1:h + 1, 1:w + 1].copy()
    for dr in (0, 1, 2):
        for dc in (0, 1, 2):
            np.minimum(wmin, near[dr:dr + h, dc:dc + w], out=wmin)
    # what a point's depth must be below to be seen through: 0 (never) where the pixel is not valid
    limit = np.where(valid, wmin.astype(np.float64) * (1.0 - margin), 0.0).ravel()
    if kern is not None:
        return kern.free_space(XP, Pm, limit, w, h)
    found = []
    for a in range(0, X.shape[1], _FREE_SPACE_CHUNK):  # a chunk of points at a time: bounded temporaries
        x, y, z = X[:, a:a + _FREE_SPACE_CHUNK]
        with np.errstate(divide="ignore", invalid="ignore"):
            zs = Pm[2, 0] * x + Pm[2, 1] * y + Pm[2, 2] * z + Pm[2, 3]
            izs = 1.0 / zs
            us = np.floor((Pm[0, 0] * x + Pm[0, 1] * y + Pm[0, 2] * z + Pm[0, 3]) * izs)
            vs = np.floor((Pm[1, 0] * x + Pm[1, 1] * y + Pm[1, 2] * z + Pm[1, 3]) * izs)
            idx = np.flatnonzero((zs > 0) & (us >= 0) & (us < w) & (vs >= 0) & (vs < h))
        f = vs[idx].astype(np.int64) * w + us[idx].astype(np.int64)
        hit = zs[idx] < limit[f]
        found.append(a + idx[hit])
    return np.concatenate(found) if found else np.zeros(0, np.int64)


def _check_free_space(margin: float | None, views: int) -> None:
    if margin is not None and not 0 < float(margin) < 1:
        raise ValueError(f"free_space_margin must be a relative depth in (0, 1), got {margin}")
    if int(views) < 1:
        raise ValueError(f"free_space_views must be >= 1, got {views}")


# --- the per-pixel tables the rule reads -----------------------------------------------------

class _Views:
    """The per-pixel data of the views in memory, flat: ``capacity`` slots of the largest view's
    pixels (view ``i`` at :meth:`start` ``(i)`` ... + ``H_i W_i`` while in memory), plus one
    sentinel pixel at the end that is never valid: validity, *dedup*'s used flags, colours, and at
    valid pixels the back-projected world point (x, y, z) and the world normal (0 elsewhere)."""

    def __init__(self, shapes: Sequence[tuple[int, int]], capacity: int, region: Region | None = None):
        self.shape = [tuple(int(x) for x in s) for s in shapes]
        self.slot_size = max([h * w for h, w in self.shape] + [1])
        total = capacity * self.slot_size + 1  # + the sentinel
        self.sentinel = total - 1
        self.valid = np.zeros(total, bool)
        self.kernel = kernel.KERNEL  # the compiled kernel, or None: numpy
        if self.kernel is not None:  # the kernel's table: a pixel's point and normal side by side
            self.XN = np.zeros((total, 6))
            self.X, self.normal = self.XN[:, :3].T, self.XN[:, 3:].T  # (3, total) views of it
        else:
            self.XN = None
            self.X = np.zeros((3, total))
            self.normal = np.zeros((3, total))  # filled by normals_at, for the pixels that need them
        self.color = np.full((3, total), 128, np.uint8)  # (uint8: the same exact integer sums as float)
        self._have_normal = np.zeros(total, bool)
        self.used = np.zeros(total, bool)
        self.offset = np.full(len(shapes), -1, np.int64)  # view -> its slot's first pixel (-1: not in memory)
        self.free = list(range(capacity - 1, -1, -1))
        self.slot_view = np.full(capacity + 1, -1, np.int64)  # slot -> the view in it (the sentinel's: -1)
        self.depth: dict[int, np.ndarray] = {}
        self.camera: dict[int, Camera] = {}
        self.cameras: dict[int, Camera] = {}  # every view's camera once it was read (kept when it is dropped)
        self.proj: dict[int, np.ndarray] = {}
        self._used_of_dropped: dict[int, np.ndarray] = {}  # view -> its used flags, bit-packed
        # with a Region and dedup: the pixels perhaps used by a point not known here (Region)
        self.region = region
        self.maybe = None if region is None else np.zeros(total, bool)
        self.undecided = 0  # the region's undecided pixels so far
        self._maybe_of_dropped: dict[int, np.ndarray] = {}

    def resident(self, i: int) -> bool:
        return self.offset[i] >= 0

    def start(self, i: int) -> int:
        return int(self.offset[i])

    def make_room(self, k: int, keep: set, next_use: Callable[[int], int]) -> None:
        """Free at least ``k`` slots, dropping the views not in ``keep`` needed again the latest."""
        if len(self.free) >= k:
            return
        others = sorted((i for i in np.flatnonzero(self.offset >= 0) if int(i) not in keep),
                        key=lambda i: (-next_use(int(i)), int(i)))
        for i in others[:k - len(self.free)]:
            self.drop(int(i))

    def drop(self, i: int) -> None:
        a, size = self.start(i), self.shape[i][0] * self.shape[i][1]
        self._used_of_dropped[i] = np.packbits(self.used[a:a + size])
        self.valid[a:a + self.slot_size] = False
        self.used[a:a + self.slot_size] = False
        if self.maybe is not None:
            self._maybe_of_dropped[i] = np.packbits(self.maybe[a:a + size])
            self.maybe[a:a + self.slot_size] = False
        self._have_normal[a:a + self.slot_size] = False
        for table in (self.depth, self.camera, self.proj):
            del table[i]
        self.offset[i] = -1
        self.free.append(a // self.slot_size)

    def load(self, i: int, m: tuple) -> None:
        """View ``i`` into a free slot: ``m`` = (depth, valid, camera, colours) (:func:`_prepared`).
        Independent per view: may run in threads (numpy and the kernel release the GIL)."""
        depth, valid, cam, color = m
        slot = self.free.pop()
        a = slot * self.slot_size
        self.slot_view[slot] = i
        size = depth.size
        self.offset[i] = a
        self.depth[i], self.camera[i], self.proj[i] = depth, cam, _projection(cam)
        self.cameras[i] = cam
        self.valid[a:a + size] = valid.ravel()
        if i in self._used_of_dropped:
            self.used[a:a + size] = np.unpackbits(self._used_of_dropped.pop(i), count=size).astype(bool)
        self.color[:, a:a + size] = 128 if color is None else color.reshape(-1, 3).T
        self._fill(a, depth, valid, cam)
        if self.maybe is not None:
            if i in self._maybe_of_dropped:
                self.maybe[a:a + size] = np.unpackbits(self._maybe_of_dropped.pop(i), count=size).astype(bool)
            else:  # first read: the pixels near the region's border
                flat = np.flatnonzero(valid.ravel())
                self.maybe[a + flat] = self.region.near_border(self.X[:, a + flat])

    def _fill(self, a: int, depth: np.ndarray, valid: np.ndarray, cam: Camera) -> None:
        if self.kernel is not None:
            self.kernel.backproject(depth, valid, np.linalg.inv(cam.K), cam.R, cam.t, self.XN, int(a))
            return
        rows, cols = np.nonzero(valid)
        flat = a + rows * depth.shape[1] + cols
        X = _backproject(cam, cols + 0.5, rows + 0.5, depth[rows, cols].astype(np.float64))
        for j in range(3):
            self.X[j, flat] = X[j]

    def normals_at(self, pixels: np.ndarray, views: list[int] | None = None) -> None:
        """Fills the world normals table (``normal``, and ``XN`` with the kernel) at the
        ``pixels`` (of ``views``, default: every view in memory; only the fused points' pixels
        need normals: computed per pixel from its neighbourhood, so a subset gives the same
        values as all valid pixels)."""
        views = [int(i) for i in np.flatnonzero(self.offset >= 0)] if views is None else views
        slot = pixels // self.slot_size
        todo = {}  # view -> its flat pixels that need a normal (each view's slot alone: not all memory)
        for i in views:
            a, size = self.start(i), self.depth[i].size
            mine = pixels[slot == a // self.slot_size] - a
            need = np.zeros(size, bool)
            need[mine] = True
            need &= ~self._have_normal[a:a + size]  # computed by an earlier call
            self._have_normal[a:a + size] |= need
            todo[i] = np.flatnonzero(need)

        def fill(i):  # independent per view: in threads (numpy releases the GIL)
            depth, cam = self.depth[i], self.camera[i]
            a = self.start(i)
            flat = todo[i]
            if not flat.size:
                return
            if self.kernel is not None:
                self.kernel.normals(depth, np.linalg.inv(cam.K), EDGE_REL_DEPTH, flat, cam.R, self.XN, int(a))
                return
            rows, cols = np.divmod(flat, depth.shape[1])
            n_cam = normals_from_depth(depth, cam.K, EDGE_REL_DEPTH, fallback_to_ray=True,
                                       pixels=(rows, cols)).astype(np.float64)
            R = cam.R
            for j in range(3):
                self.normal[j, a + flat] = n_cam[:, 0] * R[0, j] + n_cam[:, 1] * R[1, j] + n_cam[:, 2] * R[2, j]

        if sum(f.size for f in todo.values()) < _THREADED_NORMALS * len(views):  # small views: the GIL hand-over costs more
            list(map(fill, views))
        else:
            with ThreadPoolExecutor(max_workers=THREADS) as pool:
                list(pool.map(fill, views))


class _SourceGeometry:
    """The sources of one reference, stacked for broadcasting over (source, candidate): their
    projections (rows of ``[K R | K t]``), sizes and offsets in :class:`_Views`."""

    def __init__(self, V: _Views, src: list[int]):
        # flat and contiguous (what the compiled kernel reads); the (m, 1) columns are views of them
        self.P34 = np.stack([V.proj[s] for s in src]).astype(np.float64)  # (m, 3, 4)
        self.W1 = np.array([V.shape[s][1] for s in src], np.float64)
        self.H1 = np.array([V.shape[s][0] for s in src], np.float64)
        self.offset1 = V.offset[src].astype(np.float64)
        self.P = [[self.P34[:, i, j, None] for j in range(4)] for i in range(3)]  # each (m, 1)
        self.W, self.H, self.offset = self.W1[:, None], self.H1[:, None], self.offset1[:, None]


def _prepared(m: ViewMaps, shape: tuple[int, int], i: int, min_confidence: float, colors: bool = True) -> tuple:
    """(depth float32, valid, camera, colours or None) of a loaded view, its shapes checked
    (``colors=False``: the colours are left out, None)."""
    depth = np.ascontiguousarray(m.depth, dtype=np.float32)
    if depth.shape != tuple(shape) or (m.camera.height, m.camera.width) != depth.shape:
        raise ValueError(f"fuse_views: depth map {i} is {depth.shape[::-1]} (WxH) but its camera "
                         f"is {m.camera.width}x{m.camera.height} (expected {tuple(shape)[::-1]}); "
                         "pass cameras at the depth resolution")
    color = None if not colors else m.color.result() if isinstance(m.color, Future) else m.color
    if color is not None:
        color = np.asarray(color)
        if color.shape != depth.shape + (3,):
            raise ValueError(f"fuse_views: colour image {i} has shape {color.shape}, expected {depth.shape + (3,)}")
    valid = _valid_map(depth, None if m.conf is None else np.asarray(m.conf), min_confidence, m.mask)
    return depth, valid, m.camera, color


def _valid_map(depth: np.ndarray, conf: np.ndarray | None, min_confidence: float,
               mask: np.ndarray | None) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth > 0)
        if conf is not None:
            valid &= conf >= min_confidence  # NaN confidence is not confident
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    return valid


def _projection(cam: Camera) -> np.ndarray:
    """``[K R | K t]`` (3x4) of a pinhole camera (``K``'s last row ``0 0 1``): row 2 gives the
    depth ``z``, rows 0 and 1 divided by it the pixel coordinates."""
    return np.hstack([cam.K @ cam.R, (cam.K @ cam.t)[:, None]])


def _backproject(cam: Camera, u: np.ndarray, v: np.ndarray, d: np.ndarray) -> list[np.ndarray]:
    """World x, y, z of pixels ``(u, v)`` at depths ``d``: :meth:`Camera.backproject` written
    component-wise (no (N, 3) matrix products, which go through multi-threaded BLAS)."""
    Ki, R, t = np.linalg.inv(cam.K), cam.R, cam.t
    c = [(Ki[i, 0] * u + Ki[i, 1] * v + Ki[i, 2]) * d - t[i] for i in range(3)]
    return [c[0] * R[0, j] + c[1] * R[1, j] + c[2] * R[2, j] for j in range(3)]


# --- inputs and outputs of fuse_views --------------------------------------------------------

def _check_inputs(depths, confs_, cameras, colors, sources, masks) -> None:
    n = len(depths)
    for what, seq in (("confs", confs_), ("cameras", cameras), ("colors", colors),
                      ("sources", sources), ("masks", masks)):
        if seq is not None and len(seq) != n:
            raise ValueError(f"fuse_views: {len(seq)} {what} for {n} depth maps")
    for i, (d, cam) in enumerate(zip(depths, cameras)):
        d = np.asarray(d)
        if d.shape != (cam.height, cam.width):
            raise ValueError(f"fuse_views: depth map {i} is {d.shape[::-1]} (WxH) but its camera "
                             f"is {cam.width}x{cam.height}; pass cameras at the depth resolution")
        for what, seq, shape in (("confidence", confs_, d.shape), ("colour image", colors, d.shape + (3,)),
                                 ("mask", masks, d.shape)):
            if seq is not None and seq[i] is not None and not isinstance(seq[i], Future) \
                    and np.asarray(seq[i]).shape != shape:
                raise ValueError(f"fuse_views: {what} {i} has shape {np.asarray(seq[i]).shape}, "
                                 f"expected {shape}")
        for s in sources[i]:
            if not 0 <= int(s) < n or int(s) == i:
                raise ValueError(f"fuse_views: view {i} lists invalid source {s}")


def _min_cos_normal(max_normal_error: float | None) -> float | None:
    """The cosine of ``max_normal_error`` (degrees), None for no check (None, or >= 180)."""
    if max_normal_error is None:
        return None
    e = float(max_normal_error)
    if not 0 < e:
        raise ValueError(f"max_normal_error must be positive (degrees), got {max_normal_error}")
    return None if e >= 180 else float(np.cos(np.radians(e)))
