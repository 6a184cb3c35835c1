"""Similarity alignment and pose errors (cider_pipeline.evaluate.align) on cameras whose answers are known."""
import json

import numpy as np
import pytest

from cider_pipeline.evaluate.align import (angle_between_rotations, apply_sim3, eval_poses, robust_sim3,
                                          umeyama_sim3)
from cider_pipeline.geometry import Camera
from cider_pipeline.utils import CiderError
from eval_scenes import R_TRUE, S_TRUE, T_TRUE, ring_cameras, rotation, to_other_frame


# --- similarity ---------------------------------------------------------------------------------

def test_umeyama_recovers_a_similarity():
    X = np.random.default_rng(0).normal(size=(20, 3))
    s, R, t = umeyama_sim3(X, S_TRUE * X @ R_TRUE.T + T_TRUE)
    assert s == pytest.approx(S_TRUE, rel=1e-10)
    np.testing.assert_allclose(R, R_TRUE, atol=1e-10)
    np.testing.assert_allclose(t, T_TRUE, atol=1e-9)
    np.testing.assert_allclose(apply_sim3((s, R, t), X), S_TRUE * X @ R_TRUE.T + T_TRUE, atol=1e-9)
    # a reflection is never returned
    s, R, t = umeyama_sim3(X, X * [1, 1, -1])
    assert np.linalg.det(R) == pytest.approx(1.0)


@pytest.mark.parametrize("thresh", [None, 0.05])
def test_robust_sim3_with_20_percent_outliers(thresh):
    rng = np.random.default_rng(1)
    n = 40
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    C = np.stack([4 * np.cos(a), 4 * np.sin(a), 0.5 * np.sin(3 * a)], 1)   # a ring of centres
    dst = S_TRUE * C @ R_TRUE.T + T_TRUE + rng.normal(0, 0.002, (n, 3))
    out = rng.choice(n, n // 5, replace=False)
    dst[out] += rng.normal(0, 3.0, (len(out), 3)) + 2.0
    s, R, t, inl = robust_sim3(C, dst, thresh=thresh)
    assert s == pytest.approx(S_TRUE, rel=1e-3)
    assert angle_between_rotations(R, R_TRUE) < 0.05
    np.testing.assert_allclose(t, T_TRUE, atol=0.02)
    expected = np.ones(n, bool)
    expected[out] = False
    np.testing.assert_array_equal(inl, expected)
    # plain least squares is pulled off by the outliers
    s_ls, _, _ = umeyama_sim3(C, dst)
    assert abs(s_ls - S_TRUE) > 0.01
    # deterministic
    assert robust_sim3(C, dst, thresh=thresh)[0] == s


# --- poses --------------------------------------------------------------------------------------

def test_eval_poses_finds_the_perturbed_camera():
    gt = ring_cameras()
    est = {}
    for n, c in gt.items():
        e = to_other_frame(c, S_TRUE, R_TRUE, T_TRUE, n.replace(".png", ".jpg"))
        est[e.name] = e
    bad = "v03.jpg"
    C = est[bad].center
    Rp = rotation([0.3, -1, 0.2], 7.0) @ est[bad].R       # rotated about its own centre
    est[bad] = Camera(est[bad].K, Rp, -Rp @ C, 64, 48, name=bad)
    del est["v07.jpg"]                                      # one camera not registered
    rep = eval_poses(est, gt)
    assert rep["registered"] == 11 and rep["total"] == 12
    assert rep["missing"] == ["v07.png"]
    assert rep["sim3"]["scale"] == pytest.approx(S_TRUE, rel=1e-9)
    for n, r in rep["per_camera"].items():
        assert r["gt_name"] == n.replace(".jpg", ".png")
        assert r["center_error"] < 1e-9
        if n == bad:
            assert r["rotation_error_deg"] == pytest.approx(7.0, abs=1e-6)
        else:
            assert r["rotation_error_deg"] < 1e-5
    assert rep["rotation_error_deg"]["max"] == pytest.approx(7.0, abs=1e-6)
    assert rep["scene_size"] == pytest.approx(4.0, rel=0.02)
    # pairs with the perturbed camera are off by up to 7 degrees, the others not at all
    rr = rep["relative_rotation_error_deg"]
    assert rr["max"] == pytest.approx(7.0, abs=1e-6) and rr["median"] < 1e-5
    json.dumps(rep)


def test_eval_poses_centre_error_is_relative_to_scene_size():
    gt = ring_cameras()
    est = {n: to_other_frame(c, 1.0, np.eye(3), np.zeros(3)) for n, c in gt.items()}
    # one centre moved by 0.4 (10 % of the ring radius), orientation kept
    c = est["v05.png"]
    C = c.center + np.array([0.0, 0.0, 0.4])
    est["v05.png"] = Camera(c.K, c.R, -c.R @ C, 64, 48)
    rep = eval_poses(est, gt)
    r = rep["per_camera"]["v05.png"]
    assert not r["inlier"]
    assert r["center_error"] == pytest.approx(0.4, rel=1e-6)
    assert r["center_error_rel"] == pytest.approx(0.4 / rep["scene_size"], rel=1e-9)
    assert rep["center_error"]["median"] < 1e-9


def test_eval_poses_needs_matching_names():
    gt = ring_cameras()
    est = {f"other{i}.png": c for i, c in enumerate(gt.values())}
    with pytest.raises(CiderError, match="match"):
        eval_poses(est, gt)

