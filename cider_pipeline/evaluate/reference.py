"""The sparse depth reference: points triangulated from SIFT matches with the GT cameras held fixed.

No benchmark here has GT depth maps, so :func:`build_sparse_reference` makes a sparse reference
from the GT cameras: OpenCV SIFT keypoints (contrast threshold 0.02, at most ``max_features``,
of OpenCV size at most ``max_keypoint_size`` px: large blobs are poorly localised, and a blob
the size of the object's silhouette sits at its centre in every view, which triangulates
consistently *inside* the object; ``u = x + SIFT_OFFSET``, see :data:`SIFT_OFFSET`; descriptors
of one location are one track node); mutual nearest-neighbour matches passing Lowe's ratio test
in both directions, kept when they agree with the GT epipolar geometry (symmetric epipolar
distance < ``epipolar_px``), between each view and its ``neighbours`` views of the closest
optical axis, if less than ``max_pair_angle`` degrees apart (:func:`select_pairs`); tracks by
union-find (a track with two keypoints in one view is dropped); each track triangulated with
the GT cameras held fixed (linear DLT in normalised coordinates, then Gauss-Newton on the pixel
reprojection error); while a track's worst observation is off by ``max_reproj_px`` or more it
is removed and the track re-solved.  Kept: tracks of at least ``min_track`` views, every
observation within ``max_reproj_px`` and in front of its camera, and a largest triangulation
angle of at least ``min_angle_deg``.

For every view the :class:`SparseReference` stores the points it sees as ``(u, v, depth)``: the
point's projection (within ``max_reproj_px`` of the keypoint) and its depth along that view's
optical axis.  Building it takes seconds to minutes, so it is cached in an ``.npz`` keyed by the
images, cameras and settings.  On a rendered sphere (tests/evaluate/test_eval_reference.py) its
depths are within 0.03 % (median) and 0.3 % (95th percentile) of the truth, so it resolves the
0.5 % threshold of the depth metrics.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..geometry import Camera
from ..io.images import read_image
from ..utils import CiderError, atomic_path, file_fingerprint, settings_hash
from .align import summary

#: OpenCV's keypoint coordinates put the centre of the top-left pixel at 0, and its SIFT is
#: biased by +0.25 px (the first octave is upsampled with INTER_LINEAR and sampled back by
#: halving coordinates, opencv/opencv#23123); so cider's ``u = x + 0.5 - 0.25``.  Measured on
#: the rendered sphere of tests/evaluate/test_eval_reference.py: offsets 0, 0.25, 0.5 give a
#: median radial error of the triangulated points of 0.14 %, 0.09 %, 0.15 % and the smallest
#: reprojection error at 0.25.
SIFT_OFFSET = 0.25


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
    return json.dumps(obj, sort_keys=True, default=str)


def _sift(path: Path, max_features: int, max_size: float):
    """``(uv (U, 2), descriptors (M, 128), loc (M,))``: SIFT keypoint locations in cider's pixel
    convention (see :data:`SIFT_OFFSET`), and each descriptor's location (OpenCV gives one
    keypoint per dominant orientation: several descriptors can share a location)."""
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
        "reproj_error_px": summary(all_err),
        "track_length": summary(mask[keep].sum(1)) if len(keep) else summary([]),
    }
    ref = SparseReference(names, {n: (gt[n].width, gt[n].height) for n in names}, points, obs, stats, kps)
    if cache is not None:
        ref.save(cache)
    return ref

