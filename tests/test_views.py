"""View selection and depth ranges against hand-computed values."""
import math

import numpy as np
import pytest

from cider_pipeline.geometry import Camera, look_at
from cider_pipeline.views import depth_range, pair_scores, select_sources, view_depths, view_selection

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def cam_at_angle(deg: float, radius: float = 2.0) -> Camera:
    """A camera on a circle in the x-z plane around the origin, looking at the origin."""
    a = math.radians(deg)
    R, t = look_at([radius * math.sin(a), 0.0, -radius * math.cos(a)], [0, 0, 0], up=(0, -1, 0))
    return Camera(K, R, t, 640, 480)


def w(theta, theta0=5.0, s1=1.0, s2=10.0):
    s = s1 if theta <= theta0 else s2
    return math.exp(-(theta - theta0) ** 2 / (2 * s * s))


def test_scores_match_the_formula_for_known_angles():
    # A at 0 deg, B at 5, C at -1, D at 40: seen from the origin, A-B is 5 deg, A-C 1, A-D 40,
    # B-C 6, B-D 35, C-D 41.  Every point is at the origin, so each angle is exact.
    cams = [cam_at_angle(0), cam_at_angle(5), cam_at_angle(-1), cam_at_angle(40)]
    points = np.zeros((3, 3))
    visibility = [np.array([0, 1, 2]), np.array([0, 1]), np.array([0, 2]), np.array([0])]
    S = pair_scores(cams, points, visibility)
    # shared points: AB {0,1}, AC {0,2}, AD {0}, BC {0}, BD {0}, CD {0}
    expected = {
        (0, 1): 2 * 1.0,                      # theta = theta0: exp(0) per point
        (0, 2): 2 * math.exp(-16 / 2),        # 1 deg, sigma 1
        (0, 3): math.exp(-35 ** 2 / 200),     # 40 deg, sigma 10
        (1, 2): math.exp(-1 / 200),           # 6 deg, sigma 10
        (1, 3): math.exp(-30 ** 2 / 200),     # 35 deg
        (2, 3): math.exp(-36 ** 2 / 200),     # 41 deg
    }
    for (i, j), v in expected.items():
        assert S[i, j] == pytest.approx(v, rel=1e-9, abs=1e-12), (i, j)
        assert S[j, i] == S[i, j]
    assert np.all(np.diag(S) == 0)

    sel = view_selection(cams, points, visibility)
    # 5 deg beats 40 deg beats 1 deg for view A
    assert [s for s, _ in sel[0]] == [1, 3, 2]
    assert sel[0][0][1] == pytest.approx(2.0)
    # B: A (5 deg, 2 points: 2.0) beats C (6 deg: 0.995) beats D (35 deg)
    assert [s for s, _ in sel[1]] == [0, 2, 3]
    assert view_selection(cams, points, visibility, num_sources=1)[2] == [(1, pytest.approx(expected[(1, 2)]))]


def test_sigma_switches_at_theta0():
    cams = [cam_at_angle(0), cam_at_angle(4), cam_at_angle(-6)]
    points = np.zeros((1, 3))
    vis = [np.array([0])] * 3
    S = pair_scores(cams, points, vis, theta0=5, sigma1=1, sigma2=10)
    assert S[0, 1] == pytest.approx(math.exp(-1 / 2))      # 4 deg, below: sigma1
    assert S[0, 2] == pytest.approx(math.exp(-1 / 200))    # 6 deg, above: sigma2
    assert S[1, 2] == pytest.approx(math.exp(-25 / 200))   # 10 deg


def reference_scores(cams, points, visibility, theta0=5.0, s1=1.0, s2=10.0):
    """MVSNet's colmap2mvsnet loop, point by point."""
    n = len(cams)
    S = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            for p in set(visibility[i].tolist()) & set(visibility[j].tolist()):
                a, b = cams[i].center - points[p], cams[j].center - points[p]
                theta = math.degrees(math.acos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))
                S[i, j] += w(theta, theta0, s1, s2)
            S[j, i] = S[i, j]
    return S


def test_vectorised_scores_equal_point_by_point_loop():
    rng = np.random.default_rng(0)
    cams = [cam_at_angle(a, radius=rng.uniform(1.5, 3)) for a in rng.uniform(-60, 60, 7)]
    points = rng.uniform(-0.3, 0.3, (200, 3))
    visibility = [np.flatnonzero(rng.random(200) < 0.4) for _ in cams]
    visibility[3] = np.zeros(0, dtype=int)  # a view that sees nothing
    S = pair_scores(cams, points, visibility)
    np.testing.assert_allclose(S, reference_scores(cams, points, visibility), rtol=1e-9, atol=1e-12)
    sel = view_selection(cams, points, visibility, num_sources=3)
    assert sel[3] == []
    for i, srcs in enumerate(sel):
        assert all(s != 3 and sc > 0 for s, sc in srcs)
        best = [j for j in np.argsort(-S[i], kind="stable") if j != i and S[i, j] > 0][:3]
        assert [s for s, _ in srcs] == best


def test_repeated_observations_count_once():
    cams = [cam_at_angle(0), cam_at_angle(5)]
    points = np.zeros((1, 3))
    S = pair_scores(cams, points, [np.array([0, 0]), np.array([0])])
    assert S[0, 1] == pytest.approx(1.0)


def test_depth_range_percentiles_and_margins():
    z = np.arange(1.0, 101.0)  # 1..100: 1st percentile 1.99, 99th 99.01 (linear interpolation)
    dmin, dmax = depth_range(z)
    assert dmin == pytest.approx(0.75 * 1.99)
    assert dmax == pytest.approx(1.25 * 99.01)
    assert depth_range(z, percentiles=(0, 100), margins=(1, 1)) == (1.0, 100.0)


def test_depth_range_ignores_points_behind_and_invalid():
    z = np.arange(1.0, 101.0)
    with_bad = np.concatenate([z, [-5.0, -0.1, 0.0, np.nan, np.inf]])
    assert depth_range(with_bad) == depth_range(z)
    assert depth_range(with_bad)[0] > 0


def test_depth_range_too_few_points():
    assert depth_range(np.arange(1.0, 10.0), min_points=10) is None          # 9 points
    assert depth_range(np.arange(1.0, 11.0), min_points=10) is not None      # 10 points
    assert depth_range(np.concatenate([np.arange(1.0, 10.0), -np.ones(50)]), min_points=10) is None
    assert depth_range([], min_points=1) is None


def test_view_depths_are_z_in_the_camera():
    cam = cam_at_angle(0, radius=2.0)  # at (0, 0, -2) looking along +z
    pts = np.array([[0, 0, 0], [0.1, 0.2, 1.0], [0, 0, -3.0]])
    np.testing.assert_allclose(view_depths(cam, pts, [0, 1, 2]), [2.0, 3.0, -1.0], atol=1e-12)


def test_select_sources_drops_sources_far_below_the_best():
    # a ring view's two neighbours, then views that share only tail-end points (temple-like)
    srcs = [(3, 80.0), (1, 70.0), (2, 4.0), (5, 0.02), (6, 0.001)]
    assert select_sources(srcs, 4) == [3, 1, 2]                         # 4.0 >= 0.05 * 80
    assert select_sources(srcs, 4, min_relative_score=0.06) == [3, 1]   # 4.0 < 0.06 * 80
    assert select_sources(srcs, 1) == [3]
    assert select_sources(srcs, 4, min_relative_score=0.0) == [3, 1, 2, 5]  # MVSNet: the best N-1
    # a pair file without real scores keeps its order and count
    assert select_sources([(2, 0.0), (1, 0.0), (4, 0.0)], 2) == [2, 1]
    assert select_sources([], 4) == [] and select_sources(srcs, 0) == []


def test_scores_taken_in_chunks_are_the_same_to_the_bit():
    rng = np.random.default_rng(3)
    n = 12
    cams = [Camera(np.eye(3), np.eye(3), rng.normal(size=3), 10, 10) for _ in range(n)]
    points = rng.normal(size=(400, 3)) * 5
    vis = [np.nonzero(rng.random(400) < 0.6)[0] for _ in range(n)]
    whole = pair_scores(cams, points, vis)
    for chunk in (1, 7, 1000):
        assert np.array_equal(pair_scores(cams, points, vis, chunk=chunk), whole)
    assert np.all(whole[np.triu_indices(n, 1)] > 0)
