"""The plain fusion loop, the oracle of the batched one (cider_pipeline.fuse.consistency.fuse_views).

The consistency rule written the straightforward way: one (reference, source) pair at a time,
projections through Camera.project (matrix products), sums per reference.  Tests compare the
batched fuser with it on analytic scenes; it is not part of the package.
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from cider_pipeline.fuse.consistency import FusionResult, _check_inputs, _valid_map
from cider_pipeline.geometry import Camera, normals_from_depth

EDGE_REL_DEPTH = 0.05


def _uv(rows, cols):
    return np.stack([cols + 0.5, rows + 0.5], axis=-1).astype(np.float64)


class _ViewData:
    def __init__(self, depth, valid, cam, color):
        rows, cols = np.nonzero(valid)
        d = depth[rows, cols].astype(np.float64)
        flat = rows * depth.shape[1] + cols
        self.X = np.zeros((depth.size, 3))
        self.X[flat] = cam.backproject(_uv(rows, cols), d)
        self.normal = np.zeros((depth.size, 3))
        n_cam = normals_from_depth(depth, cam.K, EDGE_REL_DEPTH, fallback_to_ray=True,
                                   pixels=(rows, cols)).astype(np.float64)
        self.normal[flat] = n_cam @ cam.R
        self.valid = valid.ravel()
        self.depth = depth.astype(np.float64).ravel()
        self.color = None if color is None else np.asarray(color).reshape(-1, 3)


def fuse_views_plain(depths: Sequence[np.ndarray], confs: Sequence[np.ndarray] | None,
               cameras: Sequence[Camera], colors: Sequence[np.ndarray] | None,
               sources: Sequence[Sequence[int]], min_confidence: float = 0.8,
               max_rel_depth_diff: float = 0.01, max_reproj_error: float = 1.0,
               min_views: int = 3, masks: Sequence[np.ndarray | None] | None = None, *,
               dedup: bool = True, max_normal_error: float | None = None,
               free_space_margin: float | None = None, free_space_views: int = 2,
               progress: Callable[[int], None] | None = None) -> FusionResult:
    """Fuse depth maps by geometric consistency (see the module docstring for the method).

    ``depths[i]`` (HxW, 0 = no depth), ``confs[i]`` (HxW; None = all confident),
    ``cameras[i]`` at the depth map's resolution, ``colors[i]`` (HxWx3 uint8 at the depth
    resolution; None = grey), ``sources[i]``: positions in these lists of the views to check
    view i against, ``masks[i]``: optional HxW bool, False pixels are neither reference nor
    evidence.  ``progress(i)`` is called after reference view ``i``.

    ``stats``: ``num_points``, ``views_histogram`` ``{k: points seen by k views}``, and per view
    (``per_view``): ``candidates`` (confident pixels), ``already_fused`` (skipped by dedup),
    ``fused`` (points emitted with this view as reference).
    """
    n = len(depths)
    _check_inputs(depths, confs, cameras, colors, sources, masks)
    if min_views < 1:
        raise ValueError(f"fuse_views: min_views must be >= 1, got {min_views}")
    depths = [np.asarray(d, dtype=np.float32) for d in depths]
    valid = [_valid_map(depths[i], None if confs is None or confs[i] is None else np.asarray(confs[i]),
                        min_confidence, None if masks is None else masks[i]) for i in range(n)]
    views = [_ViewData(depths[i], valid[i], cameras[i], None if colors is None else colors[i])
             for i in range(n)]
    used = [np.zeros(d.size, bool) for d in depths]

    def colors_of(v: _ViewData, flat: np.ndarray) -> np.ndarray:
        if v.color is None:
            return np.full((len(flat), 3), 128.0)
        return v.color[flat].astype(np.float64)

    out_pts, out_col, out_nrm, out_cnt, out_ref, per_view = [], [], [], [], [], []
    for r in range(n):
        cam_r, view_r = cameras[r], views[r]
        cand = view_r.valid & ~used[r]
        flat_r = np.nonzero(cand)[0]
        rows, cols = np.divmod(flat_r, depths[r].shape[1])
        d_ref = view_r.depth[flat_r]
        uv_ref = _uv(rows, cols)
        X_ref = view_r.X[flat_r]
        count = np.ones(len(flat_r), np.int32)
        hits = []  # (source, candidate positions, source pixels, their points) of consistent pairs
        for s in sources[r]:
            s = int(s)
            cam_s, view_s = cameras[s], views[s]
            Hs, Ws = depths[s].shape
            uv_s, z_s = cam_s.project(X_ref)
            with np.errstate(invalid="ignore"):
                inside = ((z_s > 0) & (uv_s[:, 0] >= 0) & (uv_s[:, 0] < Ws)
                          & (uv_s[:, 1] >= 0) & (uv_s[:, 1] < Hs))
            idx = np.nonzero(inside)[0]
            flat_s = np.floor(uv_s[idx, 1]).astype(np.int64) * Ws + np.floor(uv_s[idx, 0]).astype(np.int64)
            ok = view_s.valid[flat_s]
            idx, flat_s = idx[ok], flat_s[ok]
            X_s = view_s.X[flat_s]
            uv_back, z_back = cam_r.project(X_s)
            err = np.linalg.norm(uv_back - uv_ref[idx], axis=1)
            d_idx = d_ref[idx]
            rel = np.abs(z_back - d_idx) / d_idx
            good = (err < max_reproj_error) & (rel < max_rel_depth_diff)
            if max_normal_error is not None:   # the angle between the two pixels' world normals
                cos = np.sum(view_r.normal[flat_r[idx]] * view_s.normal[flat_s], axis=1)
                good &= cos >= np.cos(np.radians(max_normal_error))
            idx = idx[good]
            count[idx] += 1
            hits.append((s, idx, flat_s[good], X_s[good]))
        keep = count >= min_views
        k = count[keep]
        # sums over the kept points only, the reference first, then the sources in order
        flat_k = flat_r[keep]
        sum_X = X_ref[keep]
        sum_col = colors_of(view_r, flat_k)
        sum_nrm = view_r.normal[flat_k]
        rank = np.cumsum(keep) - 1  # candidate position -> kept position
        for s, idx, flat_s, X_s in hits:
            kept = keep[idx]
            pos, flat_s = rank[idx[kept]], flat_s[kept]
            sum_X[pos] += X_s[kept]
            sum_col[pos] += colors_of(views[s], flat_s)
            sum_nrm[pos] += views[s].normal[flat_s]
            if dedup:
                used[s][flat_s] = True
        if dedup:
            used[r][flat_k] = True
        out_pts.append((sum_X / k[:, None]).astype(np.float32))
        out_col.append(np.clip(np.round(sum_col / k[:, None]), 0, 255).astype(np.uint8))
        norm = np.linalg.norm(sum_nrm, axis=1, keepdims=True)
        out_nrm.append((sum_nrm / np.where(norm > 0, norm, 1.0)).astype(np.float32))
        out_cnt.append(k)
        out_ref.append(np.full(len(k), r, np.int32))
        per_view.append({"candidates": int(view_r.valid.sum()),
                         "already_fused": int((view_r.valid & ~cand).sum()),
                         "fused": int(keep.sum())})
        if progress is not None:
            progress(r)

    dropped = None
    if free_space_margin is not None:
        # the free-space check: per view, per point, the 3 x 3 window of the pixel it falls in
        pts = np.concatenate(out_pts).astype(np.float64) if out_pts else np.zeros((0, 3))
        seen_through = np.zeros(len(pts), np.int64)
        for i in range(n):
            H, W = depths[i].shape
            uv, z = cameras[i].project(pts)
            for p in range(len(pts)):
                if not (z[p] > 0 and 0 <= uv[p, 0] < W and 0 <= uv[p, 1] < H):
                    continue
                col, row = int(np.floor(uv[p, 0])), int(np.floor(uv[p, 1]))
                if not valid[i][row, col]:
                    continue
                window = [depths[i][rr, cc] for rr in range(row - 1, row + 2) for cc in range(col - 1, col + 2)
                          if 0 <= rr < H and 0 <= cc < W and valid[i][rr, cc]]
                seen_through[p] += z[p] < (1 - free_space_margin) * float(min(window))
        keep = seen_through < free_space_views
        dropped = int(np.count_nonzero(~keep))
        pieces = np.cumsum([0] + [len(c) for c in out_cnt])
        for lst in (out_pts, out_col, out_nrm, out_cnt, out_ref):
            lst[:] = [a[keep[pieces[j]:pieces[j + 1]]] for j, a in enumerate(lst)]

    num_views = np.concatenate(out_cnt) if out_cnt else np.zeros(0, np.int32)
    ks, cnt = np.unique(num_views, return_counts=True)
    stats = {
        "num_points": int(num_views.size),
        "views_histogram": {int(a): int(b) for a, b in zip(ks, cnt)},
        "per_view": per_view,
        "free_space_dropped": dropped,
    }
    if n == 0:
        z = np.zeros((0, 3), np.float32)
        return FusionResult(z, np.zeros((0, 3), np.uint8), z.copy(), num_views, stats)
    return FusionResult(np.concatenate(out_pts), np.concatenate(out_col), np.concatenate(out_nrm),
                        num_views.astype(np.int32), stats, np.concatenate(out_ref))
