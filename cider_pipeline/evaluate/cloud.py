"""Point clouds against a reference cloud: accuracy, completeness, F-score, visual-hull precision.

:func:`eval_cloud`: accuracy distances (each predicted point to its nearest reference point) and
completeness distances (each reference point to the nearest predicted point), via open3d;
precision, recall and F-score at ``threshold`` (Tanks and Temples); mean and median accuracy
and completeness and their mean, ``overall`` (DTU; with ``max_dist`` the means, like DTU's
script, ignore distances above it).  With ``masks_and_cams`` (DTU-like object masks) the
visual-hull precision (:func:`hull_counts`): ``hull_precision`` is the share of predicted points
that project into at least one image and lie inside the object mask in *every* view whose image
they project into (in front of the camera, nearest pixel); ``hull_precision_majority`` the share
inside the mask in more than half of those views.  Points seen by no view count as outside.
``hull_precision_tol`` is ``hull_precision`` against masks dilated by ``hull_tolerance_px``
(default :data:`HULL_TOLERANCE_PX`, in the masks' own pixels): object masks are accurate to a
pixel or two, and on dtu_scan37 even the SfM points triangulated with the GT cameras on the
object pass the strict test only at 96.0 % (99.1 % with 2 px; docs/BENCHMARKS.md).
``silhouette_consistency`` leaves out what lies beyond the object (a DTU table is real geometry
outside the masks): among the points inside the mask of their nearest view (of those they
project into, the one whose centre is nearest; their share is ``silhouette_points``), the share
inside the masks of at least :data:`SILHOUETTE_SHARE` of the views they project into.
"""
from __future__ import annotations

import cv2
import numpy as np

HULL_TOLERANCE_PX = 2  # mask pixels: the tolerant visual-hull test (hull_precision_tol)
SILHOUETTE_SHARE = 0.9  # silhouette_consistency: inside the masks of at least this share of the views


def _nn_distances(query: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Distance of each query point to its nearest target point (open3d)."""
    # imported here: importing open3d takes seconds (see io/ply.py), which `cider eval poses`
    # and `cider eval depth` need not pay
    import open3d as o3d

    if len(query) == 0:
        return np.zeros(0)
    if len(target) == 0:
        return np.full(len(query), np.inf)
    a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(query, dtype=np.float64)))
    b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(target, dtype=np.float64)))
    return np.asarray(a.compute_point_cloud_distance(b), dtype=np.float64)


def _mean_below(d, max_dist):
    if max_dist is not None:
        d = d[d <= max_dist]
    return float(np.mean(d)) if d.size else None


def hull_counts(points, masks_and_cams, tolerance_px: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Per point: the number of views whose image it projects into, and of those, inside the mask.

    ``masks_and_cams``: iterable of ``(Camera, mask HxW bool)`` (or a dict of them); a camera
    of another size than its mask is rescaled to the mask.  ``tolerance_px``: dilate each mask
    by a disc of this radius (mask pixels) first.
    """
    n_img, (n_mask,), _ = _hull_counts(points, masks_and_cams, (tolerance_px,))
    return n_img, n_mask


def _hull_counts(points, masks_and_cams, tolerances) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """:func:`hull_counts` for several tolerances at once (each point projected once per view),
    and per point whether it is inside the (undilated) mask of its nearest view: of the views
    whose image it projects into, the one whose centre is nearest."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    items = masks_and_cams.values() if isinstance(masks_and_cams, dict) else masks_and_cams
    n_img = np.zeros(len(P), np.int64)
    n_mask = [np.zeros(len(P), np.int64) for _ in tolerances]
    nearest = np.full(len(P), np.inf)
    near_in = np.zeros(len(P), bool)
    for cam, mask in items:
        mask = np.asarray(mask, bool)
        H, W = mask.shape
        if (cam.width, cam.height) != (W, H):
            cam = cam.resized_to(W, H)
        uv, z = cam.project(P)
        with np.errstate(invalid="ignore"):
            col = np.floor(uv[:, 0])
            row = np.floor(uv[:, 1])
        inside = (z > 0) & np.isfinite(col) & np.isfinite(row) & (col >= 0) & (row >= 0) & (col < W) & (row < H)
        n_img += inside
        where = np.nonzero(inside)[0]
        ci = col[inside].astype(np.int64)
        ri = row[inside].astype(np.int64)
        for tol, count in zip(tolerances, n_mask):
            m = mask
            if tol > 0:
                disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * tol + 1, 2 * tol + 1))
                m = cv2.dilate(mask.astype(np.uint8), disc).astype(bool)
            count[where] += m[ri, ci]
        dist = np.linalg.norm(P[where] - cam.center, axis=1)
        closer = dist < nearest[where]
        nearest[where[closer]] = dist[closer]
        near_in[where[closer]] = mask[ri[closer], ci[closer]]
    return n_img, n_mask, near_in


def eval_cloud(points, reference_points, threshold: float, masks_and_cams=None,
               max_dist: float | None = None, hull_tolerance_px: int = HULL_TOLERANCE_PX) -> dict:
    """Accuracy, completeness, F-score (and visual-hull precision) of a cloud; see the module docstring."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    Q = np.asarray(reference_points, dtype=np.float64).reshape(-1, 3)
    if threshold <= 0:
        raise ValueError("threshold must be positive")
    acc = _nn_distances(P, Q)
    comp = _nn_distances(Q, P)
    precision = float(np.mean(acc < threshold)) if len(P) else 0.0
    recall = float(np.mean(comp < threshold)) if len(Q) else 0.0
    f = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    ma, mc = _mean_below(acc, max_dist), _mean_below(comp, max_dist)
    out = {
        "points": int(len(P)), "reference_points": int(len(Q)), "threshold": float(threshold),
        "precision": precision, "recall": recall, "fscore": float(f),
        "mean_accuracy": ma, "median_accuracy": float(np.median(acc)) if len(P) and len(Q) else None,
        "mean_completeness": mc, "median_completeness": float(np.median(comp)) if len(P) and len(Q) else None,
        "overall": (ma + mc) / 2 if ma is not None and mc is not None else None,
        "max_dist": max_dist,
    }
    if masks_and_cams is not None:
        n_img, (n_mask, n_mask_t), near_in = _hull_counts(P, masks_and_cams, (0, hull_tolerance_px))
        seen = n_img > 0
        out["hull_seen"] = float(np.mean(seen)) if len(P) else None
        out["hull_precision"] = float(np.mean(seen & (n_mask == n_img))) if len(P) else None
        out["hull_precision_majority"] = float(np.mean(seen & (2 * n_mask > n_img))) if len(P) else None
        out["hull_tolerance_px"] = int(hull_tolerance_px)
        out["hull_precision_tol"] = float(np.mean(seen & (n_mask_t == n_img))) if len(P) else None
        on_object = seen & near_in
        out["silhouette_points"] = float(np.mean(on_object)) if len(P) else None
        out["silhouette_consistency"] = (float(np.mean(n_mask[on_object] >= SILHOUETTE_SHARE * n_img[on_object]))
                                         if on_object.any() else None)
    return out

