"""The cost volume of the inference path: no autograd, depth chunks, in-place accumulation.

:func:`cost_volume` gives the volume of :func:`~..cost_volume.build_cost_volume` (the same
values to float rounding: ``tests/model/engine/test_engine_volume.py``) in a fraction of its
working memory: the output is allocated once in channels-last-3D layout (what the regularisation
runs in, see :mod:`.optimize`) and filled a chunk of depth planes at a time, or handed over as
the list of those chunks so that the streamed regularisation can free them as it goes.  Where
the compiled AGC kernel takes the inputs (:func:`.agckernel.usable`), it computes the AGC volume
in one pass without warped temporaries.
"""
from __future__ import annotations

from typing import Optional, Sequence, Union

import torch
from torch import Tensor

from ..cost_volume import source_features
from ..geometry import homography_warp
from . import agckernel
from .options import InferenceOptions


def cost_volume(ref_feat: Tensor, src_feats: Union[Tensor, Sequence[Tensor]],
                K_ref: Tensor, R_ref: Tensor, t_ref: Tensor,
                K_src: Tensor, R_src: Tensor, t_src: Tensor, depths: Tensor,
                similarity: str = "agc", groups: int = 8, depth_chunk: Optional[int] = None,
                as_chunks: bool = False, options: InferenceOptions = InferenceOptions()) -> Union[Tensor, list[Tensor]]:
    """The plane-sweep cost volume of :func:`~..cost_volume.build_cost_volume` (arguments as
    there), without autograd.

    ``depth_chunk``: planes warped at a time (default :func:`default_depth_chunk`); with
    ``as_chunks`` the volume comes as the list of those consecutive depth chunks (dim 2), whose
    concatenation is the tensor otherwise returned.

    Per chunk one warped source (C channels) and, for the variance, two running sums of the
    chunk are alive, so the working memory beyond the output is about one output's size (AGC) or
    3/4 of it (variance, chunk D/4).
    """
    srcs = source_features(src_feats, K_src, R_src, t_src)
    if similarity not in ("agc", "variance"):
        raise ValueError(f"unknown similarity {similarity!r} (expected 'agc' or 'variance')")
    B, C, H, W = ref_feat.shape
    S = len(srcs)
    D = depths.shape[1]
    out_c = groups if similarity == "agc" else C
    if depth_chunk is None:
        depth_chunk = default_depth_chunk(D, C, out_c if similarity == "agc" else C // 4)

    def empty(planes):
        return torch.empty((B, out_c, planes, H, W), dtype=ref_feat.dtype, device=ref_feat.device,
                           memory_format=torch.channels_last_3d)

    if similarity == "agc" and agckernel.usable(ref_feat, srcs, depths, groups):
        # the compiled kernel: every plane in one pass, no warped temporary (not even a chunk's)
        spans = [(d0, min(D, d0 + depth_chunk)) for d0 in range(0, D, depth_chunk)] if as_chunks else [(0, D)]
        vols = agckernel.agc_volume(ref_feat, srcs, K_ref, R_ref, t_ref, K_src, R_src, t_src, depths, groups, spans)
        return vols if as_chunks else vols[0]
    out = None if as_chunks else empty(D)
    chunks = []
    ref_vol = ref_feat.unsqueeze(2)
    per = C // groups if similarity == "agc" else 1
    channels_last = options.channels_last_sampling
    if channels_last and ref_feat.device.type == "cpu":  # once, not per chunk
        srcs = [s.contiguous(memory_format=torch.channels_last) for s in srcs]
    for d0 in range(0, D, depth_chunk):
        d1 = min(D, d0 + depth_chunk)
        dep = depths[:, d0:d1]
        # the chunk's planes in k blocks, warped as a batch of B k (block-major per batch
        # element): grid_sample's CPU kernel runs one thread per batch element (plane_blocks)
        k = plane_blocks(d1 - d0, B, ref_feat.device) if options.plane_blocks else 1
        Dk = (d1 - d0) // k
        ref_k = ref_vol.repeat_interleave(k, dim=0) if B > 1 and k > 1 else ref_vol
        if similarity == "agc":
            acc = None
            for s in range(S):
                warped = _warp_blocks(srcs[s], K_ref, R_ref, t_ref, K_src[:, s], R_src[:, s], t_src[:, s],
                                      dep, (H, W), k, channels_last)      # (B k, C, Dk, H, W)
                warped.mul_(ref_k)
                corr = warped.view(B * k, groups, per, Dk, H, W).sum(dim=2)
                del warped
                if acc is None:
                    acc = corr
                else:
                    acc.add_(corr)
                del corr
            acc.div_(per).div_(S)
        else:
            vol_sum = ref_k.expand(B * k, C, Dk, H, W).clone()
            acc = vol_sum * vol_sum                                       # the sum of squares
            for s in range(S):
                warped = _warp_blocks(srcs[s], K_ref, R_ref, t_ref, K_src[:, s], R_src[:, s], t_src[:, s],
                                      dep, (H, W), k, channels_last)
                vol_sum.add_(warped)
                acc.addcmul_(warped, warped)
                del warped
            n = S + 1
            vol_sum.div_(n)
            acc.div_(n).sub_(vol_sum.mul_(vol_sum))
            del vol_sum
        # (B k, c, Dk, H, W) -> planes [d0, d1) of (B, c, D, H, W): block j holds d0 + j Dk ...
        blocks = acc.view(B, k, out_c, Dk, H, W).transpose(1, 2)
        if as_chunks:
            chunk = empty(d1 - d0)
            chunk.view(B, out_c, k, Dk, H, W).copy_(blocks)
            chunks.append(chunk)
        else:
            out[:, :, d0:d1].view(B, out_c, k, Dk, H, W).copy_(blocks)
        del acc, blocks
    return chunks if as_chunks else out


def default_depth_chunk(num_depths: int, channels: int, out_channels: int) -> int:
    """Planes warped at a time: the chunk's warped volume is at most the output's size."""
    return max(1, min(num_depths, (num_depths * out_channels) // channels))


def plane_blocks(num_planes: int, batch: int, device: torch.device) -> int:
    """Blocks the inference path splits a chunk's depth planes into, warped as one batch.

    PyTorch's CPU ``grid_sample`` parallelises over the batch only, so a batch of one runs on
    one thread: with the planes in ``k`` blocks (``k`` dividing them, at most the threads per
    batch element) every thread samples a block (the gain: docs/BENCHMARKS.md).  The same
    samples, so the same values.
    """
    if device.type != "cpu":
        return 1
    k = max(1, min(num_planes, torch.get_num_threads() // max(1, batch)))
    while num_planes % k:
        k -= 1
    return k


def _warp_blocks(src, K_ref, R_ref, t_ref, K_src, R_src, t_src, dep, hw, k, channels_last):
    """:func:`homography_warp` of ``dep`` (B, Dc) with the planes in ``k`` blocks as a batch of
    B k (block-major within each batch element): (B k, C, Dc / k, H, W)."""
    if k == 1:
        return homography_warp(src, K_ref, R_ref, t_ref, K_src, R_src, t_src, dep, out_hw=hw,
                               channels_last=channels_last)

    def rep(m):
        return m.repeat_interleave(k, dim=0)

    # a batch of one as a stride-0 expansion (homography_warp makes its own channels-last copy)
    src = src.expand(k, *src.shape[1:]) if src.shape[0] == 1 else rep(src)
    return homography_warp(src, rep(K_ref), rep(R_ref), rep(t_ref), rep(K_src), rep(R_src), rep(t_src),
                           dep.reshape(-1, dep.shape[1] // k), out_hw=hw, channels_last=channels_last)
