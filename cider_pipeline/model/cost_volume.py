"""Cost volume construction: average group-wise correlation and variance.

Both metrics are accumulated source view by source view, so at most one
warped source volume (B, C, D, H, W) is alive at a time (plus the running
sums), never the stack of all N-1 warped volumes.
"""

from __future__ import annotations

from typing import Optional, Sequence, Union

import torch
from torch import Tensor

from .engine import agckernel
from . import geometry as _geometry
from .geometry import homography_warp


def group_correlation(ref_feat: Tensor, warped: Tensor, groups: int) -> Tensor:
    """Group-wise correlation of a reference map with one warped source volume.

    Args:
        ref_feat: (B, C, H, W) reference features.
        warped: (B, C, D, H, W) source features warped onto the reference planes.
        groups: number of groups G (must divide C).

    Returns:
        (B, G, D, H, W): per group the inner product of the C/G channels
        divided by C/G (i.e. the mean over the group's channels).
    """
    B, C, D, H, W = warped.shape
    if ref_feat.shape != (B, C, H, W):
        raise ValueError(f"ref_feat {tuple(ref_feat.shape)} does not match warped {tuple(warped.shape)}")
    if C % groups != 0:
        raise ValueError(f"groups={groups} must divide the channel count {C}")
    prod = ref_feat.unsqueeze(2) * warped
    return prod.view(B, groups, C // groups, D, H, W).mean(dim=2)


def build_cost_volume(ref_feat: Tensor, src_feats: Union[Tensor, Sequence[Tensor]],
                      K_ref: Tensor, R_ref: Tensor, t_ref: Tensor,
                      K_src: Tensor, R_src: Tensor, t_src: Tensor, depths: Tensor,
                      similarity: str = "agc", groups: int = 8, depth_chunk: Optional[int] = None,
                      as_chunks: bool = False) -> Union[Tensor, list[Tensor]]:
    """Plane-sweep cost volume of the reference view.

    Args:
        ref_feat: (B, C, H, W) reference features.
        src_feats: (B, S, C, Hs, Ws) tensor or a sequence of S (B, C, Hs, Ws)
            tensors (S = N - 1 >= 1 source views).
        K_ref, R_ref, t_ref: (B, 3, 3), (B, 3, 3), (B, 3) reference camera
            (K at the feature resolution; see :mod:`.geometry` for the
            convention).
        K_src, R_src, t_src: (B, S, 3, 3), (B, S, 3, 3), (B, S, 3) source cameras.
        depths: (B, D) or (B, D, H, W) hypotheses.
        similarity: ``'agc'``: mean over the S sources of
            :func:`group_correlation` -> (B, G, D, H, W); ``'variance'``:
            population variance (divide by N) over the N = S + 1 feature
            volumes (the reference volume is the reference map repeated
            along D) -> (B, C, D, H, W), computed as E[x^2] - E[x]^2 from
            running sums.
        groups: G for ``'agc'``.
        depth_chunk: planes warped at a time on the no-gradient path (default
            :func:`default_depth_chunk`).
        as_chunks: return the volume as a list of consecutive depth chunks
            (dim 2) instead of one tensor, so that a consumer can free the
            planes it is done with (the streamed inference of
            :class:`~.network.CostRegularization`).  Their concatenation is the
            tensor otherwise returned.

    Without gradients (inference) the volume is built by :func:`_cost_volume_lowmem`: planes
    in chunks, in-place accumulation, output in channels-last-3D layout; with gradients by
    the plain out-of-place code below.  Both give the same values (to float rounding:
    ``tests/model/test_model_cost_volume.py``).
    """
    if torch.is_tensor(src_feats):
        if src_feats.dim() != 5:
            raise ValueError(f"src_feats tensor must be (B, S, C, Hs, Ws), got {tuple(src_feats.shape)}")
        srcs = src_feats.unbind(1)
    else:
        srcs = list(src_feats)
    S = len(srcs)
    if S < 1:
        raise ValueError("at least one source view is needed")
    if K_src.shape[1] != S or R_src.shape[1] != S or t_src.shape[1] != S:
        raise ValueError(f"{S} source feature maps but cameras for {K_src.shape[1]}/{R_src.shape[1]}/{t_src.shape[1]}")
    H, W = ref_feat.shape[-2:]

    needs_grad = torch.is_grad_enabled() and (
        ref_feat.requires_grad or depths.requires_grad or any(x.requires_grad for x in srcs)
        or any(m.requires_grad for m in (K_ref, R_ref, t_ref, K_src, R_src, t_src)))
    if not needs_grad and similarity in ("agc", "variance"):
        return _cost_volume_lowmem(ref_feat, srcs, K_ref, R_ref, t_ref, K_src, R_src, t_src, depths,
                                   similarity, groups, depth_chunk, as_chunks)
    if as_chunks:
        return [build_cost_volume(ref_feat, srcs, K_ref, R_ref, t_ref, K_src, R_src, t_src, depths,
                                  similarity, groups)]

    if similarity == "agc":
        acc = None
        for s in range(S):
            warped = homography_warp(srcs[s], K_ref, R_ref, t_ref, K_src[:, s], R_src[:, s], t_src[:, s],
                                     depths, out_hw=(H, W))
            corr = group_correlation(ref_feat, warped, groups)
            del warped
            acc = corr if acc is None else acc + corr
        return acc / S

    if similarity == "variance":
        ref_vol = ref_feat.unsqueeze(2)                     # (B, C, 1, H, W), broadcast over D
        vol_sum = ref_vol
        vol_sq = ref_vol * ref_vol
        for s in range(S):
            warped = homography_warp(srcs[s], K_ref, R_ref, t_ref, K_src[:, s], R_src[:, s], t_src[:, s],
                                     depths, out_hw=(H, W))
            vol_sum = vol_sum + warped
            vol_sq = vol_sq + warped * warped
            del warped
        n = S + 1
        mean = vol_sum / n
        return vol_sq / n - mean * mean

    raise ValueError(f"unknown similarity {similarity!r} (expected 'agc' or 'variance')")


#: split each chunk's planes into blocks warped as a batch (:func:`plane_blocks`); False: one
#: batch element per view, as before (``benchmarks/speed.py inference --no-plane-blocks``)
PLANE_BLOCKS = True


def plane_blocks(num_planes: int, batch: int, device: torch.device) -> int:
    """Blocks the inference path splits a chunk's depth planes into, warped as one batch.

    PyTorch's CPU ``grid_sample`` parallelises over the batch only, so a batch of one runs on
    one thread: with the planes in ``k`` blocks (``k`` dividing them, at most the threads per
    batch element) every thread samples a block (docs/BENCHMARKS.md: 1.9 x on 2 threads).
    The same samples, so the same values.
    """
    if device.type != "cpu" or not PLANE_BLOCKS:
        return 1
    k = max(1, min(num_planes, torch.get_num_threads() // max(1, batch)))
    while num_planes % k:
        k -= 1
    return k


def _warp_blocks(src, K_ref, R_ref, t_ref, K_src, R_src, t_src, dep, hw, k):
    """:func:`homography_warp` of ``dep`` (B, Dc) with the planes in ``k`` blocks as a batch of
    B k (block-major within each batch element): (B k, C, Dc / k, H, W)."""
    if k == 1:
        return homography_warp(src, K_ref, R_ref, t_ref, K_src, R_src, t_src, dep, out_hw=hw)

    def rep(m):
        return m.repeat_interleave(k, dim=0)

    # a batch of one as a stride-0 expansion (homography_warp makes its own channels-last copy)
    src = src.expand(k, *src.shape[1:]) if src.shape[0] == 1 else rep(src)
    return homography_warp(src, rep(K_ref), rep(R_ref), rep(t_ref), rep(K_src), rep(R_src), rep(t_src),
                           dep.reshape(-1, dep.shape[1] // k), out_hw=hw)


def default_depth_chunk(num_depths: int, channels: int, out_channels: int) -> int:
    """Planes warped at a time: the chunk's warped volume is at most the output's size."""
    return max(1, min(num_depths, (num_depths * out_channels) // channels))


def _cost_volume_lowmem(ref_feat, srcs, K_ref, R_ref, t_ref, K_src, R_src, t_src, depths,
                        similarity, groups, depth_chunk, as_chunks=False):
    """The inference path of :func:`build_cost_volume` (no autograd).

    The output (B, G or C, D, H, W) is allocated once in channels-last-3D layout (what the
    regularisation runs in, see :mod:`.engine.optimize`) and filled ``depth_chunk`` planes at a
    time; per chunk one warped source (C channels) and, for the variance, two running sums
    of the chunk are alive, so the working memory beyond the output is about one output's
    size (AGC) or 3/4 of it (variance, chunk D/4).  Where the compiled AGC kernel takes the
    inputs (:func:`.agckernel.usable`: built, CPU, float32, plane depths), the AGC volume is
    computed by it in one pass, without the warped temporaries (the same values to float32
    rounding).
    """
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
    if _geometry.CHANNELS_LAST_SAMPLING and ref_feat.device.type == "cpu":  # once, not per chunk
        srcs = [s.contiguous(memory_format=torch.channels_last) for s in srcs]
    for d0 in range(0, D, depth_chunk):
        d1 = min(D, d0 + depth_chunk)
        dep = depths[:, d0:d1]
        # the chunk's planes in k blocks, warped as a batch of B k (block-major per batch
        # element): grid_sample's CPU kernel runs one thread per batch element (plane_blocks)
        k = plane_blocks(d1 - d0, B, ref_feat.device)
        Dk = (d1 - d0) // k
        ref_k = ref_vol.repeat_interleave(k, dim=0) if B > 1 and k > 1 else ref_vol
        if similarity == "agc":
            acc = None
            for s in range(S):
                warped = _warp_blocks(srcs[s], K_ref, R_ref, t_ref, K_src[:, s], R_src[:, s], t_src[:, s],
                                      dep, (H, W), k)                     # (B k, C, Dk, H, W)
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
                                      dep, (H, W), k)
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
