"""Depth maps against GT depth: the sparse reference's observations, or a dense GT map.

:func:`eval_depth` samples each workspace depth map at the pixels of a
:class:`~cider_pipeline.evaluate.reference.SparseReference` (scaled from the reference image size
to the workspace image and then through the depth map's own camera, whose principal point
may be moved (the network's maps); nearest pixel: column ``floor(u)``, row ``floor(v)`` of the
depth map's coordinates) and compares with the reference depth.  The report (per view and
over all observations pooled): ``count`` (observations that fall on the depth map), ``no_depth``
(share with depth <= 0, or confidence below ``min_confidence`` when given),
``median_rel_error`` (over those with depth), ``median_signed_rel_error`` (the median of
``(pred - gt) / gt``: negative when depth is too near), ``within_0.5pct`` / ``within_1pct`` /
``within_2pct`` (share of *all* counted observations, so a missing depth counts as a miss; the
thresholds are :data:`DEPTH_THRESHOLDS`), ``mean_rel_error``.  A workspace from SfM differs from
GT by a similarity: pass ``sim3`` (the ``eval_poses`` report, a ``(s, R, t)`` tuple or just
``s``) and its depths are brought to GT units (a scale alone only multiplies them; a full
similarity also moves the reference points into the workspace's frame, where each view's own
camera projects them).  :func:`eval_depth_dense` makes the same report over all pixels of a
dense GT depth map.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import workspace as ws
from ..geometry import camera_from_mvsnet
from ..io import mvsnet
from ..io.pfm import read_pfm
from ..utils import CiderError
from .align import match_names, sim3_full, sim3_scale
from .reference import SparseReference

DEPTH_THRESHOLDS = (0.005, 0.01, 0.02)


def _depth_report(pred, gt, valid=None) -> dict:
    """Report of predicted against GT depths (1-D arrays); ``valid`` False counts as no depth."""
    pred = np.asarray(pred, dtype=np.float64).ravel()
    gt = np.asarray(gt, dtype=np.float64).ravel()
    has = np.isfinite(pred) & (pred > 0)
    if valid is not None:
        has &= np.asarray(valid, bool).ravel()
    n = int(gt.size)
    out = {"count": n, "no_depth": float(1 - has.mean()) if n else None}
    signed = (pred[has] - gt[has]) / gt[has]
    rel = np.abs(signed)
    out["median_rel_error"] = float(np.median(rel)) if rel.size else None
    out["median_signed_rel_error"] = float(np.median(signed)) if rel.size else None
    out["mean_rel_error"] = float(np.mean(rel)) if rel.size else None
    for th in DEPTH_THRESHOLDS:
        key = f"within_{th * 100:g}pct"
        out[key] = float(np.sum(rel < th) / n) if n else None
    return out


def eval_depth_dense(pred, gt, mask=None, conf=None, min_confidence: float | None = None) -> dict:
    """:func:`eval_depth`'s report over every pixel with GT depth (> 0) and ``mask`` (if given)."""
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"depth shapes differ: {pred.shape} vs {gt.shape}")
    sel = np.isfinite(gt) & (gt > 0)
    if mask is not None:
        sel &= np.asarray(mask, bool)
    valid = None
    if min_confidence is not None and conf is not None:
        valid = np.asarray(conf)[sel] >= min_confidence
    return _depth_report(pred[sel], gt[sel], valid)



def eval_depth(workspace_dir, reference: SparseReference, sim3=None,
               min_confidence: float | None = None) -> dict:
    """Depth maps of a workspace against a :class:`SparseReference` (see the module docstring).

    Views are matched to the reference by name (:func:`~cider_pipeline.evaluate.align.match_names`);
    views without a depth map are listed under ``missing``, views not in the reference under
    ``unmatched``.  ``min_confidence``: depths whose confidence is below it count as no depth.
    """
    root = Path(workspace_dir)
    views = ws.load_views(root)
    s = sim3_scale(sim3)
    full = sim3_full(sim3)
    pairs = match_names([v.name for v in views], reference.names)
    per, pooled_pred, pooled_gt, pooled_ok = {}, [], [], []
    missing, unmatched = [], []
    for v in views:
        rname = pairs.get(v.name)
        if rname is None:
            unmatched.append(v.name)
            continue
        p = ws.depth_paths(root, v.index)
        if not (p["depth"].exists() and p["cam"].exists()):
            missing.append(v.name)
            continue
        depth = read_pfm(p["depth"])
        E, K, _ = mvsnet.read_cam(p["cam"])
        dcam = camera_from_mvsnet(E, K, depth.shape[1], depth.shape[0])
        conf = read_pfm(p["conf"]) if (min_confidence is not None and p["conf"].exists()) else None
        o = reference.obs[rname]
        if full is not None:  # an SfM workspace: the view's own camera sees the GT points
            sc, Rs, ts = full
            X = (reference.points[o[:, 3].astype(np.int64)] - ts) @ Rs / sc  # GT -> workspace frame
            uv, z = dcam.project(X)
            col = np.floor(uv[:, 0]).astype(np.int64)
            row = np.floor(uv[:, 1]).astype(np.int64)
            gt_all = z * sc
            inside = (z > 0) & (col >= 0) & (row >= 0) & (col < depth.shape[1]) & (row < depth.shape[0])
        else:  # a GT-camera workspace: the reference pixels, through the depth map's own camera
            rw, rh = reference.sizes[rname]
            vc = v.camera
            u = o[:, 0] * (vc.width / rw)  # pixels of the workspace image
            w = o[:, 1] * (vc.height / rh)
            # the depth map's K may move the principal point (the network's output pixel k looks
            # through image coordinate 4k + 0.5, not 4k + 2): map through it, not by a scale
            col = np.floor(dcam.K[0, 0] * (u - vc.K[0, 2]) / vc.K[0, 0] + dcam.K[0, 2]).astype(np.int64)
            row = np.floor(dcam.K[1, 1] * (w - vc.K[1, 2]) / vc.K[1, 1] + dcam.K[1, 2]).astype(np.int64)
            gt_all = o[:, 2]
            inside = (col >= 0) & (row >= 0) & (col < depth.shape[1]) & (row < depth.shape[0])
        pred = depth[row[inside], col[inside]].astype(np.float64) * s
        ok = np.ones(pred.shape, bool)
        if conf is not None:
            ok = conf[row[inside], col[inside]] >= min_confidence
        gtd = gt_all[inside]
        rep = _depth_report(pred, gtd, ok)
        rep["outside"] = int((~inside).sum())
        per[v.name] = rep
        pooled_pred.append(pred)
        pooled_gt.append(gtd)
        pooled_ok.append(ok)
    if not per:
        raise CiderError(f"{root}: no depth map of a view in the reference "
                         f"(reference views look like {', '.join(reference.names[:3])})")
    overall = _depth_report(np.concatenate(pooled_pred), np.concatenate(pooled_gt), np.concatenate(pooled_ok))
    return {"overall": overall, "per_view": per, "views": len(per), "missing": missing,
            "unmatched": unmatched, "scale": s, "min_confidence": min_confidence}

