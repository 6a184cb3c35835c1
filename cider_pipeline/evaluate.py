"""Measuring a reconstruction against ground truth: poses, depth maps, point clouds.

A library (the CLI is elsewhere); every report is a plain, JSON-ready dict.

Poses (:func:`eval_poses`)
    Estimated and GT cameras are matched by name (exact, else by file name, else by stem, when
    unique).  The estimated centres are aligned to the GT centres with a robust similarity
    (:func:`robust_sim3`: RANSAC over 3-point samples, refit on the inliers), mapping estimate to
    GT, ``X_gt = s R X_est + t``.  Per camera: the rotation error (degrees) between the GT
    rotation and the estimated one expressed in the GT frame (``R_est R^T``), and the centre
    error ``|s R C_est + t - C_gt|`` in GT units and relative to the *scene size*, defined as
    the median distance of all GT centres to their centroid (for a ring of cameras: its radius).
    Also, free of the alignment, the relative rotation error of every camera pair
    (``R_i R_j^T`` against GT's): where the centres constrain the alignment's rotation poorly
    (a short arc of cameras), it separates pose errors from alignment errors.

Depth maps (:func:`build_sparse_reference`, :func:`eval_depth`)
    No benchmark here has GT depth maps, so a sparse reference is made from the GT cameras:
    OpenCV SIFT keypoints (contrast threshold 0.02, at most ``max_features``, of OpenCV size at
    most ``max_keypoint_size`` px: large blobs are poorly localised, and a blob the size of the
    object's silhouette sits at its centre in every view, which triangulates consistently
    *inside* the object; ``u = x + SIFT_OFFSET``, see :data:`SIFT_OFFSET`; descriptors of one
    location are one track node); mutual nearest-neighbour matches passing Lowe's ratio test
    in both directions, kept when they agree with the GT epipolar geometry (symmetric
    epipolar distance < ``epipolar_px``), between each view and its ``neighbours`` views of
    the closest optical axis, if less than ``max_pair_angle`` degrees apart
    (:func:`select_pairs`); tracks by union-find (a track with two keypoints in one view is
    dropped); each track triangulated with the GT cameras held fixed (linear DLT in
    normalised coordinates, then Gauss-Newton on the pixel reprojection error); while a
    track's worst observation is off by ``max_reproj_px`` or more it is removed and the track
    re-solved.  Kept: tracks of at least ``min_track`` views, every observation within
    ``max_reproj_px`` and in front of its camera, and a largest triangulation angle of at
    least ``min_angle_deg``.  For every view the reference stores the points it sees as
    ``(u, v, depth)``: the point's projection (within ``max_reproj_px`` of the keypoint) and
    its depth along that view's optical axis.  It takes seconds to minutes (templeSparseRing
    ~4 s, dtu_scan37 ~2 min on 2 busy cores), so it is cached in an ``.npz`` keyed by the
    images, cameras and settings.  On a rendered sphere its depths are within 0.03 % (median)
    and 0.3 % (95th percentile) of the truth, so it resolves the 0.5 % threshold.

    :func:`eval_depth` samples each workspace depth map at the reference pixels (scaled from
    the reference image size to the workspace image and then to the depth map's own camera;
    nearest pixel: column ``floor(u)``, row ``floor(v)``) and compares with the reference
    depth.  The report (per view and over all observations pooled): ``count`` (observations
    that fall on the depth map), ``no_depth`` (share with depth <= 0, or confidence below
    ``min_confidence`` when given), ``median_rel_error`` (over those with depth),
    ``within_0.5pct`` / ``within_1pct`` / ``within_2pct`` (share of *all* counted observations,
    so a missing depth counts as a miss), ``mean_rel_error``.  A workspace from SfM differs
    from GT by a similarity: pass ``sim3`` (the ``eval_poses`` report, a ``(s, R, t)`` tuple or
    just ``s``) and its depths are brought to GT units (a scale alone only multiplies them).
    :func:`eval_depth_dense` makes the same report over all pixels of a dense GT depth map.

Point clouds (:func:`eval_cloud`)
    Accuracy distances (each predicted point to its nearest reference point) and completeness
    distances (each reference point to the nearest predicted point), via open3d; precision,
    recall and F-score at ``threshold`` (Tanks and Temples); mean and median accuracy and
    completeness and their mean, ``overall`` (DTU; with ``max_dist`` the means, like DTU's
    script, ignore distances above it).  With ``masks_and_cams`` (DTU-like object masks) the
    visual-hull precision: ``hull_precision`` is the share of predicted points that project
    into at least one image and lie inside the object mask in *every* view whose image they
    project into (in front of the camera, nearest pixel); ``hull_precision_majority`` the share
    inside the mask in more than half of those views.  Points seen by no view count as outside.
    ``hull_precision_tol`` is ``hull_precision`` against masks dilated by ``hull_tolerance_px``
    (default :data:`HULL_TOLERANCE_PX`, in the masks' own pixels): object masks are accurate to a
    pixel or two, and on dtu_scan37 even the SfM points triangulated with the GT cameras on the
    object pass the strict test only at 96.0 % (99.1 % with 2 px; docs/BENCHMARKS.md).
"""
from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .geometry import Camera
from .utils import CiderError, file_fingerprint, settings_hash

logger = logging.getLogger("cider")

DEPTH_THRESHOLDS = (0.005, 0.01, 0.02)

#: OpenCV's keypoint coordinates put the centre of the top-left pixel at 0, and its SIFT is
#: biased by +0.25 px (the first octave is upsampled with INTER_LINEAR and sampled back by
#: halving coordinates, opencv/opencv#23123); so cider's ``u = x + 0.5 - 0.25``.  Measured on
#: a rendered sphere (tests/test_evaluate.py): offsets 0, 0.25, 0.5 give a median radial error
#: of the triangulated points of 0.14 %, 0.09 %, 0.15 % and the smallest reprojection error at 0.25.
SIFT_OFFSET = 0.25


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


# --- poses ---------------------------------------------------------------------------------------------

def match_names(names, gt_names) -> dict[str, str]:
    """``{name: gt_name}``: equal names, else equal file names, else equal stems (when unique)."""
    from .utils import match_by_name

    def name(s):
        return Path(s).name

    def stem(s):
        return Path(s).stem
    return match_by_name(names, gt_names, [(name, name), (stem, stem)])


def _summary(values) -> dict:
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
        "relative_rotation_error_deg": _summary(rel),
        "registered": len(names),
        "total": len(gt),
        "missing": sorted(g for g in gt if g not in matched_gt),
        "unmatched": sorted(n for n in cameras if n not in pairs),
        "scene_size": scene,
        "rotation_error_deg": _summary(rot),
        "center_error": _summary(cen),
        "center_error_rel": _summary(np.asarray(cen) / scene) if scene > 0 else None,
        "per_camera": per,
        "sim3": {"scale": s, "R": R.tolist(), "t": t.tolist(), "inliers": int(inl.sum())},
    }


# --- the sparse depth reference ---------------------------------------------------------------------

@dataclass
class SparseReference:
    """Triangulated GT points and, per view, where it sees them.

    ``obs[name]`` is (M, 4): ``u, v`` (pixels of the reference image, cider's convention),
    ``depth`` in that view and the point's index into ``points``; ``keypoints[name]`` (M, 2) the
    SIFT keypoints they were triangulated from (``u, v`` is the point's projection, within
    ``max_reproj_px`` of the keypoint); ``sizes[name]`` the image's ``(width, height)``.
    """

    names: list[str]
    sizes: dict[str, tuple[int, int]]
    points: np.ndarray
    obs: dict[str, np.ndarray]
    stats: dict = field(default_factory=dict)
    keypoints: dict[str, np.ndarray] | None = None

    def save(self, path) -> None:
        from .utils import atomic_path

        arrays = {"names": np.array(self.names), "points": self.points,
                  "sizes": np.array([self.sizes[n] for n in self.names], dtype=np.int64).reshape(-1, 2),
                  "stats": np.array(_json(self.stats))}
        for i, n in enumerate(self.names):
            arrays[f"obs_{i}"] = self.obs[n]
            if self.keypoints is not None:
                arrays[f"kp_{i}"] = self.keypoints[n]
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez_compressed(tmp, **arrays)

    @classmethod
    def load(cls, path) -> "SparseReference":
        import json

        path = Path(path)
        try:
            d = np.load(path, allow_pickle=False)
            names = [str(s) for s in d["names"]]
            sizes = {n: (int(w), int(h)) for n, (w, h) in zip(names, d["sizes"])}
            obs = {n: np.asarray(d[f"obs_{i}"], dtype=np.float64).reshape(-1, 4) for i, n in enumerate(names)}
            stats = json.loads(str(d["stats"]))
            kps = ({n: np.asarray(d[f"kp_{i}"], dtype=np.float64).reshape(-1, 2) for i, n in enumerate(names)}
                   if all(f"kp_{i}" in d.files for i in range(len(names))) else None)
            return cls(names, sizes, np.asarray(d["points"], dtype=np.float64).reshape(-1, 3), obs, stats, kps)
        except (OSError, ValueError, KeyError) as e:
            raise CiderError(f"{path}: not a sparse reference file ({e})") from None


def _json(obj) -> str:
    import json

    return json.dumps(obj, sort_keys=True, default=str)


def _sift(path: Path, max_features: int, max_size: float):
    """``(uv (U, 2), descriptors (M, 128), loc (M,))``: SIFT keypoint locations in cider's pixel
    convention (see :data:`SIFT_OFFSET`), and each descriptor's location (OpenCV gives one
    keypoint per dominant orientation: several descriptors can share a location)."""
    from .io.images import read_image

    grey = cv2.cvtColor(read_image(path), cv2.COLOR_RGB2GRAY)
    sift = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=0.02)
    kps, desc = sift.detectAndCompute(grey, None)
    if desc is None or not kps:
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32), np.zeros(0, np.int64)
    keep = np.array([k.size <= max_size for k in kps])
    pts = np.array([k.pt for k in kps], dtype=np.float64)[keep] + SIFT_OFFSET
    desc = desc[keep].astype(np.float32)
    uv, loc = np.unique(np.round(pts, 4), axis=0, return_inverse=True)
    return uv, desc, loc.reshape(-1)


def _mutual_ratio_matches(d1, d2, ratio: float) -> np.ndarray:
    """(M, 2) index pairs: mutual nearest neighbours that pass the ratio test both ways."""
    if len(d1) < 2 or len(d2) < 2:
        return np.zeros((0, 2), np.int64)
    bf = cv2.BFMatcher(cv2.NORM_L2)

    def best(a, b):
        m = bf.knnMatch(a, b, k=2)
        idx = np.full(len(a), -1, np.int64)
        for i, mm in enumerate(m):
            if len(mm) == 2 and mm[0].distance < ratio * mm[1].distance:
                idx[i] = mm[0].trainIdx
        return idx

    f, b = best(d1, d2), best(d2, d1)
    i = np.nonzero(f >= 0)[0]
    i = i[b[f[i]] == i]
    return np.stack([i, f[i]], axis=1)


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def fundamental_from_cameras(c1: Camera, c2: Camera) -> np.ndarray:
    """F with ``x2^T F x1 = 0`` for pixels (cider convention) of ``c1`` and ``c2``."""
    R = c2.R @ c1.R.T
    t = c2.t - R @ c1.t
    return np.linalg.inv(c2.K).T @ _skew(t) @ R @ np.linalg.inv(c1.K)


def _epipolar_distance(F, x1, x2) -> np.ndarray:
    h1 = np.hstack([x1, np.ones((len(x1), 1))])
    h2 = np.hstack([x2, np.ones((len(x2), 1))])
    l2 = h1 @ F.T   # lines in image 2
    l1 = h2 @ F     # lines in image 1
    num = np.abs(np.sum(h2 * l2, axis=1))
    d2 = num / np.maximum(np.hypot(l2[:, 0], l2[:, 1]), 1e-12)
    d1 = num / np.maximum(np.hypot(l1[:, 0], l1[:, 1]), 1e-12)
    return np.maximum(d1, d2)


class _UnionFind:
    def __init__(self, n):
        self.p = np.arange(n)

    def find(self, a):
        p = self.p
        root = a
        while p[root] != root:
            root = p[root]
        while p[a] != root:
            p[a], a = root, p[a]
        return root

    def union(self, a, b):
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.p[max(ra, rb)] = min(ra, rb)


def _triangulate(P_norm, Kinv_uv, mask):
    """Batched DLT: P_norm (T, L, 3, 4), normalised image points (T, L, 2), mask (T, L) -> (T, 3)."""
    x, y = Kinv_uv[..., 0:1], Kinv_uv[..., 1:2]
    r1 = x * P_norm[:, :, 2] - P_norm[:, :, 0]
    r2 = y * P_norm[:, :, 2] - P_norm[:, :, 1]
    A = np.concatenate([r1, r2], axis=1) * np.concatenate([mask, mask], axis=1)[..., None]
    _, _, Vt = np.linalg.svd(A)
    Xh = Vt[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return Xh[:, :3] / Xh[:, 3:4]


def _project(Ps, X):
    """Ps (T, L, 3, 4), X (T, 3) -> (uv (T, L, 2), z (T, L))."""
    Xh = np.concatenate([X, np.ones((len(X), 1))], axis=1)
    p = np.einsum("tlij,tj->tli", Ps, Xh)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = p[..., :2] / p[..., 2:3]
    return uv, p[..., 2]


def _refine(Ps, uv, mask, X, iters: int = 5):
    """Gauss-Newton on the pixel reprojection error of each track, cameras fixed."""
    for _ in range(iters):
        Xh = np.concatenate([X, np.ones((len(X), 1))], axis=1)
        p = np.einsum("tlij,tj->tli", Ps, Xh)            # (T, L, 3)
        z = np.where(np.abs(p[..., 2]) > 1e-12, p[..., 2], 1e-12)
        r = (p[..., :2] / z[..., None] - uv) * mask[..., None]   # (T, L, 2)
        M = Ps[..., :3]                                        # (T, L, 3, 3)
        J = (M[..., :2, :] - (p[..., :2, None] / z[..., None, None]) * M[..., 2:3, :]) / z[..., None, None]
        J = J * mask[..., None, None]
        H = np.einsum("tlai,tlaj->tij", J, J) + 1e-9 * np.eye(3)
        g = np.einsum("tlai,tla->ti", J, r)
        dX = np.linalg.solve(H, -g[..., None])[..., 0]
        X = X + np.where(np.isfinite(dX), dX, 0)
    return X


def select_pairs(cams: list[Camera], max_angle: float, neighbours: int | None) -> list[tuple[int, int]]:
    """View pairs to match: each view with its ``neighbours`` views of the most similar optical
    axis (all when None), if less than ``max_angle`` degrees apart; sorted, no repeats."""
    V = np.array([c.viewing_direction for c in cams])
    ang = np.degrees(np.arccos(np.clip(V @ V.T, -1, 1)))
    pairs = set()
    for i in range(len(cams)):
        order = [j for j in np.argsort(ang[i], kind="stable") if j != i and ang[i, j] <= max_angle]
        for j in order[:neighbours] if neighbours is not None else order:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def _reference_key(image_paths: dict, gt: dict, settings: dict) -> str:
    parts = dict(settings)
    for n in sorted(image_paths):
        parts[f"img:{n}"] = file_fingerprint(image_paths[n])
        c = gt[n]
        parts[f"cam:{n}"] = np.round(np.concatenate([c.K.ravel(), c.R.ravel(), c.t]), 10).tolist()
    return settings_hash(parts)


def build_sparse_reference(image_paths: dict, gt: dict, cache=None, *, max_features: int = 8000,
                           ratio: float = 0.8, epipolar_px: float = 2.0, max_pair_angle: float = 60.0,
                           min_track: int = 3, max_reproj_px: float = 1.0,
                           min_angle_deg: float = 2.0, max_keypoint_size: float = 32.0,
                           neighbours: int | None = 10, progress: bool = False) -> SparseReference:
    """Sparse GT depth reference from images ``{name: path}`` and GT cameras ``{name: Camera}``.

    See the module docstring.  ``cache``: an ``.npz`` path, loaded when it was made from the
    same images, cameras and settings, else (re)built and written.
    """
    from tqdm import tqdm

    names = sorted(n for n in image_paths if n in gt)
    missing = sorted(set(image_paths) - set(gt))
    if missing:
        raise CiderError(f"no GT camera for image(s) {', '.join(missing[:5])}")
    if len(names) < 2:
        raise CiderError("a sparse reference needs at least 2 images with GT cameras")
    image_paths = {n: Path(image_paths[n]) for n in names}
    settings = {"max_features": max_features, "ratio": ratio, "epipolar_px": epipolar_px,
                "max_pair_angle": max_pair_angle, "min_track": min_track,
                "max_reproj_px": max_reproj_px, "min_angle_deg": min_angle_deg,
                "max_keypoint_size": max_keypoint_size, "neighbours": neighbours,
                "sift_offset": SIFT_OFFSET, "version": 2}
    key = _reference_key(image_paths, {n: gt[n] for n in names}, settings)
    if cache is not None and Path(cache).is_file():
        try:
            ref = SparseReference.load(cache)
            if ref.stats.get("key") == key:
                return ref
        except CiderError:
            pass
    t0 = time.time()
    cams = [gt[n] for n in names]
    feats = []
    for n in tqdm(names, desc="sift", disable=not progress):
        feats.append(_sift(image_paths[n], max_features, max_keypoint_size))
    offsets = np.cumsum([0] + [len(f[0]) for f in feats])
    uf = _UnionFind(int(offsets[-1]))
    pair_list = select_pairs(cams, max_pair_angle, neighbours)
    num_matches = 0
    for i, j in tqdm(pair_list, desc="match", disable=not progress):
        m = _mutual_ratio_matches(feats[i][1], feats[j][1], ratio)
        if not len(m):
            continue
        a, b = feats[i][2][m[:, 0]], feats[j][2][m[:, 1]]   # descriptor -> location
        F = fundamental_from_cameras(cams[i], cams[j])
        ok = _epipolar_distance(F, feats[i][0][a], feats[j][0][b]) < epipolar_px
        for x, y in zip(a[ok], b[ok]):
            uf.union(int(offsets[i] + x), int(offsets[j] + y))
        num_matches += int(ok.sum())

    # tracks: components with >= min_track nodes, one keypoint per view
    roots = np.array([uf.find(k) for k in range(int(offsets[-1]))], dtype=np.int64)
    view_of = np.repeat(np.arange(len(names)), np.diff(offsets))
    kp_of = np.arange(int(offsets[-1])) - offsets[view_of]
    order = np.argsort(roots, kind="stable")
    r_sorted = roots[order]
    starts = np.nonzero(np.r_[True, r_sorted[1:] != r_sorted[:-1]])[0]
    lengths = np.diff(np.r_[starts, len(r_sorted)])
    tracks = []
    for s0, L in zip(starts, lengths):
        if L < min_track:
            continue
        nodes = order[s0:s0 + L]
        views = view_of[nodes]
        if len(np.unique(views)) != L:
            continue  # two keypoints of one view: ambiguous
        tracks.append(nodes)
    T = len(tracks)
    Lmax = max((len(tr) for tr in tracks), default=0)
    # world normalisation for a well-conditioned DLT
    centres = np.array([c.center for c in cams])
    origin = centres.mean(0)
    scale = float(np.median(np.linalg.norm(centres - origin, axis=1))) or 1.0
    Pn_all = []
    for c in cams:  # [R | t] acting on Y with X = origin + scale * Y
        Pn_all.append(np.hstack([c.R * scale, (c.R @ origin + c.t)[:, None]]))
    Pn_all = np.array(Pn_all)
    Pk_all = np.array([c.K @ p for c, p in zip(cams, Pn_all)])
    Kinv_all = np.array([np.linalg.inv(c.K) for c in cams])

    vidx = np.zeros((T, Lmax), np.int64)
    uv = np.zeros((T, Lmax, 2))
    mask = np.zeros((T, Lmax))
    for k, nodes in enumerate(tracks):
        L = len(nodes)
        vidx[k, :L] = view_of[nodes]
        uv[k, :L] = [feats[v][0][kp] for v, kp in zip(view_of[nodes], kp_of[nodes])]
        mask[k, :L] = 1
    Y = np.zeros((T, 3))
    err = np.zeros((T, Lmax))
    z = np.zeros((T, Lmax))
    for _ in range(Lmax):  # prune the worst observation while it is off
        if T == 0:
            break
        Pn, Pk = Pn_all[vidx], Pk_all[vidx]
        xn = np.einsum("tlij,tlj->tli", Kinv_all[vidx], np.concatenate([uv, np.ones((T, Lmax, 1))], -1))[..., :2]
        Y = _triangulate(Pn, xn, mask)
        Y = np.where(np.isfinite(Y), Y, 0)
        Y = _refine(Pk, uv, mask, Y)
        proj, z = _project(Pk, Y)
        err = np.where(mask > 0, np.linalg.norm(proj - uv, axis=-1), 0)
        err = np.where(np.isfinite(err), err, np.inf)
        worst = np.argmax(np.where(mask > 0, err, -1), axis=1)
        bad = (err[np.arange(T), worst] >= max_reproj_px) & (mask.sum(1) > min_track)
        if not bad.any():
            break
        mask[np.nonzero(bad)[0], worst[bad]] = 0
    X = origin + scale * Y
    nobs = mask.sum(1)
    ok = (nobs >= min_track) & np.all((mask == 0) | ((err < max_reproj_px) & (z > 0)), axis=1)
    ok &= np.all(np.isfinite(X), axis=1)
    # largest triangulation angle of each track
    if T:
        C = centres[vidx]                                            # (T, L, 3)
        rays = X[:, None, :] - C
        rays /= np.maximum(np.linalg.norm(rays, axis=-1, keepdims=True), 1e-30)
        cosang = np.einsum("tai,tbi->tab", rays, rays)
        pm = mask[:, :, None] * mask[:, None, :]
        max_angle = np.degrees(np.arccos(np.clip(np.where(pm > 0, cosang, 1.0), -1, 1))).max(axis=(1, 2))
        ok &= max_angle >= min_angle_deg
    keep = np.nonzero(ok)[0]
    points = X[keep]
    obs = {n: [] for n in names}
    kps = {n: [] for n in names}
    if len(keep):
        proj, _ = _project(Pk_all[vidx[keep]], Y[keep])
        for new_id, k in enumerate(keep):
            for l in np.nonzero(mask[k])[0]:
                v = vidx[k, l]
                c = cams[v]
                depth = float(c.R[2] @ points[new_id] + c.t[2])
                obs[names[v]].append((proj[new_id, l, 0], proj[new_id, l, 1], depth, new_id))
                kps[names[v]].append(uv[k, l])
    obs = {n: np.array(o, dtype=np.float64).reshape(-1, 4) for n, o in obs.items()}
    kps = {n: np.array(o, dtype=np.float64).reshape(-1, 2) for n, o in kps.items()}
    all_err = err[keep][mask[keep] > 0] if len(keep) else np.zeros(0)
    stats = {
        "key": key, "settings": settings, "seconds": time.time() - t0,
        "features": {n: int(len(f[0])) for n, f in zip(names, feats)},
        "pairs": len(pair_list), "matches": num_matches, "tracks": T, "points": int(len(points)),
        "observations": {n: int(len(o)) for n, o in obs.items()},
        "reproj_error_px": _summary(all_err),
        "track_length": _summary(mask[keep].sum(1)) if len(keep) else _summary([]),
    }
    ref = SparseReference(names, {n: (gt[n].width, gt[n].height) for n in names}, points, obs, stats, kps)
    if cache is not None:
        ref.save(cache)
    return ref


# --- depth maps ---------------------------------------------------------------------------------------

def _depth_report(pred, gt, valid=None) -> dict:
    """Report of predicted against GT depths (1-D arrays); ``valid`` False counts as no depth."""
    pred = np.asarray(pred, dtype=np.float64).ravel()
    gt = np.asarray(gt, dtype=np.float64).ravel()
    has = np.isfinite(pred) & (pred > 0)
    if valid is not None:
        has &= np.asarray(valid, bool).ravel()
    n = int(gt.size)
    out = {"count": n, "no_depth": float(1 - has.mean()) if n else None}
    rel = np.abs(pred[has] - gt[has]) / gt[has]
    out["median_rel_error"] = float(np.median(rel)) if rel.size else None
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


def _sim3_scale(sim3) -> float:
    if sim3 is None:
        return 1.0
    if isinstance(sim3, dict):
        sim3 = sim3.get("sim3", sim3)
        return float(sim3["scale"])
    if np.isscalar(sim3):
        return float(sim3)
    return float(sim3[0])


def _sim3_full(sim3):
    """``(s, R, t)`` of a full similarity (a report's ``sim3`` or a tuple), else None."""
    if isinstance(sim3, dict):
        sim3 = sim3.get("sim3", sim3)
        if "R" in sim3 and "t" in sim3:
            return float(sim3["scale"]), np.asarray(sim3["R"], float), np.asarray(sim3["t"], float)
        return None
    if isinstance(sim3, (tuple, list)) and len(sim3) >= 3:
        return float(sim3[0]), np.asarray(sim3[1], float), np.asarray(sim3[2], float)
    return None


def eval_depth(workspace_dir, reference: SparseReference, sim3=None,
               min_confidence: float | None = None) -> dict:
    """Depth maps of a workspace against a :class:`SparseReference` (see the module docstring).

    Views are matched to the reference by name (:func:`match_names`); views without a depth
    map are listed under ``missing``, views not in the reference under ``unmatched``.  ``min_confidence``: depths whose confidence is below it
    count as no depth.
    """
    from . import workspace as ws
    from .geometry import camera_from_mvsnet
    from .io import mvsnet
    from .io.pfm import read_pfm

    root = Path(workspace_dir)
    views = ws.load_views(root)
    s = _sim3_scale(sim3)
    full = _sim3_full(sim3)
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
        else:  # a GT-camera workspace: the reference pixels, rescaled to the depth map
            rw, rh = reference.sizes[rname]
            vc = v.camera
            sx = (vc.width / rw) * dcam.K[0, 0] / vc.K[0, 0]
            sy = (vc.height / rh) * dcam.K[1, 1] / vc.K[1, 1]
            col = np.floor(o[:, 0] * sx).astype(np.int64)
            row = np.floor(o[:, 1] * sy).astype(np.int64)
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


# --- point clouds ---------------------------------------------------------------------------------

def _nn_distances(query: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Distance of each query point to its nearest target point (open3d)."""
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


HULL_TOLERANCE_PX = 2  # mask pixels: the tolerant visual-hull test (hull_precision_tol)


def hull_counts(points, masks_and_cams, tolerance_px: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Per point: the number of views whose image it projects into, and of those, inside the mask.

    ``masks_and_cams``: iterable of ``(Camera, mask HxW bool)`` (or a dict of them); a camera
    of another size than its mask is rescaled to the mask.  ``tolerance_px``: dilate each mask
    by a disc of this radius (mask pixels) first.
    """
    n_img, (n_mask,) = _hull_counts(points, masks_and_cams, (tolerance_px,))
    return n_img, n_mask


def _hull_counts(points, masks_and_cams, tolerances) -> tuple[np.ndarray, list[np.ndarray]]:
    """:func:`hull_counts` for several tolerances at once (each point projected once per view)."""
    import cv2

    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    items = masks_and_cams.values() if isinstance(masks_and_cams, dict) else masks_and_cams
    n_img = np.zeros(len(P), np.int64)
    n_mask = [np.zeros(len(P), np.int64) for _ in tolerances]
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
    return n_img, n_mask


def eval_cloud(points, reference_points, threshold: float, masks_and_cams=None,
               max_dist: float | None = None, hull_tolerance_px: int = HULL_TOLERANCE_PX) -> dict:
    """Accuracy, completeness, F-score (and visual-hull precision) of a cloud; module docstring."""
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
        n_img, (n_mask, n_mask_t) = _hull_counts(P, masks_and_cams, (0, hull_tolerance_px))
        seen = n_img > 0
        out["hull_seen"] = float(np.mean(seen)) if len(P) else None
        out["hull_precision"] = float(np.mean(seen & (n_mask == n_img))) if len(P) else None
        out["hull_precision_majority"] = float(np.mean(seen & (2 * n_mask > n_img))) if len(P) else None
        out["hull_tolerance_px"] = int(hull_tolerance_px)
        out["hull_precision_tol"] = float(np.mean(seen & (n_mask_t == n_img))) if len(P) else None
    return out


# --- stage entry points (what `cider eval` calls) ----------------------------------------------------

def find_gt_images(gt_path, names, image_dir=None) -> dict[str, Path]:
    """The GT photos ``{name: path}``: in ``image_dir``, else beside the camera file or in an
    ``images/`` folder next to it (the layouts of ../shared/data)."""
    gt_path = Path(gt_path)
    base = gt_path if gt_path.is_dir() else gt_path.parent
    dirs = [Path(image_dir)] if image_dir is not None else [base, base / "images", base.parent / "images",
                                                            base.parent]
    for d in dirs:
        if d.is_dir():
            found = {n: d / n for n in names if (d / n).is_file()}
            if len(found) >= 3:
                return found
    raise CiderError(f"{gt_path}: cannot find the GT cameras' images (looked in "
                     f"{', '.join(str(d) for d in dirs)}); pass --images DIR")


def workspace_cameras(path) -> dict[str, Camera]:
    """``{name: Camera}`` of a workspace (its cams/) or of a COLMAP sparse model folder."""
    from . import workspace as ws
    from .io.gtcams import read_colmap_cameras

    path = Path(path)
    if (path / ws.CAMS).is_dir() and (path / ws.PAIR).exists():
        return {v.name: v.camera for v in ws.load_views(path)}
    for sub in (path, path / "sparse", path / "sparse" / "0"):
        if sub.is_dir() and any((sub / f).exists() for f in ("cameras.bin", "cameras.txt")):
            return read_colmap_cameras(sub)
    raise CiderError(f"{path}: neither a workspace nor a COLMAP sparse model")


def is_identity_sim3(report: dict, tol: float = 1e-6) -> bool:
    s3 = report["sim3"]
    return (abs(s3["scale"] - 1) < tol and np.allclose(s3["R"], np.eye(3), atol=tol)
            and report["center_error_rel"] is not None and report["center_error_rel"]["max"] < tol)


def main_poses(sparse, gt, *, image_dir=None, output=None) -> dict:
    """`cider eval poses`: pose errors of a workspace or sparse model against GT cameras."""
    from .io.gtcams import read_gt_cameras
    from .utils import write_json

    rep = eval_poses(workspace_cameras(sparse), read_gt_cameras(gt, image_dir))
    if output:
        write_json(output, rep)
    return rep


def _reference(workspace, gt_path, gt, image_dir, progress, cache=None):
    from . import workspace as ws

    images = find_gt_images(gt_path, list(gt), image_dir)
    cache = Path(cache) if cache is not None else Path(workspace) / ws.RECORDS / "eval_reference.npz"
    return build_sparse_reference(images, gt, cache=cache, progress=progress)


def _alignment(workspace, gt) -> dict | None:
    """The Sim3 from the workspace's frame to GT's, or None when the workspace uses GT cameras."""
    rep = eval_poses(workspace_cameras(workspace), gt)
    return None if is_identity_sim3(rep) else rep


def main_depth(workspace, gt_path, *, image_dir=None, min_confidence=None, output=None,
               progress=True, reference_cache=None) -> dict:
    """`cider eval depth`: a workspace's depth maps against the sparse GT-camera reference."""
    from .io.gtcams import read_gt_cameras
    from .utils import write_json

    gt = read_gt_cameras(gt_path, image_dir)
    ref = _reference(workspace, gt_path, gt, image_dir, progress, reference_cache)
    align = _alignment(workspace, gt)
    rep = eval_depth(workspace, ref, sim3=align, min_confidence=min_confidence)
    rep["aligned"] = align is not None
    rep["reference"] = {"points": int(len(ref.points)), "observations": int(sum(len(o) for o in ref.obs.values()))}
    if output:
        write_json(output, rep)
    return rep


def main_cloud(ply, gt_path, *, workspace=None, image_dir=None, mask_dir=None, threshold=None,
               output=None, progress=True, reference_cache=None) -> dict:
    """`cider eval cloud`: a fused cloud against the sparse GT reference (and DTU masks).

    The cloud is brought into the GT frame by the Sim3 of its workspace's cameras (the PLY's
    folder unless ``workspace`` is given).  ``threshold`` defaults to 0.5 % of the scene size
    (the median distance of the GT camera centres to their centroid).
    """
    from .io.gtcams import read_dtu_masks, read_gt_cameras
    from .io.ply import read_ply
    from .utils import write_json

    ply = Path(ply)
    if not ply.is_file():
        raise CiderError(f"{ply}: no such point cloud")
    workspace = Path(workspace) if workspace is not None else ply.parent
    gt = read_gt_cameras(gt_path, image_dir)
    pts, _, _ = read_ply(ply)
    align = _alignment(workspace, gt)
    if align is not None:
        pts = apply_sim3((align["sim3"]["scale"], np.asarray(align["sim3"]["R"]), np.asarray(align["sim3"]["t"])), pts)
    ref = _reference(workspace, gt_path, gt, image_dir, progress, reference_cache)
    centres = np.array([c.center for c in gt.values()])
    scene = float(np.median(np.linalg.norm(centres - centres.mean(0), axis=1)))
    thr = threshold if threshold is not None else 0.005 * scene
    masks_and_cams = None
    if mask_dir is not None:
        masks = read_dtu_masks(mask_dir)
        masks_and_cams = [(cam, masks[int(Path(n).stem)]) for n, cam in gt.items()
                          if Path(n).stem.isdigit() and int(Path(n).stem) in masks]
        if not masks_and_cams:
            raise CiderError(f"{mask_dir}: no mask matches a GT camera (expected NNN.png by image index)")
    rep = eval_cloud(pts, ref.points, thr, masks_and_cams)
    rep.update({"points": int(len(pts)), "reference_points": int(len(ref.points)), "threshold": thr,
                "scene_size": scene, "aligned": align is not None})
    if output:
        write_json(output, rep)
    return rep
