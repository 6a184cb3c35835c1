"""One layer of the streamed regularisation on the CPU: oneDNN's fused operators, the compiled
kernel's skip sums and heads, or the modules themselves.

On the CPU in float32, with :attr:`~.InferenceOptions.fused_ops`, a convolution followed only by
a ReLU or nothing (its BatchNorm folded by :func:`~.optimize.for_inference`) runs as oneDNN's
fused operator, the ReLU and a residual sum as post-ops instead of passes of their own
(:func:`conv`); a transposed convolution keeps its input's channels-last layout (:func:`deconv`);
a U-Net's skip sum and ReLU take one pass (:func:`add_relu_`).  Elsewhere the modules run.
The output heads run as plane-wise 2D convolutions or on the compiled kernel
(:func:`head_by_planes`).
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from . import agckernel
from .options import InferenceOptions


class MKLDNNOps:
    """oneDNN's fused convolutions as PyTorch exposes them (``torch.ops.mkldnn``), where present."""

    def __init__(self):
        try:
            self.conv = torch.ops.mkldnn._convolution_pointwise.default
            self.conv_add_ = torch.ops.mkldnn._convolution_pointwise_.binary
            self.deconv = torch.ops.mkldnn._convolution_transpose_pointwise.default
            self.available = torch.backends.mkldnn.is_available()
        except (AttributeError, RuntimeError):
            self.available = False


MKLDNN = MKLDNNOps()


def onednn_fused(x: Tensor, options: InferenceOptions) -> bool:
    """Whether the streamed path calls oneDNN's operators directly for ``x``."""
    return options.fused_ops and MKLDNN.available and x.device.type == "cpu" and x.dtype == torch.float32


def folded_relu(layer: nn.Module) -> Optional[bool]:
    """For a :class:`~..network.ConvBn3d` (or a bare convolution) whose BatchNorm is folded (only
    a ReLU or nothing after the convolution): whether a ReLU follows; None if other modules follow."""
    rest = list(layer)[1:] if isinstance(layer, nn.Sequential) else []
    if not all(isinstance(m, (nn.Identity, nn.ReLU)) for m in rest):
        return None
    return any(isinstance(m, nn.ReLU) for m in rest)


def conv(layer: nn.Module, x: Tensor, options: InferenceOptions, depth_pad: Optional[int] = None,
         into: Optional[Tensor] = None) -> Tensor:
    """``layer(x)`` for a :class:`~..network.ConvBn3d` (or a bare ``Conv3d``), with depth padding
    ``depth_pad`` instead of the convolution's own; with ``into``: ``into += layer(x)`` in place.

    As oneDNN's fused operator where :func:`onednn_fused` and :func:`folded_relu` allow (the sum
    into ``into`` as its in-place post-op where no ReLU follows and both are channels-last 3D);
    otherwise the modules themselves run.
    """
    c, rest = (layer[0], list(layer)[1:]) if isinstance(layer, nn.Sequential) else (layer, [])
    pad = list(c.padding)
    if depth_pad is not None:
        pad[0] = depth_pad
    relu = folded_relu(layer)
    if onednn_fused(x, options) and isinstance(c, nn.Conv3d) and relu is not None:
        args = (c.weight, c.bias, pad, list(c.stride), list(c.dilation), c.groups)
        if into is not None and not relu and into.is_contiguous(memory_format=torch.channels_last_3d) \
                and x.is_contiguous(memory_format=torch.channels_last_3d):
            return MKLDNN.conv_add_(into, x, *args, "add", 1.0, None, [], None)
        h = MKLDNN.conv(x, *args, "relu" if relu else "none", [], "")
    else:
        h = F.conv3d(x, c.weight, c.bias, c.stride, pad, c.dilation, c.groups)
        for m in rest:
            h = m(h)
    return h if into is None else into.add_(h)


def deconv(d: nn.ConvTranspose3d, x: Tensor, size: list, options: InferenceOptions) -> Tensor:
    """``d(x, output_size=size)``; where :func:`onednn_fused` allows and ``x`` is channels-last 3D,
    as oneDNN's operator called directly, whose output keeps that layout (ATen's returns it
    contiguous, so that every later sum with the channels-last skip is a strided one).

    oneDNN runs a stride-2 transposed convolution much slower unless every output size is twice
    the input's (output_padding 1 everywhere): an odd size is computed one larger and cropped
    (the planes before the last do not depend on it)."""
    if not (onednn_fused(x, options) and x.is_contiguous(memory_format=torch.channels_last_3d)
            and d.output_padding == (0, 0, 0)):
        return d(x, output_size=size)
    extra = [o - ((i - 1) * st - 2 * p + dl * (k - 1) + 1)   # output_padding for the wanted size
             for o, i, st, p, dl, k in zip(size, x.shape[2:], d.stride, d.padding, d.dilation, d.kernel_size)]
    if any(e < 0 or e >= max(st, dl) for e, st, dl in zip(extra, d.stride, d.dilation)):
        return d(x, output_size=size)              # let torch report the impossible size
    full = [max(st, dl) - 1 for st, dl in zip(d.stride, d.dilation)]
    out = MKLDNN.deconv(x, d.weight, d.bias, list(d.padding), full, list(d.stride), list(d.dilation),
                        d.groups, "none", [], "")
    return out[:, :, :size[0], :size[1], :size[2]]


def add_relu_(dst: Tensor, h: Tensor, options: InferenceOptions) -> None:
    """``dst = relu(dst + h)`` in place: on the CPU in float32 with channels-last-3D tensors in
    one pass (``agckernel.add_relu_rows``, with :attr:`~.InferenceOptions.fused_ops`, where the
    kernel is built) instead of torch's two."""
    if agckernel.LIB is not None and options.fused_ops and _dense_rows(dst) and _dense_rows(h) \
            and dst.dtype == h.dtype == torch.float32 and dst.device.type == h.device.type == "cpu":
        agckernel.add_relu_rows(_as_rows(dst), _as_rows(h))
    else:
        F.relu_(dst.add_(h))


def _dense_rows(x: Tensor) -> bool:
    """Whether each row of a (B, C, D, H, W) tensor is W x C consecutive floats (channels-last
    3D; rows, planes and batch items at any stride)."""
    C, W = x.shape[1], x.shape[4]
    return (x.stride(1) == 1 or C == 1) and (x.stride(4) == C or W == 1)


def _as_rows(x: Tensor) -> Tensor:
    """A :func:`_dense_rows` tensor as (B, D, H, W C)."""
    B, C, D, H, W = x.shape
    return x.as_strided((B, D, H, W * C), (x.stride(0), x.stride(2), x.stride(3), 1))


def head_by_planes(head: nn.Conv3d, x: Tensor, options: InferenceOptions) -> Tensor:
    """``head(x).squeeze(1)`` for a 3x3x3, padding-1, stride-1 conv to one channel, on the CPU
    (with :attr:`~.InferenceOptions.plane_heads`) as one 2D convolution of all depth planes to
    three channels (one per depth tap) and a shifted sum of those:
    ``out[d] = Y[d-1, 0] + Y[d, 1] + Y[d+1, 2]``.

    oneDNN runs a 3D convolution to a single channel at a fraction of its usual rate; the 2D
    form runs faster (docs/BENCHMARKS.md).  A channels-last-3D ``x`` is read in place (its
    planes are a channels-last 2D batch).  Equal to the 3D convolution up to float rounding
    (``tests/model/engine/test_engine_ops.py``).

    Where the compiled kernel has its AVX-512 version (16 channels, float32, channels-last),
    that runs instead (``agckernel.head_conv``, with :attr:`~.InferenceOptions.fused_ops`).
    """
    if not options.plane_heads or x.device.type != "cpu" or head.out_channels != 1 or head.bias is not None \
            or tuple(head.kernel_size) != (3, 3, 3) or tuple(head.padding) != (1, 1, 1) \
            or tuple(head.stride) != (1, 1, 1) or tuple(head.dilation) != (1, 1, 1) or head.groups != 1:
        return head(x).squeeze(1)
    if options.fused_ops and agckernel.head_usable(x, head.weight):
        return agckernel.head_conv(x, head.weight)
    B, C, D, H, W = x.shape
    w2 = head.weight[0].transpose(0, 1)              # (3 depth taps, C, 3, 3)
    if x.is_contiguous(memory_format=torch.channels_last_3d):
        w2 = w2.contiguous(memory_format=torch.channels_last)
    out = torch.empty((B, D, H, W), dtype=x.dtype, device=x.device)
    for b in range(B):
        y = F.conv2d(x[b].transpose(0, 1), w2, padding=1)  # (D, 3, H, W): the planes as a batch
        o = out[b]
        o.copy_(y[:, 1])
        if D > 1:
            o[1:].add_(y[:-1, 0])
            o[:-1].add_(y[1:, 2])
    return out
