"""Cost volume metrics against naive reference implementations."""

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


@pytest.mark.parametrize("similarity", ["agc", "variance"])
@pytest.mark.parametrize("chunk", [None, 1, 2, 5])
def test_inference_path_equals_autograd_path(similarity, chunk):
    """The no-grad path (depth chunks, in place, channels-last output) equals the plain one.

    Tolerance: 1e-12 (float64), i.e. equal up to rounding order.
    """
    args = list(_setup(S=3))
    with torch.no_grad():
        fast = build_cost_volume(*args, similarity=similarity, depth_chunk=chunk)
    src = args[1].clone().requires_grad_(True)
    plain = build_cost_volume(args[0], src, *args[2:], similarity=similarity)
    assert plain.requires_grad
    assert fast.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(fast, plain.detach(), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("similarity", ["agc", "variance"])
@pytest.mark.parametrize("B,D,chunk,threads", [(1, 12, None, 4), (1, 7, 7, 4), (2, 9, 6, 4), (1, 8, 3, 2)])
def test_plane_blocks_give_the_same_volume(monkeypatch, similarity, B, D, chunk, threads):
    """Warping a chunk's planes in blocks as a batch (grid_sample's threads) changes no value.

    Bit-identical: the same samples, products and sums; the blocks are put back in plane order.
    Cases: blocks of a chunk (12 planes, chunk 3 -> 3 blocks of 1), a prime chunk (one block),
    a batch of two (2 threads each: blocks of 3), and a remainder chunk (3, 3, 2 planes).
    """
    from cider_pipeline.model import cost_volume

    args = list(_setup(B=B, S=2, D=D))
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with torch.no_grad():
            monkeypatch.setattr(cost_volume, "PLANE_BLOCKS", True)
            split = build_cost_volume(*args, similarity=similarity, depth_chunk=chunk)
            chunks = build_cost_volume(*args, similarity=similarity, depth_chunk=chunk, as_chunks=True)
            monkeypatch.setattr(cost_volume, "PLANE_BLOCKS", False)
            plain = build_cost_volume(*args, similarity=similarity, depth_chunk=chunk)
    finally:
        torch.set_num_threads(old)
    assert split.is_contiguous(memory_format=torch.channels_last_3d)
    assert torch.equal(split, plain)
    assert torch.equal(torch.cat(chunks, dim=2), plain)


def test_plane_blocks_divide_the_planes_and_use_the_threads(monkeypatch):
    from cider_pipeline.model import cost_volume

    cpu = torch.device("cpu")
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(4)
        assert cost_volume.plane_blocks(48, 1, cpu) == 4
        assert cost_volume.plane_blocks(6, 1, cpu) == 3       # 4 does not divide 6
        assert cost_volume.plane_blocks(7, 1, cpu) == 1       # prime: one block
        assert cost_volume.plane_blocks(48, 2, cpu) == 2      # two threads per batch element
        assert cost_volume.plane_blocks(48, 4, cpu) == 1
        assert cost_volume.plane_blocks(2, 1, cpu) == 2
        assert cost_volume.plane_blocks(48, 1, torch.device("meta")) == 1   # not the CPU: no blocks
        monkeypatch.setattr(cost_volume, "PLANE_BLOCKS", False)
        assert cost_volume.plane_blocks(48, 1, cpu) == 1
    finally:
        torch.set_num_threads(old)
