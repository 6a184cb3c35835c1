"""The inference path's cost volume (depth chunks, in place, plane blocks) against the autograd one."""
import dataclasses

import pytest
import torch
from engine_scenes import sweep

from cider_pipeline.model.cost_volume import build_cost_volume
from cider_pipeline.model.engine import InferenceOptions
from cider_pipeline.model.engine.volume import cost_volume, plane_blocks
from cider_pipeline.model.geometry import depth_hypotheses


@pytest.mark.parametrize("similarity", ["agc", "variance"])
@pytest.mark.parametrize("chunk", [None, 1, 2, 5])
def test_inference_path_equals_autograd_path(similarity, chunk):
    """The no-grad path (depth chunks, in place, channels-last output) equals the plain one.

    Tolerance: 1e-12 (float64), i.e. equal up to rounding order.
    """
    args = list(sweep(S=3))
    with torch.no_grad():
        fast = cost_volume(*args, similarity=similarity, depth_chunk=chunk)
    src = args[1].clone().requires_grad_(True)
    plain = build_cost_volume(args[0], src, *args[2:], similarity=similarity)
    assert plain.requires_grad
    assert fast.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(fast, plain.detach(), rtol=1e-12, atol=1e-12)


def test_unknown_similarity_raises():
    with pytest.raises(ValueError, match="unknown similarity"):
        cost_volume(*sweep(S=1), similarity="ncc")


@pytest.mark.parametrize("similarity", ["agc", "variance"])
@pytest.mark.parametrize("B,D,chunk,threads", [(1, 12, None, 4), (1, 7, 7, 4), (2, 9, 6, 4), (1, 8, 3, 2)])
def test_plane_blocks_give_the_same_volume(similarity, B, D, chunk, threads):
    """Warping a chunk's planes in blocks as a batch (grid_sample's threads) changes no value.

    Bit-identical: the same samples, products and sums; the blocks are put back in plane order.
    Cases: blocks of a chunk (12 planes, chunk 3 -> 3 blocks of 1), a prime chunk (one block),
    a batch of two (2 threads each: blocks of 3), and a remainder chunk (3, 3, 2 planes).
    """
    args = list(sweep(B=B, S=2, D=D))
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with torch.no_grad():
            split = cost_volume(*args, similarity=similarity, depth_chunk=chunk)
            chunks = cost_volume(*args, similarity=similarity, depth_chunk=chunk, as_chunks=True)
            plain = cost_volume(*args, similarity=similarity, depth_chunk=chunk,
                                options=InferenceOptions(plane_blocks=False))
    finally:
        torch.set_num_threads(old)
    assert split.is_contiguous(memory_format=torch.channels_last_3d)
    assert torch.equal(split, plain)
    assert torch.equal(torch.cat(chunks, dim=2), plain)


def test_plane_blocks_divide_the_planes_and_use_the_threads():
    cpu = torch.device("cpu")
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(4)
        assert plane_blocks(48, 1, cpu) == 4
        assert plane_blocks(6, 1, cpu) == 3       # 4 does not divide 6
        assert plane_blocks(7, 1, cpu) == 1       # prime: one block
        assert plane_blocks(48, 2, cpu) == 2      # two threads per batch element
        assert plane_blocks(48, 4, cpu) == 1
        assert plane_blocks(2, 1, cpu) == 2
        assert plane_blocks(48, 1, torch.device("meta")) == 1   # not the CPU: no blocks
    finally:
        torch.set_num_threads(old)


def test_sampling_layout_changes_no_value():
    """The sources sampled in channels-last layout or in the plain one: the same volume, bit for bit
    (float64: grid_sample's path for both similarities)."""
    args = sweep(B=1, S=2, D=6)
    with torch.no_grad():
        for similarity in ("agc", "variance"):
            opts = InferenceOptions()
            a = cost_volume(*args, similarity=similarity, options=opts)
            b = cost_volume(*args, similarity=similarity,
                            options=dataclasses.replace(opts, channels_last_sampling=False))
            assert torch.equal(a, b)


def test_cost_volume_as_chunks_concatenates_to_the_volume():
    g = torch.Generator().manual_seed(0)
    ref, srcs = torch.rand(1, 32, 6, 8, generator=g), torch.rand(1, 2, 32, 6, 8, generator=g)
    K = torch.tensor([[8.0, 0, 4], [0, 8.0, 3], [0, 0, 1]]).expand(1, 3, 3, 3)
    R = torch.eye(3).expand(1, 3, 3, 3)
    t = torch.tensor([[[0.0, 0, 0], [-0.1, 0, 0], [0.1, 0, 0]]])
    depths = depth_hypotheses(torch.tensor([1.0]), torch.tensor([3.0]), 10, inverse=True)
    for sim in ("agc", "variance"):
        with torch.no_grad():
            whole = cost_volume(ref, srcs, K[:, 0], R[:, 0], t[:, 0], K[:, 1:], R[:, 1:], t[:, 1:], depths,
                                similarity=sim, depth_chunk=3)
            parts = cost_volume(ref, srcs, K[:, 0], R[:, 0], t[:, 0], K[:, 1:], R[:, 1:], t[:, 1:], depths,
                                similarity=sim, depth_chunk=3, as_chunks=True)
        assert [p.shape[2] for p in parts] == [3, 3, 3, 1]
        torch.testing.assert_close(torch.cat(parts, dim=2), whole, rtol=0, atol=0)
