"""The cost regularisation in depth slabs: the same values as the modules' forward, a fraction of
its working memory.

:func:`regularization` runs the residual block (:func:`residual_block`), the U-Nets
(:func:`unet`) and the heads (:func:`~.ops.head_by_planes`) of a
:class:`~..network.CostRegularization` in eval mode: layers 9-10 slab by slab while the cost
volume's chunks are freed behind them, layers 11-12 added into the same tensor, each U-Net's
transposed layers summed into their skip tensors in place (:func:`deconv_add_relu`).  The
working memory is about one C-channel volume plus a few slabs (docs/BENCHMARKS.md); the values
are the modules' to float rounding (``tests/model/engine/test_engine_streamed.py``).  Where the
compiled kernel has its fast CPU version (AVX-512) and :attr:`~.InferenceOptions.plane_convs`,
the residual block and the transposed layers run on it plane by plane.
"""
from __future__ import annotations

import torch
import torch.nn as nn
from torch import Tensor

from . import agckernel, ops
from .options import InferenceOptions
from .slabs import Planes, conv_planes, default_depth_slab, depth_slabs, planes_for_fast_conv, slab_bounds


def regularization(reg: nn.Module, holder: list, all_heads: bool, options: InferenceOptions) -> list[Tensor]:
    """The logits of ``reg`` (a :class:`~..network.CostRegularization` in eval mode) for the cost
    volume in ``holder`` (a tensor or a list of depth chunks; the holder is emptied), in slabs of
    :attr:`~.InferenceOptions.depth_slab` planes: a list of (B, D, H, W), one per head (or only
    the last)."""
    slab = options.depth_slab or default_depth_slab(Planes.depth_of(holder[0]))
    x = residual_block(reg.res, holder, slab, options)
    outs = []
    for i, u in enumerate(reg.unets):
        if all_heads:
            outs.append(ops.head_by_planes(reg.heads[i], x, options))
        x = unet(u, x, slab, options)
    outs.append(ops.head_by_planes(reg.heads[-1], x, options))
    return outs


def residual_block(res: nn.Module, holder: list, slab: int, options: InferenceOptions) -> Tensor:
    """A :class:`~..network.ResidualBlock3D`'s forward on the tensor in ``holder`` (emptied), in
    depth slabs.

    ``holder`` holds the cost volume as a tensor or as a list of depth chunks.  Layers 9-10 run
    slab by slab into the output, freeing each chunk of the input once no slab needs it; layers
    11-12 run slab by slab with layer 12 added into the same tensor (on the CPU in float32 as
    oneDNN's in-place sum).  The working memory is one C-channel volume plus a chunk of the input
    plus a few slabs.
    """
    x = Planes(holder.pop())      # the cost volume's chunks are freed as the slabs pass them
    if _kernel_usable(res, x, options):
        return _residual_block_by_planes(res, x, slab)
    B, _, D, H, W = x.shape
    # torch.empty only reserves: y's pages are touched slab by slab while x's chunks are freed
    y = torch.empty((B, res.conv10[0].out_channels, D, H, W), dtype=x.dtype,
                    device=x.device, memory_format=x.memory_format)
    for d0, d1, h in depth_slabs((res.conv9, res.conv10), x, slab, options):
        y[:, :, d0:d1] = h
    del x, h
    # layer 11 of a slab reads y two planes beyond it: a slab's sum is written only after
    # layer 11 of the next slab has run
    pending = None
    for d0, d1 in slab_bounds(D, max(slab, planes_for_fast_conv(y, y.shape[1], H, options))):
        a, b = max(0, d0 - 1), min(D, d1 + 1)
        h11 = conv_planes(res.conv11, y, 0, a, b, D, options)
        if pending is not None:
            _add_layer12(res, y, *pending, options)
        pending = (d0, d1, h11, a)
    _add_layer12(res, y, *pending, options)
    return y


def _add_layer12(res: nn.Module, y: Tensor, d0: int, d1: int, h11: Tensor, a: int,
                 options: InferenceOptions) -> None:
    conv_planes(res.conv12, h11, a, d0, d1, y.shape[2], options, into=y[:, :, d0:d1])


def _layers(res: nn.Module) -> tuple:
    return res.conv9, res.conv10, res.conv11, res.conv12


def _kernel_usable(res: nn.Module, x: Planes, options: InferenceOptions) -> bool:
    """Whether :func:`residual_block` runs on the compiled kernel for ``x`` (see
    :func:`_residual_block_by_planes`): BatchNorm folded, every chunk channels-last 3D."""
    if not (options.plane_convs and all(ops.folded_relu(layer) is not None for layer in _layers(res))):
        return False
    y = x.chunks[0].new_empty((1, res.conv10[0].out_channels, 1, 1, 1))     # layers 10-12 read y
    return all(agckernel.conv_usable(res.conv9[0], ch) for ch in x.chunks) \
        and all(agckernel.conv_usable(layer[0], y) for layer in _layers(res)[1:])


def _residual_block_by_planes(res: nn.Module, x: Planes, step: int) -> Tensor:
    """:func:`residual_block` on the compiled kernel (``agckernel.conv_planes``), plane by plane.

    Layer 9 writes into a ring of ``step + 2`` planes, layer 10 reads it and writes its planes
    straight into the output ``y``; layer 11 reads ``y`` into the ring and layer 12 adds into
    ``y`` in place, each ``step`` planes after layer 11 has read them.  No plane is computed
    twice (the slabs of the oneDNN path compute each layer's edge planes again) and nothing is
    copied."""
    B, cin, D, H, W = x.shape
    c = res.conv10[0].out_channels
    y = torch.empty((B, c, D, H, W), dtype=x.dtype, device=x.device, memory_format=torch.channels_last_3d)
    bounds = slab_bounds(D, step)
    ring = torch.empty((1, c, max(d1 - d0 for d0, d1 in bounds) + 2, H, W), dtype=x.dtype, device=x.device,
                       memory_format=torch.channels_last_3d)
    slots = agckernel.plane_addresses(ring)
    ring_at = [slots[p % len(slots)] for p in range(D)]       # plane p in slot p mod the ring's size
    weights = [agckernel.conv_weights(layer[0]) for layer in _layers(res)]
    relu = [ops.folded_relu(layer) for layer in _layers(res)]
    for b in range(B):
        x_ptrs = [a for ch in x.chunks for a in agckernel.plane_addresses(ch, b)]
        y_at = agckernel.plane_addresses(y, b)
        for src, layers in ((x_ptrs, (0, 1)), (y_at, (2, 3))):
            i, j = layers
            done = 0                              # ring planes computed so far
            for d0, d1 in bounds:
                hi = min(D, d1 + 1)               # the next layer's planes [d0, d1) read [d0 - 1, d1]
                agckernel.conv_planes(src, ring_at, H, W, cin if i == 0 else c, weights[i], done, hi,
                                      relu=relu[i])
                done = hi
                if i == 0 and b == B - 1:
                    x.release_below(hi - 1)       # layer 9's later planes read from plane hi - 1 on
                agckernel.conv_planes(ring_at, y_at, H, W, c, weights[j], d0, d1, relu=relu[j], add=j == 3)
    return y


def unet(u: nn.Module, x: Tensor, slab: int, options: InferenceOptions) -> Tensor:
    """A :class:`~..network.UNet3D`'s forward with both transposed layers run in depth slabs, each
    slab's sum written into the skip tensor in place (layer 5's into ``c2``, so that no second
    half-resolution volume is alive beside it; layer 6's into ``x``, which is overwritten and
    returned)."""
    c2 = ops.conv(u.conv2, ops.conv(u.conv1, x, options), options)
    c4 = ops.conv(u.conv4, ops.conv(u.conv3, c2, options), options)
    deconv_add_relu(u.conv5, c4, c2, max(2, slab // 2), options)   # reads c4 only: c2 may change
    c5 = c2
    del c2, c4
    return deconv_add_relu(u.conv6, c5, x, slab, options)


def deconv_add_relu(layer: nn.Module, x: Tensor, skip: Tensor, slab: int, options: InferenceOptions) -> Tensor:
    """``skip = relu(skip + layer(x, skip.shape[2:]))`` in place for a
    :class:`~..network.DeconvBn3d` in eval mode, ``slab`` output planes at a time
    (:func:`deconv_slabs`), each slab's sum and ReLU by :func:`~.ops.add_relu_`.  On the compiled
    kernel where :attr:`~.InferenceOptions.plane_convs` and the kernel allow: the transposed
    convolution summed into ``skip`` and rectified in one pass per slab, no temporary."""
    if options.plane_convs and isinstance(layer.bn, nn.Identity) \
            and agckernel.deconv_usable(layer.deconv, x, skip.shape[2:]) \
            and skip.is_contiguous(memory_format=torch.channels_last_3d) and skip.dtype == x.dtype:
        weights = agckernel.conv_weights(layer.deconv)
        for b in range(x.shape[0]):
            src, dst = agckernel.plane_addresses(x, b), agckernel.plane_addresses(skip, b)
            for d0, d1 in slab_bounds(skip.shape[2], slab):
                agckernel.deconv_planes(src, dst, x.shape[2:], skip.shape[2:], x.shape[1], weights, d0, d1,
                                        relu=True, add=True)
        return skip
    for d0, d1, h in deconv_slabs(layer, x, skip.shape[2:], slab, options):
        ops.add_relu_(skip[:, :, d0:d1], h, options)
    return skip


def deconv_slabs(layer: nn.Module, x: Tensor, size: torch.Size, slab: int, options: InferenceOptions):
    """Yield ``(d0, d1, out[:, :, d0:d1])`` of a :class:`~..network.DeconvBn3d`'s forward to
    spatial ``size``, ``slab`` output planes at a time.

    Output plane o of a stride-2, padding-1, 3-tap transposed conv sums input planes
    ceil((o-1)/2) .. floor((o+1)/2); each slab convolves just those (eval mode only: the
    BatchNorm must act per channel, not on slab statistics).
    """
    D, Din = size[0], x.shape[2]
    slab = max(slab, 2 * planes_for_fast_conv(x, x.shape[1], x.shape[3], options))  # input planes: about slab / 2
    for d0, d1 in slab_bounds(D, slab):
        i0, i1 = d0 // 2, min(Din, d1 // 2 + 1)
        # the local output starts at global plane 2*i0; output_padding 1 in depth gives 2 * (i1 - i0) planes
        out = layer.bn(ops.deconv(layer.deconv, x[:, :, i0:i1], [2 * (i1 - i0), *size[1:]], options))
        yield d0, d1, out[:, :, d0 - 2 * i0:d1 - 2 * i0]
