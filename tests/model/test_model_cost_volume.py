"""Cost volume metrics against naive reference implementations (the autograd path; the inference
path against it: tests/model/engine/test_engine_volume.py)."""

import math

import pytest
import torch

from cider_pipeline.model import build_cost_volume, group_correlation, homography_warp


def _rot_y(deg):
    a = math.radians(deg)
    return torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]],
                        dtype=torch.float64)


def _setup(B=2, S=3, C=32, H=6, W=7, D=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    ref = torch.randn(B, C, H, W, generator=g, dtype=torch.float64)
    src = torch.randn(B, S, C, H, W, generator=g, dtype=torch.float64)
    K = torch.tensor([[6.0, 0.0, 3.5], [0.0, 6.0, 3.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    K_ref = K.expand(B, 3, 3).clone()
    K_src = K.expand(B, S, 3, 3).clone()
    R_ref = torch.eye(3, dtype=torch.float64).expand(B, 3, 3).clone()
    t_ref = torch.zeros(B, 3, dtype=torch.float64)
    R_src = torch.stack([torch.stack([_rot_y(2.0 * (s + 1) * (b + 1)) for s in range(S)]) for b in range(B)])
    t_src = torch.stack([torch.stack([torch.tensor([-0.1 * (s + 1), 0.03 * b, 0.02], dtype=torch.float64)
                                      for s in range(S)]) for b in range(B)])
    depths = torch.linspace(1.0, 3.0, D, dtype=torch.float64).expand(B, D).clone()
    return ref, src, K_ref, R_ref, t_ref, K_src, R_src, t_src, depths


def _warp_all(ref, src, K_ref, R_ref, t_ref, K_src, R_src, t_src, depths):
    return [homography_warp(src[:, s], K_ref, R_ref, t_ref, K_src[:, s], R_src[:, s], t_src[:, s], depths,
                            out_hw=ref.shape[-2:]) for s in range(src.shape[1])]


@pytest.mark.parametrize("groups", [8, 4])
def test_agc_equals_naive_loop(groups):
    args = _setup()
    ref, src = args[0], args[1]
    B, S, C = src.shape[:3]
    warped = _warp_all(*args)
    D, H, W = warped[0].shape[2:]
    per = C // groups
    naive = torch.zeros(B, groups, D, H, W, dtype=torch.float64)
    for b in range(B):
        for g in range(groups):
            for s in range(S):
                dot = torch.zeros(D, H, W, dtype=torch.float64)
                for c in range(g * per, (g + 1) * per):
                    dot += ref[b, c].unsqueeze(0) * warped[s][b, c]
                naive[b, g] += dot / per
            naive[b, g] /= S
    got = build_cost_volume(*args, similarity="agc", groups=groups)
    assert got.shape == (B, groups, D, H, W)
    assert naive.abs().max() > 0.1          # non-trivial comparison
    torch.testing.assert_close(got, naive, rtol=1e-12, atol=1e-12)
    # a sequence of source maps gives the same result as the stacked tensor
    got_list = build_cost_volume(ref, list(src.unbind(1)), *args[2:], similarity="agc", groups=groups)
    torch.testing.assert_close(got_list, got, rtol=0, atol=0)


def test_agc_single_source_is_group_correlation():
    args = _setup(S=1)
    warped = _warp_all(*args)[0]
    torch.testing.assert_close(build_cost_volume(*args, similarity="agc", groups=8),
                               group_correlation(args[0], warped, 8), rtol=0, atol=0)


@pytest.mark.parametrize("S", [1, 3])
def test_variance_equals_torch_var_over_views(S):
    args = _setup(S=S)
    ref = args[0]
    warped = _warp_all(*args)
    D = warped[0].shape[2]
    stacked = torch.stack([ref.unsqueeze(2).expand_as(warped[0])] + warped)   # (N, B, C, D, H, W)
    expected = torch.var(stacked, dim=0, unbiased=False)
    got = build_cost_volume(*args, similarity="variance")
    assert got.shape == (ref.shape[0], ref.shape[1], D) + ref.shape[-2:]
    torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-10)


def test_unknown_similarity_raises():
    with pytest.raises(ValueError):
        build_cost_volume(*_setup(S=1), similarity="ncc")
