"""Fusion: per-view depth maps to one coloured point cloud with normals (``fused.ply``).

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

Normals come from the depth maps: the cross product of the back-projected horizontal and
vertical neighbours (central differences; one-sided where a neighbour is missing or is across a
depth edge, i.e. differs by more than ``EDGE_REL_DEPTH`` relative depth), oriented toward the
camera that measured it; where neither side exists, the unit vector toward the camera.

*dedup* (default on, like COLMAP's fusion): a source pixel that contributed to a fused point is
marked used and is not taken as a reference pixel later, so a surface seen by n views is not
emitted n times.  Used pixels remain valid *evidence* for later references.  The result depends
on the order of the views and is deterministic.

The per-pixel work (back-projection, normals, the consistency check, each reference's
bookkeeping, the points' sums) runs in a small compiled kernel where the install built it
(:mod:`cider_pipeline.fusekernel`, 2-3x faster), in numpy otherwise: the same bytes either way.
"""
from __future__ import annotations

import argparse
import logging
import os
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from . import fusekernel
from . import workspace as ws
from .geometry import Camera, camera_from_mvsnet
from .io import mvsnet
from .io.images import read_image
from .io.pfm import read_pfm
from .io.ply import write_ply
from .utils import CiderError, file_fingerprint
from .views import MIN_RELATIVE_SCORE, check_min_relative_score, select_sources

logger = logging.getLogger(__name__)

EDGE_REL_DEPTH = 0.05  # neighbours farther apart than this (relative depth) are across an edge
_THREADS = min(8, os.cpu_count() or 1)  # per-view work (reading, decoding, normals) in threads
_BLOCK = 65536  # (sources x candidates) checked at once: temporaries of 512 KiB, within L2
_THREADED_BLOCKS = 4  # a reference's blocks are checked in threads when it has at least this many
_THREADED_NORMALS = 32768  # normals of the views in threads when the views need this many on average

#: MVSNet's published values (DTU): probability 0.8, 1 px, 1 % depth, 3 consistent views.
_PAPER = {
    "min_confidence": 0.8,
    "max_rel_depth_diff": 0.01,
    "max_reproj_error": 1.0,
    "min_views": 3,
    "num_sources": 10,
    "min_source_score": MIN_RELATIVE_SCORE,
    "dedup": True,
    "max_normal_error": None,
}

confs = {
    "default": dict(_PAPER),
    # The default rules plus COLMAP's normal check: a source pixel counts only where its normal
    # is within 10 deg of the reference pixel's.  Drops points whose depth agrees but whose
    # surface does not (noise on weak texture, silhouette halos): a higher F-score on every
    # benchmark set (docs/BENCHMARKS.md, "Fusion against COLMAP's").
    "normals": {**_PAPER, "max_normal_error": 10.0},
    # Fewer source views checked per reference: about half the time of 'default'.
    "fast": {**_PAPER, "num_sources": 5},
    # Stricter: more confident and tighter depth agreement; fewer, more accurate points.
    "high": {**_PAPER, "min_confidence": 0.9, "max_rel_depth_diff": 0.005},
}


@dataclass
class FusionResult:
    points: np.ndarray     # (P, 3) float32 world coordinates
    colors: np.ndarray     # (P, 3) uint8 RGB
    normals: np.ndarray    # (P, 3) float32 unit normals
    num_views: np.ndarray  # (P,) int32: consistent views of each point, the reference included
    stats: dict = field(default_factory=dict)
    ref_views: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))  # (P,) reference view (list position)


# --- helpers --------------------------------------------------------------------------------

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


class _Views:
    """All views' per-pixel data, flat and concatenated (view ``i`` at ``offset[i]`` ... +
    ``H_i W_i``), plus one sentinel pixel at the end that is never valid: validity, depth, and at
    valid pixels the back-projected world point (x, y, z) and the world normal (0 elsewhere)."""

    def __init__(self, depths: list[np.ndarray], valid: list[np.ndarray], cameras: Sequence[Camera]):
        sizes = [d.size for d in depths]
        self.offset = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        total = int(self.offset[-1]) + 1  # + the sentinel
        self.sentinel = total - 1
        self.valid = np.zeros(total, bool)
        self.kernel = fusekernel.KERNEL  # the compiled kernel, or None: numpy
        if self.kernel is not None:  # the kernel's table: a pixel's point and normal side by side
            self.XN = np.zeros((total, 6))
            self.X, self.normal = self.XN[:, :3].T, self.XN[:, 3:].T  # (3, total) views of it
        else:
            self.XN = None
            self.X = np.zeros((3, total))
            self.normal = np.zeros((3, total))  # filled by normals_at, for the pixels that need them
        self._have_normal = np.zeros(total, bool)
        self.used = np.zeros(total, bool)
        self._depths, self._cameras = depths, cameras

        def fill(i):  # independent per view: in threads (numpy releases the GIL)
            self._fill(i, depths[i], valid[i], cameras[i])

        with ThreadPoolExecutor(max_workers=_THREADS) as pool:
            list(pool.map(fill, range(len(depths))))

    def _fill(self, i: int, depth: np.ndarray, valid: np.ndarray, cam: Camera) -> None:
        a, b = self.offset[i], self.offset[i + 1]
        self.valid[a:b] = valid.ravel()
        if self.kernel is not None:
            self.kernel.backproject(depth, valid, np.linalg.inv(cam.K), cam.R, cam.t, self.XN, int(a))
            return
        rows, cols = np.nonzero(valid)
        flat = a + rows * depth.shape[1] + cols
        X = _backproject(cam, cols + 0.5, rows + 0.5, depth[rows, cols].astype(np.float64))
        for j in range(3):
            self.X[j, flat] = X[j]

    def normals_at(self, pixels: np.ndarray) -> None:
        """Fills the world normals table (``normal``, and ``XN`` with the kernel) at the global
        ``pixels`` (only the fused
        points' pixels need normals: computed per pixel from its neighbourhood, so a subset gives
        the same values as all valid pixels)."""
        from .geometry import normals_from_depth

        need = np.zeros(self.valid.size, bool)
        need[pixels] = True
        need &= ~self._have_normal  # computed by an earlier call
        self._have_normal |= need

        def fill(i):  # independent per view: in threads (numpy releases the GIL)
            depth, cam = self._depths[i], self._cameras[i]
            a, b = self.offset[i], self.offset[i + 1]
            flat = np.flatnonzero(need[a:b])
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

        views = range(len(self._depths))
        if np.count_nonzero(need) < _THREADED_NORMALS * len(views):  # small views: the GIL hand-over costs more
            list(map(fill, views))
        else:
            with ThreadPoolExecutor(max_workers=_THREADS) as pool:
                list(pool.map(fill, views))


class _SourceGeometry:
    """The sources of one reference, stacked for broadcasting over (source, candidate): their
    projections (rows of ``[K R | K t]``), sizes and offsets in :class:`_Views`."""

    def __init__(self, V: _Views, proj: list[np.ndarray], depths: list[np.ndarray], src: list[int]):
        # flat and contiguous (what the compiled kernel reads); the (m, 1) columns are views of them
        self.P34 = np.stack([proj[s] for s in src]).astype(np.float64)  # (m, 3, 4)
        self.W1 = np.array([depths[s].shape[1] for s in src], np.float64)
        self.H1 = np.array([depths[s].shape[0] for s in src], np.float64)
        self.offset1 = V.offset[src].astype(np.float64)
        self.P = [[self.P34[:, i, j, None] for j in range(4)] for i in range(3)]  # each (m, 1)
        self.W, self.H, self.offset = self.W1[:, None], self.H1[:, None], self.offset1[:, None]


def _consistent_pairs(V: _Views, geo: _SourceGeometry, Pr: np.ndarray, flat_r: np.ndarray, a: int, W: int,
                      depth_r: np.ndarray, max_reproj_error: float, max_rel_depth_diff: float,
                      min_cos_normal: float | None = None):
    """The consistent (candidate, source pixel) pairs of reference candidates ``flat_r`` (flat
    pixels of the reference, which starts at ``a`` in ``V`` and is ``W`` wide): candidate
    positions in ``flat_r`` and global source pixels, ordered by source, then candidate.
    ``min_cos_normal``: also require this cosine between the two pixels' normals (``V.normal``
    filled at every valid pixel).  The compiled kernel (:mod:`~cider_pipeline.fusekernel`), where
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


def _color_table(colors, depths: list[np.ndarray], total: int) -> np.ndarray:
    """(3, total) uint8 colours of all views' pixels, concatenated like :class:`_Views`
    (grey 128 for views without colours); resolves colour futures, checking their shapes.
    (uint8, not float: an eighth of the memory to gather from, the same exact integer sums.)"""
    table = np.full((3, total), 128, np.uint8)
    if colors is None:
        return table
    a = 0
    for i, d in enumerate(depths):
        c = colors[i]
        if isinstance(c, Future):
            c = c.result()
        if c is not None:
            c = np.asarray(c)
            if c.shape != d.shape + (3,):
                raise ValueError(f"fuse_views: colour image {i} has shape {c.shape}, expected {d.shape + (3,)}")
            table[:, a:a + d.size] = c.reshape(-1, 3).T
        a += d.size
    return table


def _min_cos_normal(max_normal_error: float | None) -> float | None:
    """The cosine of ``max_normal_error`` (degrees), None for no check (None, or >= 180)."""
    if max_normal_error is None:
        return None
    e = float(max_normal_error)
    if not 0 < e:
        raise ValueError(f"max_normal_error must be positive (degrees), got {max_normal_error}")
    return None if e >= 180 else float(np.cos(np.radians(e)))


# --- the core -------------------------------------------------------------------------------

def fuse_views(depths: Sequence[np.ndarray], confs: Sequence[np.ndarray] | None,
               cameras: Sequence[Camera], colors: Sequence[np.ndarray | Future | None] | None,
               sources: Sequence[Sequence[int]], min_confidence: float = 0.8,
               max_rel_depth_diff: float = 0.01, max_reproj_error: float = 1.0,
               min_views: int = 3, masks: Sequence[np.ndarray | None] | None = None, *,
               dedup: bool = True, max_normal_error: float | None = None,
               progress: Callable[[int], None] | None = None) -> FusionResult:
    """Fuse depth maps by geometric consistency (see the module docstring for the method).

    ``depths[i]`` (HxW, 0 = no depth), ``confs[i]`` (HxW; None = all confident),
    ``cameras[i]`` at the depth map's resolution, ``colors[i]`` (HxWx3 uint8 at the depth
    resolution, or a ``concurrent.futures.Future`` of one, waited for only when the colours are
    summed at the end, so that decoding can overlap the fusion; None = grey), ``sources[i]``:
    positions in these lists of the views to check view i against, ``masks[i]``: optional HxW
    bool, False pixels are neither reference nor evidence.  ``max_normal_error``: degrees, or
    None (no normal check).  ``progress(i)`` is called after reference view ``i``.

    Each reference view is checked against all its sources in one batched pass (arrays of
    sources x candidates); every point's sums (position, normal, colour) are taken at the end,
    over the reference pixel first and then the consistent source pixels in the order of the
    sources, as the plain per-pair loop does (``tests/fuse_reference.py``).

    ``stats``: ``num_points``, ``views_histogram`` ``{k: points seen by k views}``, and per view
    (``per_view``): ``candidates`` (confident pixels), ``already_fused`` (skipped by dedup),
    ``fused`` (points emitted with this view as reference).
    """
    n = len(depths)
    _check_inputs(depths, confs, cameras, colors, sources, masks)
    if min_views < 1:
        raise ValueError(f"fuse_views: min_views must be >= 1, got {min_views}")
    min_cos_normal = _min_cos_normal(max_normal_error)
    depths = [np.ascontiguousarray(d, dtype=np.float32) for d in depths]
    valid = [_valid_map(depths[i], None if confs is None or confs[i] is None else np.asarray(confs[i]),
                        min_confidence, None if masks is None else masks[i]) for i in range(n)]
    V = _Views(depths, valid, cameras)
    proj = [_projection(c) for c in cameras]
    if min_cos_normal is not None:
        V.normals_at(np.flatnonzero(V.valid))  # every pixel may be a reference or a source

    # contributions of the kept points: global pixel and point id, per reference the reference
    # pixels first, then the consistent source pixels in source order
    contrib_pix, contrib_pt, out_cnt, out_ref, per_view = [], [], [], [], []
    num_points = 0
    with ThreadPoolExecutor(max_workers=_THREADS) as pool:
        for r in range(n):
            H, W = depths[r].shape
            a = V.offset[r]
            valid_r = V.valid[a:a + H * W]
            used_r = V.used[a:a + H * W]
            flat_r = np.flatnonzero(valid_r & ~used_r)
            already = int(np.count_nonzero(valid_r & used_r))
            g_r = a + flat_r
            N = len(flat_r)
            src = [int(s) for s in sources[r]]
            if src and N:
                geo = _SourceGeometry(V, proj, depths, src)
                depth_r = depths[r].ravel()
                # in blocks of candidates, so that the (sources x block) temporaries stay in cache;
                # every candidate's pairs lie in one block, by source: the order of the sums holds
                # (independent: in threads where there are many, numpy releases the GIL; with a
                # few short blocks the threads' handing over of the GIL costs more than it gains)
                step = max(256, _BLOCK // len(src))
                starts = range(0, N, step)
                found = list((pool.map if len(starts) >= _THREADED_BLOCKS else map)(lambda i: _consistent_pairs(
                    V, geo, proj[r], flat_r[i:i + step], a, W, depth_r, max_reproj_error, max_rel_depth_diff,
                    min_cos_normal), starts))
                cand = np.concatenate([c + i for (c, _), i in zip(found, starts)])
                g_s = np.concatenate([g for _, g in found])
            else:
                cand = g_s = np.zeros(0, np.int64)
            if V.kernel is not None:  # the same, in one pass
                kept_count, pix_r, pt_r = V.kernel.collect(cand, g_s, N, g_r, min_views, num_points, dedup, V.used)
                contrib_pix.append(pix_r)
                contrib_pt.append(pt_r)
                out_cnt.append(kept_count)
                nk = len(kept_count)
            else:
                count = 1 + np.bincount(cand, minlength=N)  # the reference and its consistent pairs
                keep = count >= min_views
                nk = int(np.count_nonzero(keep))
                rank = np.cumsum(keep) - 1  # candidate position -> kept position
                kept = keep[cand]
                g_src = g_s[kept]
                contrib_pix += [g_r[keep], g_src]
                contrib_pt += [num_points + np.arange(nk), num_points + rank[cand[kept]]]
                if dedup:
                    V.used[g_src] = True
                    V.used[g_r[keep]] = True
                out_cnt.append(count[keep].astype(np.int32))
            num_points += nk
            out_ref.append(np.full(nk, r, np.int32))
            per_view.append({"candidates": int(np.count_nonzero(valid_r)), "already_fused": already, "fused": nk})
            if progress is not None:
                progress(r)

    num_views = np.concatenate(out_cnt) if out_cnt else np.zeros(0, np.int32)
    ks, cnt = np.unique(num_views, return_counts=True)
    stats = {
        "num_points": int(num_views.size),
        "views_histogram": {int(a): int(b) for a, b in zip(ks, cnt)},
        "per_view": per_view,
    }
    if n == 0:
        z = np.zeros((0, 3), np.float32)
        return FusionResult(z, np.zeros((0, 3), np.uint8), z.copy(), num_views, stats)
    pix, pt = np.concatenate(contrib_pix), np.concatenate(contrib_pt)
    V.normals_at(pix)
    color_table = _color_table(colors, depths, V.sentinel + 1)
    num_views = num_views.astype(np.int32)
    if V.kernel is not None:  # the same sums in the same order, and the same arithmetic, in C
        points, normals, col = V.kernel.finish(V.kernel.point_sums(pt, pix, V.XN, color_table, num_points),
                                               num_views)
    else:
        def sums(table):  # (P, 3): per point, in the order of the contributions (bincount adds in order)
            return np.stack([np.bincount(pt, weights=table[j, pix], minlength=num_points) for j in range(3)], axis=1)

        k = num_views.astype(np.float64)[:, None]
        sum_nrm = sums(V.normal)
        points = (sums(V.X) / k).astype(np.float32)
        norm = np.linalg.norm(sum_nrm, axis=1, keepdims=True)
        normals = (sum_nrm / np.where(norm > 0, norm, 1.0)).astype(np.float32)
        col = np.clip(np.round(sums(color_table) / k), 0, 255).astype(np.uint8)
    return FusionResult(points, col, normals, num_views, stats, np.concatenate(out_ref))


# --- the stage ------------------------------------------------------------------------------

def colors_at_depth_resolution(image: np.ndarray, image_cam: Camera, depth_cam: Camera) -> np.ndarray:
    """The image resampled onto the depth map's pixel grid (HxWx3 uint8, or any HxW(xC) array).

    A plain resize (``cv2.INTER_AREA``) when the depth camera is the image camera resized; when
    the depth map is also cropped (its principal point shifted), the resized image is shifted
    to match (the pose is assumed shared).
    """
    Hd, Wd = depth_cam.height, depth_cam.width
    Hi, Wi = image.shape[:2]
    sx = depth_cam.K[0, 0] / image_cam.K[0, 0]
    sy = depth_cam.K[1, 1] / image_cam.K[1, 1]
    Wr, Hr = max(int(round(Wi * sx)), 1), max(int(round(Hi * sy)), 1)
    resized = image if (Wr, Hr) == (Wi, Hi) else cv2.resize(image, (Wr, Hr), interpolation=cv2.INTER_AREA)
    ax, ay = Wr / Wi, Hr / Hi  # the scale the resize really applied
    # depth pixel coordinate u_d = sx * u_i + ox (pixel corners at integers, see geometry.py)
    ox = depth_cam.K[0, 2] - sx * image_cam.K[0, 2]
    oy = depth_cam.K[1, 2] - sy * image_cam.K[1, 2]
    if (Wr, Hr) == (Wd, Hd) and abs(ox) < 1e-2 and abs(oy) < 1e-2:
        return np.ascontiguousarray(resized)
    # u_d = (sx / ax) u_r + ox, in OpenCV's centre-at-integer coordinates (u - 0.5)
    mx, my = sx / ax, sy / ay
    M = np.array([[mx, 0.0, ox + 0.5 * mx - 0.5], [0.0, my, oy + 0.5 * my - 0.5]])
    return cv2.warpAffine(resized, M, (Wd, Hd), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def jpeg_reduction(path, image_cam: Camera, depth_cam: Camera) -> int:
    """The largest factor (8, 4, 2; else 1) by which a JPEG can be decoded reduced
    (:func:`~cider_pipeline.io.images.read_image`) for colours at the depth resolution: one
    dividing both the image size and the integer scale from the image to the depth map (so the
    reduced image is the image scaled by exactly 1/factor and what remains is a whole-pixel
    average, as decoding whole does)."""
    if Path(path).suffix.lower() not in (".jpg", ".jpeg"):
        return 1
    scale = [image_cam.K[i, i] / depth_cam.K[i, i] for i in (0, 1)]
    if any(abs(s - round(s)) > 1e-6 for s in scale):
        return 1
    for f in (8, 4, 2):
        if (image_cam.width % f == 0 and image_cam.height % f == 0
                and all(round(s) % f == 0 for s in scale)):
            return f
    return 1


def colors_of_view(path, image_cam: Camera, depth_cam: Camera, color_map=None) -> np.ndarray:
    """A view's colours at the depth resolution (:func:`colors_at_depth_resolution`).

    ``color_map``: the colour map ``cider depth`` wrote (``depth/NNNNNNNN_color.png``), used
    when it exists, is not older than the image and has the depth map's size (no photo to
    decode).  Otherwise the image is decoded, a JPEG reduced where the depth resolution allows
    (:func:`jpeg_reduction`): libjpeg's scaled decoding instead of decoding whole and averaging,
    within 8 grey levels of it, mean < 0.5 (``tests/test_fuse.py``)."""
    if color_map is not None:
        try:
            cm = Path(color_map)
            if cm.exists() and cm.stat().st_mtime_ns >= Path(path).stat().st_mtime_ns:
                colors = read_image(cm)
                if colors.shape[:2] == (depth_cam.height, depth_cam.width):
                    return colors
                logger.warning("%s: size %dx%d is not the depth map's; colours from the image", cm,
                               colors.shape[1], colors.shape[0])
        except (OSError, CiderError):
            logger.warning("%s: unreadable; colours from the image", color_map)
    f = jpeg_reduction(path, image_cam, depth_cam)
    cam = image_cam if f == 1 else image_cam.resized_to(image_cam.width // f, image_cam.height // f)
    return colors_at_depth_resolution(read_image(path, reduce=f), cam, depth_cam)


def _settings(conf: str, overrides: dict) -> dict:
    if conf not in confs:
        raise CiderError(f"unknown fusion preset '{conf}' (choose from {', '.join(confs)})")
    settings = dict(confs[conf])
    settings.update({k: v for k, v in overrides.items() if v is not None})
    settings["min_confidence"] = float(settings["min_confidence"])
    settings["max_rel_depth_diff"] = float(settings["max_rel_depth_diff"])
    settings["max_reproj_error"] = float(settings["max_reproj_error"])
    settings["min_views"] = int(settings["min_views"])
    settings["num_sources"] = int(settings["num_sources"])
    try:
        settings["min_source_score"] = check_min_relative_score(settings["min_source_score"])
    except ValueError as e:
        raise CiderError(str(e)) from None
    settings["dedup"] = bool(settings["dedup"])
    mne = settings["max_normal_error"]
    if mne is not None and not float(mne) >= 0:
        raise CiderError(f"max_normal_error must be an angle in degrees (0 turns the check off), got {mne}")
    settings["max_normal_error"] = None if mne is None or float(mne) == 0 else float(mne)  # 0: off
    if settings["min_views"] < 1:
        raise CiderError(f"min_views must be at least 1, got {settings['min_views']}")
    return settings


def find_masks(mask_dir, names: Sequence[str]) -> dict[str, Path]:
    """The mask file of each image name in ``mask_dir``.

    Matched by the same file name, else the same stem with any image extension (``a.jpg`` ->
    ``a.png``), else a numeric stem of the same value (DTU: ``000.png`` for ``000000.png``).
    Names without a mask are left out; an ambiguous match is an error.
    """
    from .io.images import is_image_name

    mask_dir = Path(mask_dir)
    if not mask_dir.is_dir():
        raise CiderError(f"{mask_dir}: mask folder does not exist")
    files = sorted(p for p in mask_dir.iterdir() if p.is_file() and is_image_name(p.name))
    if not files:
        raise CiderError(f"{mask_dir}: no mask images")
    by_name = {p.name: p for p in files}
    by_stem: dict[str, list[Path]] = {}
    by_number: dict[int, list[Path]] = {}
    for p in files:
        by_stem.setdefault(p.stem, []).append(p)
        if p.stem.isdigit():
            by_number.setdefault(int(p.stem), []).append(p)
    out = {}
    for n in names:
        stem = Path(n).stem
        cands = ([by_name[n]] if n in by_name else by_stem.get(stem)
                 or (by_number.get(int(stem)) if stem.isdigit() else None) or [])
        if len(cands) > 1:
            raise CiderError(f"{mask_dir}: several masks match image {n} ({', '.join(p.name for p in cands)})")
        if cands:
            out[n] = cands[0]
    return out


def read_mask(path, image_cam: Camera, depth_cam: Camera) -> np.ndarray:
    """A mask file as bool on the depth map's pixel grid (grey level >= 128 is object).

    The mask is taken at the image's size (resized if it has another), then resampled onto the
    depth grid like the colours (:func:`colors_at_depth_resolution`); a depth pixel is kept only
    when its whole footprint is object (area average >= 0.999): a depth pixel that straddles the
    silhouette mixes object and background depth, and fused it lands outside the object in
    other views (docs/BENCHMARKS.md, "Where DTU's visual-hull precision goes").
    """
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise CiderError(f"{path}: not a readable mask image")
    m = (m >= 128).astype(np.float32)
    if m.shape != (image_cam.height, image_cam.width):
        m = cv2.resize(m, (image_cam.width, image_cam.height), interpolation=cv2.INTER_NEAREST)
    return colors_at_depth_resolution(m, image_cam, depth_cam) >= 0.999


def _summary_from_record(record: dict) -> dict:
    summary = dict(record["summary"])
    summary["views_histogram"] = {int(k): v for k, v in summary["views_histogram"].items()}
    return summary


def main(workspace_dir, conf: str = "default", *, min_confidence: float | None = None,
         min_views: int | None = None, max_rel_depth_diff: float | None = None,
         max_reproj_error: float | None = None, min_source_score: float | None = None,
         max_normal_error: float | None = None, output=None,
         overwrite: bool = False, progress: bool = True, masks=None) -> dict:
    """Fuse the depth maps of a workspace into ``fused.ply`` (or ``output``).

    Each view is checked against the sources ``cider depth`` gives it: those of ``pair.txt``
    scoring at least ``min_source_score`` times the best one (:func:`~cider_pipeline.views.select_sources`),
    up to ``num_sources``, among the views with depth maps.

    ``max_normal_error`` (degrees; 0 = off) overrides the preset's normal check (module docstring).

    ``masks``: a folder of object masks (one image per view, see :func:`find_masks`; white =
    object): pixels outside a view's mask are neither fused nor used as evidence (COLMAP's
    ``StereoFusion.mask_path``).  Views without a mask are fused whole, with a warning.

    Returns a summary: ``output``, ``num_points``, ``views_histogram`` ``{k: points from k
    views}``, ``num_views`` (views fused), ``skipped_views`` (names of views without depth),
    ``time_s``, ``settings`` and ``skipped`` (True when an up-to-date result was kept).
    """
    from tqdm import tqdm

    t0 = time.time()
    root = Path(workspace_dir)
    settings = _settings(conf, {"min_confidence": min_confidence, "min_views": min_views,
                                "max_rel_depth_diff": max_rel_depth_diff,
                                "max_reproj_error": max_reproj_error, "min_source_score": min_source_score,
                                "max_normal_error": max_normal_error})
    output = root / ws.FUSED if output is None else Path(output)
    views = ws.load_views(root)

    present, missing = [], []
    for v in views:
        p = ws.depth_paths(root, v.index)
        (present if all(p[k].exists() for k in ("depth", "conf", "cam")) else missing).append(v)
    if not present:
        raise CiderError(f"no depth maps in {root / ws.DEPTH}; run 'cider depth' first")
    for v in missing:
        logger.warning("view %d (%s) has no depth map (or no confidence/camera); skipped", v.index, v.name)

    mask_files = find_masks(masks, [v.name for v in present]) if masks is not None else {}
    if masks is not None:
        for v in present:
            if v.name not in mask_files:
                logger.warning("no mask for view %d (%s) in %s; fused without a mask", v.index, v.name, masks)
    inputs = {"pair": file_fingerprint(root / ws.PAIR)}
    for name, mp in mask_files.items():
        inputs[f"mask:{name}"] = file_fingerprint(mp)
    for v in present:
        p = ws.depth_paths(root, v.index)
        inputs[f"{v.index:08d}"] = [file_fingerprint(p[k]) for k in ("depth", "conf", "cam")] + [
            file_fingerprint(v.image_path)]
    record_settings = ws.record_settings(settings, {"max_normal_error": None})  # added in session 8
    record = ws.read_record(root, "fuse")
    if (not overwrite and record and output.exists() and record.get("settings") == record_settings
            and record.get("inputs") == inputs and record.get("output") == str(output.resolve())
            and record.get("output_fingerprint") == file_fingerprint(output)):
        logger.info("fusion is up to date (%s); skipped", output)
        return {**_summary_from_record(record), "skipped": True}

    position = {v.index: i for i, v in enumerate(present)}

    def load(v):
        p = ws.depth_paths(root, v.index)
        depth, conf_map = read_pfm(p["depth"]), read_pfm(p["conf"])
        if depth.ndim != 2 or conf_map.shape != depth.shape:
            raise CiderError(f"{p['conf']}: confidence {conf_map.shape} does not match depth {depth.shape}")
        E, K, rng = mvsnet.read_cam(p["cam"])
        cam = camera_from_mvsnet(E, K, depth.shape[1], depth.shape[0], name=v.name, depth_range=rng)
        mask = read_mask(mask_files[v.name], v.camera, cam) if v.name in mask_files else None
        return depth, conf_map, cam, mask

    # the sources of pair.txt that `cider depth` would use (the same relative-score rule, up to
    # num_sources of them), among the views with depth maps
    sources = [[position[s] for s in select_sources(v.sources, len(v.sources), settings["min_source_score"])
                if s in position][:settings["num_sources"]] for v in present]
    # per view and independent: in threads (decoding and numpy release the GIL).  The colours
    # are needed only when the fused points are summed, at the end: their decoding (the
    # longest part of loading) goes on in the pool while the views are fused
    with ThreadPoolExecutor(max_workers=_THREADS) as pool:
        loaded = list(tqdm(pool.map(load, present), total=len(present), desc="fuse: load", unit="view",
                           disable=not progress))
        depths, confs_, cameras, view_masks = (list(x) for x in zip(*loaded))
        colors = [pool.submit(colors_of_view, v.image_path, v.camera, cam, ws.depth_paths(root, v.index)["color"])
                  for v, cam in zip(present, cameras)]
        try:
            with tqdm(total=len(present), desc="fuse", unit="view", disable=not progress) as bar:
                result = fuse_views(depths, confs_, cameras, colors, sources,
                                    min_confidence=settings["min_confidence"],
                                    max_rel_depth_diff=settings["max_rel_depth_diff"],
                                    max_reproj_error=settings["max_reproj_error"],
                                    min_views=settings["min_views"], dedup=settings["dedup"],
                                    max_normal_error=settings["max_normal_error"],
                                    masks=view_masks if mask_files else None,
                                    progress=lambda i: bar.update(1))
        finally:
            for f in colors:
                f.cancel()
    if result.stats["num_points"] == 0:
        logger.warning("fusion kept no points; the PLY is empty (try a lower min_confidence or min_views)")
    write_ply(output, result.points, result.colors, result.normals)

    summary = {
        "output": str(output),
        "num_points": result.stats["num_points"],
        "views_histogram": result.stats["views_histogram"],
        "num_views": len(present),
        "skipped_views": [v.name for v in missing],
        "time_s": round(time.time() - t0, 3),
        "settings": settings,
        "skipped": False,
    }
    ws.write_record(root, "fuse", {
        "settings": record_settings,
        "inputs": inputs,
        "output": str(output.resolve()),
        "output_fingerprint": file_fingerprint(output),
        "summary": {**summary, "views_histogram": {str(k): n for k, n in summary["views_histogram"].items()}},
        "per_view": {v.name: s for v, s in zip(present, result.stats["per_view"])},
    })
    logger.info("fused %d points from %d views into %s", summary["num_points"], len(present), output)
    return summary


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("workspace", type=Path)
    parser.add_argument("--conf", default="default", choices=list(confs))
    parser.add_argument("--min_confidence", type=float)
    parser.add_argument("--min_views", type=int)
    parser.add_argument("--max_rel_depth_diff", type=float)
    parser.add_argument("--max_reproj_error", type=float)
    parser.add_argument("--max_normal_error", type=float)
    parser.add_argument("--output", type=Path)
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    try:
        print(main(args.workspace, args.conf, min_confidence=args.min_confidence, min_views=args.min_views,
                   max_rel_depth_diff=args.max_rel_depth_diff, max_reproj_error=args.max_reproj_error,
                   max_normal_error=args.max_normal_error, output=args.output, overwrite=args.overwrite))
    except CiderError as e:
        raise SystemExit(f"error: {e}")
