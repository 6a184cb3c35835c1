"""Source-view selection and per-view depth ranges from the sparse SfM points.

View selection follows MVSNet's ``colmap2mvsnet.py``: the score of a pair of views is a sum
over the 3D points both see,

    score(i, j) = sum_p exp(-(theta_p - theta0)^2 / (2 sigma^2)),
    sigma = sigma1 if theta_p <= theta0 else sigma2,

with ``theta_p`` the triangulation angle at point p between the two camera centres (degrees).
With theta0 = 5, sigma1 = 1 and sigma2 = 10 a pair that sees its points under about 5 degrees
scores best; smaller baselines fall off fast (poor depth), larger ones slowly (occlusions,
appearance change).  Unlike MVSNet, only sources with a positive score are kept, and a depth map
uses only those scoring at least :data:`MIN_RELATIVE_SCORE` of its best (:func:`select_sources`).

Depth range (also after ``colmap2mvsnet.py``): the 1st and 99th percentiles of the depths of
the points a view sees, relaxed to ``[0.75 * p1, 1.25 * p99]``.  Points at or behind the camera
are ignored, so the range is always positive; too few points give no range.
"""
from __future__ import annotations

import numpy as np

from .geometry import Camera

THETA0 = 5.0
SIGMA1 = 1.0
SIGMA2 = 10.0
NUM_SOURCES = 10
#: A source whose score is below this fraction of the view's best source's score is not used
#: for the view's depth map: such scores come from a handful of points far out in the Gaussian's
#: tails (a pair that shares almost nothing at a useful angle), and averaging its correlation
#: into the cost volume only dilutes that of the good sources (docs/BENCHMARKS.md, "Source selection").
MIN_RELATIVE_SCORE = 0.05

DEPTH_PERCENTILES = (1.0, 99.0)
DEPTH_MARGINS = (0.75, 1.25)
MIN_POINTS = 10


def _observations(visibility: list[np.ndarray], num_views: int) -> tuple[np.ndarray, np.ndarray]:
    """Unique (point, view) observations, sorted by point then view."""
    views = [np.full(len(v), i, dtype=np.int64) for i, v in enumerate(visibility)]
    pts = [np.asarray(v, dtype=np.int64).reshape(-1) for v in visibility]
    key = np.unique(np.concatenate(pts + [np.zeros(0, np.int64)]) * num_views
                    + np.concatenate(views + [np.zeros(0, np.int64)]))  # repeated observations once
    return key // num_views, key % num_views


def pair_scores(cameras: list[Camera], points: np.ndarray, visibility: list[np.ndarray],
                theta0: float = THETA0, sigma1: float = SIGMA1, sigma2: float = SIGMA2,
                chunk: int = 1 << 20) -> np.ndarray:
    """The symmetric (N, N) matrix of view-selection scores (zero diagonal).

    Work is linear in the number of (view pair, shared point) terms: for each view i, every
    observation of the points it sees by a later view j > i.  They are taken ``chunk`` at a time
    (in the same order, so the sums are the same to the bit), so the memory beyond the inputs
    does not grow with them: a long sequence whose points are all seen by all views has about
    N^3 terms.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(cameras)
    if len(visibility) != n:
        raise ValueError(f"{n} cameras but {len(visibility)} visibility lists")
    centers = np.array([c.center for c in cameras]).reshape(n, 3)
    pt_of, view_of = _observations(visibility, n)
    starts = np.searchsorted(pt_of, np.arange(len(points) + 1))  # observations of p: starts[p]:starts[p+1]
    scores = np.zeros((n, n))
    for i in range(n - 1):
        pts = np.unique(np.asarray(visibility[i], dtype=np.int64))
        if len(pts) == 0:
            continue
        first, count = starts[pts], starts[pts + 1] - starts[pts]
        ends = np.cumsum(count)
        s = np.zeros(n)
        lo = 0
        while lo < len(pts):  # points lo:hi, about `chunk` observations
            hi = max(int(np.searchsorted(ends, ends[lo] - count[lo] + chunk, side="right")), lo + 1)
            c = count[lo:hi]
            offsets = np.repeat(first[lo:hi] - (np.cumsum(c) - c), c)
            obs = offsets + np.arange(c.sum())  # the observations of these points
            lo = hi
            later = view_of[obs] > i
            j, p = view_of[obs][later], pt_of[obs][later]
            if len(j) == 0:
                continue
            X = points[p]
            ri = centers[i] - X
            rj = centers[j] - X
            cos = np.einsum("pk,pk->p", ri, rj) / (np.linalg.norm(ri, axis=1) * np.linalg.norm(rj, axis=1))
            theta = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
            sigma = np.where(theta <= theta0, sigma1, sigma2)
            w = np.exp(-((theta - theta0) ** 2) / (2.0 * sigma ** 2))
            np.add.at(s, j, w)  # in order, as one bincount over all of them would add
        scores[i, i + 1:] = s[i + 1:]
        scores[i + 1:, i] = s[i + 1:]
    return scores


def view_selection(cameras: list[Camera], points: np.ndarray, visibility: list[np.ndarray],
                   theta0: float = THETA0, sigma1: float = SIGMA1, sigma2: float = SIGMA2,
                   num_sources: int | None = NUM_SOURCES) -> list[list[tuple[int, float]]]:
    """For every view, its best source views ``[(src, score), ...]``, best first.

    Only sources with a positive score are listed, at most ``num_sources`` (None: all);
    equal scores are ordered by view index.
    """
    scores = pair_scores(cameras, points, visibility, theta0, sigma1, sigma2)
    out = []
    for i in range(len(cameras)):
        row = scores[i]
        order = np.lexsort((np.arange(len(row)), -row))  # descending score, then index
        srcs = [(int(j), float(row[j])) for j in order if j != i and row[j] > 0]
        out.append(srcs if num_sources is None else srcs[:num_sources])
    return out


def check_min_relative_score(value) -> float:
    """``value`` as a float in [0, 1], the range :func:`select_sources` accepts; raises ValueError
    otherwise (the stages turn it into their one-line error)."""
    value = float(value)
    if not 0 <= value <= 1:
        raise ValueError(f"--min-source-score (min_source_score) must be between 0 and 1, got {value}")
    return value


def select_sources(sources, num_sources: int, min_relative_score: float = MIN_RELATIVE_SCORE) -> list[int]:
    """The sources a view's depth map uses: of its ``[(src, score), ...]`` (best first, as in
    ``pair.txt``), the first ``num_sources`` whose score is at least ``min_relative_score``
    times the best score (all of them when the best score is not positive, as in a pair file
    without real scores)."""
    sources = list(sources)
    if not sources or num_sources < 1:
        return []
    best = max(float(sc) for _, sc in sources)
    floor = min_relative_score * best if best > 0 else -np.inf
    return [int(s) for s, sc in sources if float(sc) >= floor][:num_sources]


def depth_range(depths, percentiles: tuple[float, float] = DEPTH_PERCENTILES,
                margins: tuple[float, float] = DEPTH_MARGINS,
                min_points: int = MIN_POINTS) -> tuple[float, float] | None:
    """Depth range ``(dmin, dmax)`` of a view from the depths of the sparse points it sees.

    Depths that are not finite or not positive (points behind the camera) are ignored.
    Returns None with fewer than ``min_points`` usable depths.  Otherwise ``dmin =
    margins[0] * percentile(percentiles[0])`` and ``dmax = margins[1] * percentile(percentiles[1])``
    (linear interpolation between samples), so ``0 < dmin < dmax``.
    """
    z = np.asarray(depths, dtype=np.float64).reshape(-1)
    z = z[np.isfinite(z) & (z > 0)]
    if len(z) < max(int(min_points), 1):
        return None
    lo, hi = np.percentile(z, percentiles)
    dmin, dmax = margins[0] * lo, margins[1] * hi
    if not (dmin > 0 and dmax > dmin):
        return None
    return float(dmin), float(dmax)


def view_depths(camera: Camera, points: np.ndarray, visible) -> np.ndarray:
    """Depths (z in the camera) of the points ``points[visible]``."""
    X = np.asarray(points, dtype=np.float64).reshape(-1, 3)[np.asarray(visible, dtype=np.int64)]
    return camera.world_to_camera(X)[:, 2]
