"""Aligning estimated cameras to GT cameras, and the pose errors after the alignment.

Estimated and GT cameras are matched by name (:func:`match_names`: exact, else by file name,
else by stem, when unique).  The estimated centres are aligned to the GT centres with a robust
similarity (:func:`robust_sim3`: RANSAC over 3-point samples, refit on the inliers), mapping
estimate to GT, ``X_gt = s R X_est + t``.  :func:`eval_poses` reports per camera the rotation
error (degrees) between the GT rotation and the estimated one expressed in the GT frame
(``R_est R^T``), and the centre error ``|s R C_est + t - C_gt|`` in GT units and relative to the
*scene size*, defined as the median distance of all GT centres to their centroid (for a ring of
cameras: its radius).  Also, free of the alignment, the relative rotation error of every camera
pair (``R_i R_j^T`` against GT's): where the centres constrain the alignment's rotation poorly
(a short arc of cameras), it separates pose errors from alignment errors.

The depth metrics take the alignment as an ``eval_poses`` report, a ``(s, R, t)`` tuple or a
scale alone (:func:`sim3_scale`, :func:`sim3_full`); the cloud's entry point applies it to the
cloud (:func:`apply_sim3`).
"""
from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np

from ..utils import CiderError, match_by_name


# --- similarity transforms --------------------------------------------------------------------------

def umeyama_sim3(src, dst, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama, PAMI 1991) of (N, 3) point sets."""
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if len(src) != len(dst):
        raise ValueError("src and dst must have the same number of points")
    if len(src) < 3:
        raise ValueError("a similarity needs at least 3 point pairs")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    sigma = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(sigma)
    E = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        E[2, 2] = -1
    R = U @ E @ Vt
    var_s = np.mean(np.sum(xs * xs, axis=1))
    s = float(np.trace(np.diag(S) @ E) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def apply_sim3(sim3, X) -> np.ndarray:
    """``s R X + t`` of points X (N, 3), with ``sim3 = (s, R, t, ...)``."""
    s, R, t = sim3[:3]
    return s * np.asarray(X, dtype=np.float64) @ np.asarray(R).T + np.asarray(t)


def _residuals(s, R, t, src, dst):
    return np.linalg.norm(s * src @ R.T + t - dst, axis=1)


def robust_sim3(src, dst, thresh: float | None = None, iters: int = 2000, seed: int = 0):
    """Robust similarity ``dst ~ s R src + t``: ``(s, R, t, inliers (N,) bool)``.

    RANSAC over 3-point samples (all of them when there are at most ``iters``; otherwise
    ``iters`` random ones from a generator seeded with ``seed``, so the result is
    deterministic), then least-squares refits on the inliers until they stop changing.  With
    ``thresh`` (in ``dst`` units) a sample scores its inlier count (ties: smaller residual sum);
    without, its median residual (LMedS) and the inlier threshold is
    ``2.5 * 1.4826 * (1 + 5 / (N - 3)) * median`` (Rousseeuw's robust scale), at least
    ``1e-9`` of the size of ``dst``.  Near-collinear samples are skipped.
    """
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    n = len(src)
    if n != len(dst):
        raise ValueError("src and dst must have the same number of points")
    if n < 3:
        raise ValueError("a similarity needs at least 3 point pairs")
    size = float(np.median(np.linalg.norm(dst - dst.mean(0), axis=1))) or 1.0
    total = math.comb(n, 3)
    if total <= iters:
        samples = np.array(list(itertools.combinations(range(n), 3)))
    else:
        rng = np.random.default_rng(seed)
        samples = np.array([rng.choice(n, 3, replace=False) for _ in range(iters)])
    best, best_score = None, None
    for idx in samples:
        a, b, c = src[idx]
        area = np.linalg.norm(np.cross(b - a, c - a))
        span = max(np.linalg.norm(b - a), np.linalg.norm(c - a), np.linalg.norm(c - b))
        if span <= 0 or area < 1e-6 * span * span:
            continue
        s, R, t = umeyama_sim3(src[idx], dst[idx])
        if not (np.isfinite(s) and s > 0):
            continue
        r = _residuals(s, R, t, src, dst)
        if thresh is not None:
            inl = r < thresh
            score = (-int(inl.sum()), float(np.sum(np.minimum(r, thresh))))
        else:
            score = (float(np.median(r)),)
        if best_score is None or score < best_score:
            best, best_score = (s, R, t), score
    if best is None:
        raise ValueError("all point samples are degenerate (collinear points)")

    def threshold(model):
        if thresh is not None:
            return thresh
        r = _residuals(*model, src, dst)
        scale = 1.4826 * (1 + 5 / max(n - 3, 1)) * float(np.median(r))
        return max(2.5 * scale, 1e-9 * size)

    model = best
    th = threshold(model)
    inliers = _residuals(*model, src, dst) < th
    for _ in range(10):
        if inliers.sum() < 3:
            break
        model = umeyama_sim3(src[inliers], dst[inliers])
        new = _residuals(*model, src, dst) < th
        if np.array_equal(new, inliers):
            break
        inliers = new
    s, R, t = model
    return float(s), R, t, inliers


def angle_between_rotations(Ra, Rb) -> float:
    """Angle (degrees) of the rotation ``Ra Rb^T``."""
    c = (np.trace(np.asarray(Ra) @ np.asarray(Rb).T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def sim3_scale(sim3) -> float:
    """The scale of a similarity (a report's ``sim3``, a tuple or a number); 1 for None."""
    if sim3 is None:
        return 1.0
    if isinstance(sim3, dict):
        sim3 = sim3.get("sim3", sim3)
        return float(sim3["scale"])
    if np.isscalar(sim3):
        return float(sim3)
    return float(sim3[0])


def sim3_full(sim3):
    """``(s, R, t)`` of a full similarity (a report's ``sim3`` or a tuple), else None."""
    if isinstance(sim3, dict):
        sim3 = sim3.get("sim3", sim3)
        if "R" in sim3 and "t" in sim3:
            return float(sim3["scale"]), np.asarray(sim3["R"], float), np.asarray(sim3["t"], float)
        return None
    if isinstance(sim3, (tuple, list)) and len(sim3) >= 3:
        return float(sim3[0]), np.asarray(sim3[1], float), np.asarray(sim3[2], float)
    return None


def is_identity_sim3(report: dict, tol: float = 1e-6) -> bool:
    """Whether an :func:`eval_poses` report's alignment is the identity (the cameras are GT's)."""
    s3 = report["sim3"]
    return (abs(s3["scale"] - 1) < tol and np.allclose(s3["R"], np.eye(3), atol=tol)
            and report["center_error_rel"] is not None and report["center_error_rel"]["max"] < tol)


# --- poses ---------------------------------------------------------------------------------------------

def match_names(names, gt_names) -> dict[str, str]:
    """``{name: gt_name}``: equal names, else equal file names, else equal stems (when unique)."""
    def name(s):
        return Path(s).name

    def stem(s):
        return Path(s).stem
    return match_by_name(names, gt_names, [(name, name), (stem, stem)])


def summary(values) -> dict:
    """``median``, ``mean`` and ``max`` of ``values`` (None each when empty)."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {"median": None, "mean": None, "max": None}
    return {"median": float(np.median(v)), "mean": float(np.mean(v)), "max": float(np.max(v))}


def eval_poses(cameras: dict, gt: dict, thresh: float | None = None) -> dict:
    """Pose errors of ``cameras`` against ``gt`` (both ``{name: Camera}``); see the module docstring.

    ``thresh``: inlier threshold of the alignment in GT units (default: automatic, LMedS).
    """
    pairs = match_names(cameras.keys(), gt.keys())
    if len(pairs) < 3:
        raise CiderError(f"only {len(pairs)} of the {len(cameras)} cameras match GT camera names "
                         f"(need 3 to align; GT names look like {', '.join(list(gt)[:3])})")
    names = sorted(pairs)
    C_est = np.array([cameras[n].center for n in names])
    C_gt = np.array([gt[pairs[n]].center for n in names])
    s, R, t, inl = robust_sim3(C_est, C_gt, thresh)
    all_gt = np.array([c.center for c in gt.values()])
    scene = float(np.median(np.linalg.norm(all_gt - all_gt.mean(0), axis=1)))
    per = {}
    rot, cen = [], []
    for k, n in enumerate(names):
        g = gt[pairs[n]]
        r_err = angle_between_rotations(cameras[n].R @ R.T, g.R)
        c_err = float(np.linalg.norm(s * R @ C_est[k] + t - C_gt[k]))
        per[n] = {"gt_name": pairs[n], "rotation_error_deg": r_err, "center_error": c_err,
                  "center_error_rel": c_err / scene if scene > 0 else None, "inlier": bool(inl[k])}
        rot.append(r_err)
        cen.append(c_err)
    # alignment-free: the rotation between every two cameras, estimated against GT
    rel = [angle_between_rotations(cameras[a].R @ cameras[b].R.T, gt[pairs[a]].R @ gt[pairs[b]].R.T)
           for i, a in enumerate(names) for b in names[i + 1:]]
    matched_gt = set(pairs.values())
    return {
        "relative_rotation_error_deg": summary(rel),
        "registered": len(names),
        "total": len(gt),
        "missing": sorted(g for g in gt if g not in matched_gt),
        "unmatched": sorted(n for n in cameras if n not in pairs),
        "scene_size": scene,
        "rotation_error_deg": summary(rot),
        "center_error": summary(cen),
        "center_error_rel": summary(np.asarray(cen) / scene) if scene > 0 else None,
        "per_camera": per,
        "sim3": {"scale": s, "R": R.tolist(), "t": t.tolist(), "inliers": int(inl.sum())},
    }

