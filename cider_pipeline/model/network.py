"""The CIDER network (Xu & Tao, AAAI 2020) and its ablation variants.

Layer numbering (see docs/MODEL.md for the full table):

* 1-8: 2D feature net (MVSNet layout with 3x3 kernels), 32 channels at 1/4
  resolution, weights shared by all views.
* cost volume: average group-wise correlation (G channels) or variance (32).
* 9-12: 3D residual block (C channels).
* 13-18: 3D U-Net 1; 19-24: 3D U-Net 2 (``cascade`` only).
* 25, 26, 27: output heads (1-channel cost volumes) after the residual block,
  U-Net 1 and U-Net 2. ``single`` has heads 25 and 26 (26 is its output).

No I/O happens here; see :mod:`.checkpoint` for saving/loading.
"""

from __future__ import annotations

import itertools
from typing import Optional, Union

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from .engine import agckernel
from .config import FEATURE_CHANNELS, ModelConfig
from .cost_volume import build_cost_volume
from .geometry import FEATURE_STRIDE, Number, depth_hypotheses, feature_intrinsics
from .regression import confidence_from_prob, regress_depth



class ConvBnReLU2d(nn.Sequential):
    """3x3 conv (no bias) + BatchNorm + ReLU."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__(nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class ConvBn3d(nn.Sequential):
    """3x3x3 conv (no bias) + BatchNorm, optional ReLU."""

    def __init__(self, cin: int, cout: int, stride: int = 1, relu: bool = True):
        layers = [nn.Conv3d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.BatchNorm3d(cout)]
        if relu:
            layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)


class DeconvBn3d(nn.Module):
    """3x3x3 transposed conv, stride 2 (no bias) + BatchNorm.

    The output size is given at call time (the size of the skip tensor), so
    odd D, H, W are handled exactly.
    """

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.deconv = nn.ConvTranspose3d(cin, cout, 3, stride=2, padding=1, bias=False)
        self.bn = nn.BatchNorm3d(cout)

    def forward(self, x: Tensor, size: torch.Size) -> Tensor:
        return self.bn(self.deconv(x, output_size=list(size)))

    def depth_slabs(self, x: Tensor, size: torch.Size, slab: int):
        """Yield ``(d0, d1, out[:, :, d0:d1])`` of :meth:`forward`, ``slab`` output planes at a time.

        Output plane o of a stride-2, padding-1, 3-tap transposed conv sums input planes
        ceil((o-1)/2) .. floor((o+1)/2); each slab convolves just those (eval mode only: the
        BatchNorm must act per channel, not on slab statistics).
        """
        D, Din = size[0], x.shape[2]
        slab = max(slab, 2 * _planes_for_fast_conv(x, x.shape[1], x.shape[3]))  # input planes: about slab / 2
        for d0, d1 in _slab_bounds(D, slab):
            i0, i1 = d0 // 2, min(Din, d1 // 2 + 1)
            # the local output starts at global plane 2*i0; output_padding 1 in depth gives 2 * (i1 - i0) planes
            out = self.bn(self._deconv(x[:, :, i0:i1], [2 * (i1 - i0), *size[1:]]))
            yield d0, d1, out[:, :, d0 - 2 * i0:d1 - 2 * i0]

    def _deconv(self, x: Tensor, size: list) -> Tensor:
        """``self.deconv(x, output_size=size)``; on the CPU in float32 as oneDNN's operator
        called directly, whose output keeps the input's channels-last-3D layout (ATen's returns
        it contiguous, so that every later sum with the channels-last skip is a strided one).

        oneDNN runs a stride-2 transposed convolution 2.3 x slower unless every output size is
        twice the input's (output_padding 1 everywhere): an odd size is computed one larger and
        cropped (the planes before the last do not depend on it)."""
        d = self.deconv
        if not (_onednn_fused(x) and x.is_contiguous(memory_format=torch.channels_last_3d)
                and d.output_padding == (0, 0, 0)):
            return d(x, output_size=size)
        extra = [o - ((i - 1) * st - 2 * p + dl * (k - 1) + 1)   # output_padding for the wanted size
                 for o, i, st, p, dl, k in zip(size, x.shape[2:], d.stride, d.padding, d.dilation, d.kernel_size)]
        if any(e < 0 or e >= max(st, dl) for e, st, dl in zip(extra, d.stride, d.dilation)):
            return d(x, output_size=size)              # let torch report the impossible size
        full = [max(st, dl) - 1 for st, dl in zip(d.stride, d.dilation)]
        out = _MKLDNN.deconv(x, d.weight, d.bias, list(d.padding), full, list(d.stride), list(d.dilation),
                             d.groups, "none", [], "")
        return out[:, :, :size[0], :size[1], :size[2]]

    def add_relu_into(self, x: Tensor, skip: Tensor, slab: int) -> Tensor:
        """Inference: ``skip = relu(skip + self(x, skip.shape[2:]))`` in place, ``slab`` output
        planes at a time (:meth:`depth_slabs`).  On the CPU in float32 with channels-last-3D
        tensors the sum and the ReLU take one pass over each slab (``agckernel.add_relu_rows``,
        where the kernel is built) instead of torch's two."""
        if PLANE_CONVS and isinstance(self.bn, nn.Identity) and agckernel.deconv_usable(self.deconv, x, skip.shape[2:]) \
                and skip.is_contiguous(memory_format=torch.channels_last_3d) and skip.dtype == x.dtype:
            # the compiled kernel: the transposed convolution summed into skip and rectified in one
            # pass per slab, no temporary (AVX-512 only)
            weights = agckernel.conv_weights(self.deconv)
            for b in range(x.shape[0]):
                src, dst = agckernel.plane_addresses(x, b), agckernel.plane_addresses(skip, b)
                for d0, d1 in _slab_bounds(skip.shape[2], slab):
                    agckernel.deconv_planes(src, dst, x.shape[2:], skip.shape[2:], x.shape[1], weights, d0, d1,
                                            relu=True, add=True)
            return skip
        for d0, d1, h in self.depth_slabs(x, skip.shape[2:], slab):
            dst = skip[:, :, d0:d1]
            if agckernel.LIB is not None and FUSED_OPS and _dense_rows(dst) and _dense_rows(h) \
                    and dst.dtype == h.dtype == torch.float32 and dst.device.type == h.device.type == "cpu":
                agckernel.add_relu_rows(_as_rows(dst), _as_rows(h))
            else:
                F.relu_(dst.add_(h))
        return skip


def _dense_rows(x: Tensor) -> bool:
    """Whether each row of a (B, C, D, H, W) tensor is W x C consecutive floats (channels-last
    3D; rows, planes and batch items at any stride)."""
    C, W = x.shape[1], x.shape[4]
    return (x.stride(1) == 1 or C == 1) and (x.stride(4) == C or W == 1)


def _as_rows(x: Tensor) -> Tensor:
    """A :func:`_dense_rows` tensor as (B, D, H, W C)."""
    B, C, D, H, W = x.shape
    return x.as_strided((B, D, H, W * C), (x.stride(0), x.stride(2), x.stride(3), 1))


class _MKLDNNOps:
    """oneDNN's fused convolutions as PyTorch exposes them (``torch.ops.mkldnn``), where present."""

    def __init__(self):
        try:
            self.conv = torch.ops.mkldnn._convolution_pointwise.default
            self.conv_add_ = torch.ops.mkldnn._convolution_pointwise_.binary
            self.deconv = torch.ops.mkldnn._convolution_transpose_pointwise.default
            self.available = torch.backends.mkldnn.is_available()
        except (AttributeError, RuntimeError):
            self.available = False


_MKLDNN = _MKLDNNOps()


class FeatureNet(nn.Module):
    """Layers 1-8: channels 8, 8, 16, 16, 16, 32, 32, 32; layers 3 and 6 stride 2.

    Layers 1-7 are 3x3 conv + BN + ReLU, layer 8 a plain 3x3 conv (with
    bias). Input (B, 3, H, W) -> (B, 32, ceil(H/4), ceil(W/4)).
    """

    def __init__(self):
        super().__init__()
        self.layers = nn.Sequential(
            ConvBnReLU2d(3, 8),            # 1
            ConvBnReLU2d(8, 8),            # 2
            ConvBnReLU2d(8, 16, stride=2),  # 3
            ConvBnReLU2d(16, 16),          # 4
            ConvBnReLU2d(16, 16),          # 5
            ConvBnReLU2d(16, 32, stride=2),  # 6
            ConvBnReLU2d(32, 32),          # 7
            nn.Conv2d(32, FEATURE_CHANNELS, 3, padding=1),  # 8
        )

    def forward(self, x: Tensor) -> Tensor:
        if x.device.type == "cpu" and not torch.is_grad_enabled():
            # oneDNN's CPU 2D convolutions run about 1.9 x faster on channels-last images (the
            # 3-channel first layers most: docs/BENCHMARKS.md); the values are the same
            x = x.contiguous(memory_format=torch.channels_last)
        return self.layers(x)


class ResidualBlock3D(nn.Module):
    """Layers 9-12 (GwcNet's dres0 + dres1).

    ``y10 = L10(L9(x))``, ``out = L12(L11(y10)) + y10`` (L12 has no ReLU, no
    ReLU after the sum, as in GwcNet).
    """

    def __init__(self, cin: int, c: int):
        super().__init__()
        self.conv9 = ConvBn3d(cin, c)
        self.conv10 = ConvBn3d(c, c)
        self.conv11 = ConvBn3d(c, c)
        self.conv12 = ConvBn3d(c, c, relu=False)

    def forward(self, x: Tensor) -> Tensor:
        y = self.conv10(self.conv9(x))
        return self.conv12(self.conv11(y)).add_(y)      # in place: the sum's backward needs no input

    def streamed(self, holder: list, slab: int) -> Tensor:
        """Inference: :meth:`forward` on the tensor in ``holder`` (emptied), in depth slabs.

        ``holder`` holds the cost volume as a tensor or as a list of depth chunks (see
        ``build_cost_volume(as_chunks=True)``).  Layers 9-10 run slab by slab into the output,
        freeing each chunk of the input once no slab needs it; layers 11-12 run slab by slab
        with layer 12 added into the same tensor (on the CPU in float32 as oneDNN's in-place
        sum).  The working memory is one C-channel volume plus a chunk of the input plus a few
        slabs.
        """
        x = _Planes(holder.pop())      # the cost volume's chunks are freed as the slabs pass them
        if self._kernel_usable(x):
            return self._streamed_by_planes(x, slab)
        B, _, D, H, W = x.shape
        # torch.empty only reserves: y's pages are touched slab by slab while x's chunks are freed
        y = torch.empty((B, self.conv10[0].out_channels, D, H, W), dtype=x.dtype,
                        device=x.device, memory_format=x.memory_format)
        for d0, d1, h in _depth_slabs((self.conv9, self.conv10), x, slab):
            y[:, :, d0:d1] = h
        del x, h
        # layer 11 of a slab reads y two planes beyond it: a slab's sum is written only after
        # layer 11 of the next slab has run
        pending = None
        for d0, d1 in _slab_bounds(D, max(slab, _planes_for_fast_conv(y, y.shape[1], H))):
            a, b = max(0, d0 - 1), min(D, d1 + 1)
            h11 = _conv_planes(self.conv11, y, 0, a, b, D)
            if pending is not None:
                self._add_layer12(y, *pending)
            pending = (d0, d1, h11, a)
        self._add_layer12(y, *pending)
        return y

    def _add_layer12(self, y: Tensor, d0: int, d1: int, h11: Tensor, a: int) -> None:
        _conv_planes(self.conv12, h11, a, d0, d1, y.shape[2], into=y[:, :, d0:d1])

    def _layers(self) -> tuple:
        return self.conv9, self.conv10, self.conv11, self.conv12

    def _kernel_usable(self, x: "_Planes") -> bool:
        """Whether :meth:`streamed` runs on the compiled kernel for ``x`` (see
        :meth:`_streamed_by_planes`): BatchNorm folded, every chunk channels-last 3D."""
        if not (PLANE_CONVS and all(_folded_relu(layer) is not None for layer in self._layers())):
            return False
        y = x.chunks[0].new_empty((1, self.conv10[0].out_channels, 1, 1, 1))     # layers 10-12 read y
        return all(agckernel.conv_usable(self.conv9[0], ch) for ch in x.chunks) \
            and all(agckernel.conv_usable(layer[0], y) for layer in self._layers()[1:])

    def _streamed_by_planes(self, x: "_Planes", step: int) -> Tensor:
        """:meth:`streamed` on the compiled kernel (``agckernel.conv_planes``), plane by plane.

        Layer 9 writes into a ring of ``step + 2`` planes, layer 10 reads it and writes its
        planes straight into the output ``y``; layer 11 reads ``y`` into the ring and layer 12
        adds into ``y`` in place, each ``step`` planes after layer 11 has read them.  No plane
        is computed twice (the slabs of the oneDNN path compute each layer's edge planes again)
        and nothing is copied."""
        B, cin, D, H, W = x.shape
        c = self.conv10[0].out_channels
        y = torch.empty((B, c, D, H, W), dtype=x.dtype, device=x.device, memory_format=torch.channels_last_3d)
        bounds = _slab_bounds(D, step)
        ring = torch.empty((1, c, max(d1 - d0 for d0, d1 in bounds) + 2, H, W), dtype=x.dtype, device=x.device,
                           memory_format=torch.channels_last_3d)
        slots = agckernel.plane_addresses(ring)
        ring_at = [slots[p % len(slots)] for p in range(D)]       # plane p in slot p mod the ring's size
        weights = [agckernel.conv_weights(layer[0]) for layer in self._layers()]
        relu = [_folded_relu(layer) for layer in self._layers()]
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


class UNet3D(nn.Module):
    """Six-layer 3D U-Net / hourglass (layers 13-18, resp. 19-24).

    ``c1 = L1(x)`` (stride 2), ``c2 = L2(c1)``, ``c3 = L3(c2)`` (stride 2),
    ``c4 = L4(c3)``, ``c5 = relu(L5(c4) + c2)`` (deconv), ``out = relu(L6(c5)
    + x)`` (deconv). Works for any D, H, W >= 1.
    """

    def __init__(self, c: int, c1: int, c2: int):
        super().__init__()
        self.conv1 = ConvBn3d(c, c1, stride=2)
        self.conv2 = ConvBn3d(c1, c1)
        self.conv3 = ConvBn3d(c1, c2, stride=2)
        self.conv4 = ConvBn3d(c2, c2)
        self.conv5 = DeconvBn3d(c2, c1)
        self.conv6 = DeconvBn3d(c1, c)

    def forward(self, x: Tensor) -> Tensor:
        c2 = self.conv2(self.conv1(x))
        c4 = self.conv4(self.conv3(c2))
        # in place on the fresh deconv + BN outputs (their backward does not need them)
        c5 = F.relu_(self.conv5(c4, c2.shape[2:]).add_(c2))
        del c2, c4
        return F.relu_(self.conv6(c5, x.shape[2:]).add_(x))

    def streamed(self, x: Tensor, slab: int) -> Tensor:
        """Inference: :meth:`forward` with both transposed layers run in depth slabs, each
        slab's sum written into the skip tensor in place (layer 5's into ``c2``, so that no
        second half-resolution volume is alive beside it; layer 6's into ``x``, which is
        overwritten and returned)."""
        c2 = _conv(self.conv2, _conv(self.conv1, x))
        c4 = _conv(self.conv4, _conv(self.conv3, c2))
        self.conv5.add_relu_into(c4, c2, max(2, slab // 2))   # reads c4 only: c2 may change
        c5 = c2
        del c2, c4
        return self.conv6.add_relu_into(c5, x, slab)


class CostRegularization(nn.Module):
    """Residual block, 1 or 2 cascaded U-Nets and one head after each stage.

    Each head (layers 25-27) is a 3x3x3 conv to 1 channel (no BN/ReLU/bias;
    a bias would cancel in the softmax).
    """

    def __init__(self, cin: int, c: int, unet_channels: tuple[int, int], num_unets: int):
        super().__init__()
        self.res = ResidualBlock3D(cin, c)
        self.unets = nn.ModuleList(UNet3D(c, *unet_channels) for _ in range(num_unets))
        self.heads = nn.ModuleList(nn.Conv3d(c, 1, 3, padding=1, bias=False) for _ in range(num_unets + 1))
        #: depth planes per slab of the streamed inference path (None: :func:`default_depth_slab`;
        #: 0: no streaming, the whole volume layer by layer as in training)
        self.depth_slab: Optional[int] = None

    def streams(self) -> bool:
        """Whether :meth:`forward` takes the streamed inference path now (eval mode, no gradients)."""
        return not self.training and not torch.is_grad_enabled() and self.depth_slab != 0

    def forward(self, cost: Union[Tensor, list], all_heads: bool = True) -> list[Tensor]:
        """(B, Cin, D, H, W) -> list of (B, D, H, W) logits, one per head (or only the last).

        ``cost`` may be handed over in a one-element list, which is emptied: in inference the
        volume is then freed as the residual block reads it.  The list's element may itself be
        a list of depth chunks (``build_cost_volume(as_chunks=True)``), freed one by one.  In
        eval mode without gradients the full-resolution layers run in depth slabs of
        :attr:`depth_slab` planes (:meth:`ResidualBlock3D.streamed`, :meth:`UNet3D.streamed`):
        the same values (``tests/model/test_model_network.py``), about 2.3 x less working
        memory (docs/BENCHMARKS.md).
        """
        if isinstance(cost, list) and len(cost) != 1:
            raise ValueError("a cost volume handed over in a list must be [volume] or [[chunk, chunk, ...]]")
        holder = cost if isinstance(cost, list) else [cost]
        cost = None
        if self.heads[-1].weight.is_contiguous(memory_format=torch.channels_last_3d) \
                and not self.heads[-1].weight.is_contiguous():               # see optimize.channels_last
            if isinstance(holder[0], list):
                holder.append([c.contiguous(memory_format=torch.channels_last_3d) for c in holder.pop()])
            else:
                holder[0] = holder[0].contiguous(memory_format=torch.channels_last_3d)
        if self.streams():
            slab = self.depth_slab or default_depth_slab(_Planes.depth_of(holder[0]))
            x = self.res.streamed(holder, slab)
            outs = []
            for i, unet in enumerate(self.unets):
                if all_heads:
                    outs.append(head_by_planes(self.heads[i], x))
                x = unet.streamed(x, slab)
            outs.append(head_by_planes(self.heads[-1], x))
            return outs
        x = holder.pop()
        x = self.res(torch.cat(x, dim=2) if isinstance(x, list) else x)
        outs = []
        for i, unet in enumerate(self.unets):
            if all_heads:
                outs.append(self.heads[i](x).squeeze(1))
            x = unet(x)
        outs.append(self.heads[-1](x).squeeze(1))
        return outs


#: run the 1-channel heads of the streamed inference as plane-wise 2D convolutions
#: (:func:`head_by_planes`); False: as the 3D convolutions they are
#: (``benchmarks/speed.py inference --no-plane-heads``)
PLANE_HEADS = True


def head_by_planes(head: nn.Conv3d, x: Tensor) -> Tensor:
    """``head(x).squeeze(1)`` for a 3x3x3, padding-1, stride-1 conv to one channel, on the CPU
    as one 2D convolution of all depth planes to three channels (one per depth tap) and a
    shifted sum of those: ``out[d] = Y[d-1, 0] + Y[d, 1] + Y[d+1, 2]``.

    oneDNN runs a 3D convolution to a single channel at a tenth of its usual rate; the 2D
    form about 2.7 x faster (docs/BENCHMARKS.md).  A channels-last-3D ``x`` is read in place
    (its planes are a channels-last 2D batch).  Equal to the 3D convolution up to float
    rounding (``tests/model/test_model_network.py``).

    Where the compiled kernel has its AVX-512 version (16 channels, float32, channels-last),
    that runs instead (``agckernel.head_conv``, about 1.7 x faster than the 2D form).
    """
    if not PLANE_HEADS or x.device.type != "cpu" or head.out_channels != 1 or head.bias is not None \
            or tuple(head.kernel_size) != (3, 3, 3) or tuple(head.padding) != (1, 1, 1) \
            or tuple(head.stride) != (1, 1, 1) or tuple(head.dilation) != (1, 1, 1) or head.groups != 1:
        return head(x).squeeze(1)
    if FUSED_OPS and agckernel.head_usable(x, head.weight):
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


def default_depth_slab(num_depths: int) -> int:
    """Depth planes per slab of the streamed inference: 1/16 of the volume, at least 8 planes
    (the first layer of a pair computes 2 planes beyond each slab, which its neighbours compute
    again)."""
    return max(8, -(-num_depths // 16))


#: PyTorch's CPU convolution uses oneDNN only when batch x channels x the first two spatial sizes
#: of the input exceed this (``use_mkldnn`` in ATen's Convolution.cpp); below it a much slower
#: native kernel runs (6 x on a 10-plane slab).  Slabs are made at least this large on the CPU.
_MKLDNN_MIN_ELEMENTS = 20480


def _planes_for_fast_conv(x: Tensor, channels: int, rows: int) -> int:
    """Fewest input depth planes for which a CPU convolution of ``x``'s slabs runs in oneDNN."""
    if x.device.type != "cpu":
        return 1
    return _MKLDNN_MIN_ELEMENTS // (x.shape[0] * channels * rows) + 1


def _slab_bounds(D: int, slab: int) -> list[tuple[int, int]]:
    """[d0, d1) of consecutive slabs of ``slab`` planes; a shorter remainder joins the last one."""
    bounds = [(d0, min(D, d0 + slab)) for d0 in range(0, D, slab)]
    if len(bounds) > 1 and bounds[-1][1] - bounds[-1][0] < slab:
        bounds[-2:] = [(bounds[-2][0], D)]
    return bounds


def _memory_format(x: Tensor) -> torch.memory_format:
    return torch.channels_last_3d if x.is_contiguous(memory_format=torch.channels_last_3d) \
        and not x.is_contiguous() else torch.contiguous_format


class _Planes:
    """A (B, C, D, H, W) volume held as consecutive depth chunks, each dropped once released."""

    def __init__(self, chunks: Union[Tensor, list]):
        self.chunks = [chunks] if torch.is_tensor(chunks) else list(chunks)
        first = self.chunks[0]
        self.ends = list(itertools.accumulate(c.shape[2] for c in self.chunks))
        self.shape = (*first.shape[:2], self.ends[-1], *first.shape[3:])
        self.dtype, self.device, self.memory_format = first.dtype, first.device, _memory_format(first)

    @staticmethod
    def depth_of(x: Union[Tensor, list]) -> int:
        return x.shape[2] if torch.is_tensor(x) else sum(c.shape[2] for c in x)

    def get(self, lo: int, hi: int) -> Tensor:
        """Planes [lo, hi): a view when they lie in one chunk, else a concatenation."""
        pieces, start = [], 0
        for c, end in zip(self.chunks, self.ends):
            if end > lo and start < hi:
                pieces.append(c[:, :, max(lo, start) - start:min(hi, end) - start])
            start = end
        return pieces[0] if len(pieces) == 1 else torch.cat(pieces, dim=2)

    def release_below(self, d: int) -> None:
        """Drop the chunks that end at or before plane ``d``."""
        for i, end in enumerate(self.ends):
            if end <= d:
                self.chunks[i] = None


def _folded_relu(layer: nn.Module) -> Optional[bool]:
    """For a :class:`ConvBn3d` (or a bare convolution) whose BatchNorm is folded (only a ReLU or
    nothing after the convolution): whether a ReLU follows; None if other modules follow."""
    rest = list(layer)[1:] if isinstance(layer, nn.Sequential) else []
    if not all(isinstance(m, (nn.Identity, nn.ReLU)) for m in rest):
        return None
    return any(isinstance(m, nn.ReLU) for m in rest)


def _conv(layer: nn.Module, x: Tensor, depth_pad: Optional[int] = None, into: Optional[Tensor] = None) -> Tensor:
    """``layer(x)`` for a :class:`ConvBn3d` (or a bare ``Conv3d``), with depth padding
    ``depth_pad`` instead of the convolution's own; with ``into``: ``into += layer(x)`` in place.

    On the CPU in float32, a convolution followed only by a ReLU or nothing (the BatchNorm
    folded by ``optimize.for_inference``) runs as oneDNN's fused operator: the ReLU, and the
    sum into ``into``, as post-ops of the convolution instead of passes of their own over the
    volume.  Otherwise the modules themselves run.
    """
    conv, rest = (layer[0], list(layer)[1:]) if isinstance(layer, nn.Sequential) else (layer, [])
    pad = list(conv.padding)
    if depth_pad is not None:
        pad[0] = depth_pad
    relu = _folded_relu(layer)
    if _onednn_fused(x) and isinstance(conv, nn.Conv3d) and relu is not None:
        args = (conv.weight, conv.bias, pad, list(conv.stride), list(conv.dilation), conv.groups)
        if into is not None and not relu and into.is_contiguous(memory_format=torch.channels_last_3d) \
                and x.is_contiguous(memory_format=torch.channels_last_3d):
            return _MKLDNN.conv_add_(into, x, *args, "add", 1.0, None, [], None)
        h = _MKLDNN.conv(x, *args, "relu" if relu else "none", [], "")
    else:
        h = F.conv3d(x, conv.weight, conv.bias, conv.stride, pad, conv.dilation, conv.groups)
        for m in rest:
            h = m(h)
    return h if into is None else into.add_(h)


#: the streamed path's convolutions on the CPU as oneDNN's fused operators (:func:`_conv`,
#: :meth:`DeconvBn3d._deconv`), its skip sums and heads in the compiled kernel where built;
#: False: the modules, with the ReLU and sums as passes of their own (``speed.py --no-fused-ops``)
FUSED_OPS = True


#: the residual block's convolutions and the U-Nets' transposed ones (with their skip sums) in the
#: streamed path on the compiled kernel, where it has its fast version for the CPU (AVX-512:
#: ``agckernel.conv_planes``, ``agckernel.deconv_planes``); False: as :data:`FUSED_OPS` says
#: (``speed.py --no-plane-convs``)
PLANE_CONVS = True


def _onednn_fused(x: Tensor) -> bool:
    """Whether the streamed path calls oneDNN's operators directly for ``x``."""
    return FUSED_OPS and _MKLDNN.available and x.device.type == "cpu" and x.dtype == torch.float32


def _conv_planes(layer: nn.Module, h: Tensor, h_lo: int, a: int, b: int, D: int,
                 into: Optional[Tensor] = None) -> Tensor:
    """Planes [a, b) of ``layer``'s output (a stride-1 3x3x3 convolution with zero padding 1,
    plus pointwise work) on a D-plane volume, from ``h`` holding its input's planes from
    ``h_lo``, at least [a - 1, b + 1) within [0, D).  Inside the volume the convolution runs
    without depth padding, on exactly the planes it needs; a slab at an end of the volume uses
    the zero padding there (and one extra plane at its other side)."""
    lo, hi = max(0, a - 1), min(D, b + 1)
    x = h[:, :, lo - h_lo:hi - h_lo]
    if 0 < a and b < D:
        return _conv(layer, x, depth_pad=0, into=into)
    out = _conv(layer, x, depth_pad=1)[:, :, a - lo:b - lo]   # output plane j is plane lo + j
    return out if into is None else into.add_(out)


def _depth_slabs(layers, x: Union[Tensor, _Planes], slab: int):
    """Yield ``(d0, d1, y[:, :, d0:d1])`` of ``y = layers[-1](...layers[0](x))``, slab by slab.

    Every layer is a stride-1 3x3x3 convolution with zero padding 1 (plus pointwise work), so
    planes [d0, d1) of the last layer need planes [d0 - 1, d1 + 1) of its input, and so on: a
    slab reads ``len(layers)`` planes of context on each side, and each layer computes just the
    planes the next one reads (:func:`_conv_planes`).  ``x`` may be a :class:`_Planes`, whose
    chunks are released as soon as no later slab reads them.
    """
    if torch.is_tensor(x):
        x = _Planes(x)
    D = x.shape[2]
    n = len(layers)
    if slab < n:
        raise ValueError(f"depth slab must be at least {n} planes, got {slab}")
    rows = x.shape[3]
    slab = max([slab] + [_planes_for_fast_conv(x, layer[0].in_channels, rows) for layer in layers])
    for d0, d1 in _slab_bounds(D, slab):
        lo, hi = max(0, d0 - n), min(D, d1 + n)
        x.release_below(lo)
        h, h_lo = x.get(lo, hi), lo
        for i, layer in enumerate(layers):
            k = n - 1 - i                          # planes of context the later layers still need
            a, b = max(0, d0 - k), min(D, d1 + k)
            h, h_lo = _conv_planes(layer, h, h_lo, a, b, D), a
        yield d0, d1, h


def _bounds(x: Union[Tensor, Number], B: int, dtype: torch.dtype, device: torch.device, name: str) -> Tensor:
    x = torch.as_tensor(x, dtype=dtype, device=device).reshape(-1)
    if x.numel() == 1:
        x = x.expand(B)
    if x.shape != (B,):
        raise ValueError(f"{name} must be of shape ({B},), got {tuple(x.shape)}")
    return x


def normalize_images(images: Tensor, eps: float = 1e-8) -> Tensor:
    """Per image and per channel ``(x - mean) / sqrt(var + eps)`` over H, W (population var)."""
    mean = images.mean(dim=(-2, -1), keepdim=True)
    var = images.var(dim=(-2, -1), keepdim=True, unbiased=False)
    return (images - mean) / torch.sqrt(var + eps)


class CIDER(nn.Module):
    """Correlation cost volume + Inverse DEpth Regression MVS network.

    ``CIDER(config)`` builds any of the ablation variants of
    :class:`~.config.ModelConfig` (see :data:`~.config.PRESETS`).
    """

    def __init__(self, config: Optional[ModelConfig] = None):
        super().__init__()
        self.config = config if config is not None else ModelConfig()
        cfg = self.config
        self.feature = FeatureNet()
        self.regularization = CostRegularization(cfg.cost_channels, cfg.base_channels, cfg.unet_channels,
                                                 num_unets=2 if cfg.filtering == "cascade" else 1)

    def cost_volume(self, images: Tensor, K: Tensor, R: Tensor, t: Tensor, depth_values: Tensor,
                    as_chunks: bool = False) -> Union[Tensor, list[Tensor]]:
        """Normalise the images, extract features and build the cost volume of view 0.

        Arguments as in :meth:`forward` (``K`` at image resolution, scaled
        here by 1/4 for the features) plus ``depth_values`` (B, D) or (B, D,
        h, w). Returns (B, G, D, h, w) for ``agc``, (B, 32, D, h, w) for
        ``variance`` (with ``as_chunks``: a list of consecutive depth chunks of it, see
        :func:`~.cost_volume.build_cost_volume`). No input validation (done by :meth:`forward`).
        """
        cfg = self.config
        p = next(self.parameters())
        dtype, device = p.dtype, p.device
        B, N, _, H, W = images.shape
        x = normalize_images(images.to(device=device, dtype=dtype)).reshape(B * N, 3, H, W)
        feats = self.feature(x)
        feats = feats.view(B, N, *feats.shape[1:])
        Kf = feature_intrinsics(K.to(device=device, dtype=dtype))
        R = R.to(device=device, dtype=dtype)
        t = t.to(device=device, dtype=dtype)
        return build_cost_volume(feats[:, 0], feats[:, 1:], Kf[:, 0], R[:, 0], t[:, 0],
                                 Kf[:, 1:], R[:, 1:], t[:, 1:], depth_values.to(device=device, dtype=dtype),
                                 similarity=cfg.similarity, groups=cfg.groups, as_chunks=as_chunks)

    def forward(self, images: Tensor, K: Tensor, R: Tensor, t: Tensor,
                depth_min: Union[Tensor, Number], depth_max: Union[Tensor, Number], num_depths: int,
                all_heads: Optional[bool] = None) -> dict:
        """Estimate the depth map of view 0 (the reference).

        Args:
            images: (B, N, 3, H, W) RGB in [0, 1], N >= 2; H and W must be
                multiples of 4 (any multiple of 4 works: the U-Nets handle odd
                sizes). The network normalises each image per channel itself.
            K: (B, N, 3, 3) intrinsics at IMAGE resolution (COLMAP pixel
                convention, see :mod:`.geometry`); scaled by 1/4 internally.
            R: (B, N, 3, 3), t: (B, N, 3) world-to-camera extrinsics.
            depth_min, depth_max: (B,) tensors (or scalars), 0 < min < max.
            num_depths: number of plane hypotheses D >= 2.
            all_heads: compute every head's depth (needed for the loss).
                Default: ``self.training``; in eval mode only the last head is
                evaluated.

        Returns:
            dict with, at feature resolution (H/4, W/4):
            ``'depth'`` (B, h, w) of the last head; ``'confidence'`` (B, h, w)
            (:func:`confidence_from_prob` of the last head); ``'ordinal'`` (B,
            h, w) sub-pixel ordinal ``k`` of the last head; ``'depths'`` list
            of per-head depth maps (all heads if ``all_heads``, else only the
            last); ``'prob'`` (B, D, h, w) last head's probability volume;
            ``'depth_values'`` (B, D) the hypotheses.
        """
        cfg = self.config
        if all_heads is None:
            all_heads = self.training
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, N, 3, H, W), got {tuple(images.shape)}")
        B, N, _, H, W = images.shape
        if N < 2:
            raise ValueError(f"need N >= 2 views (reference + sources), got N={N}")
        if H % FEATURE_STRIDE or W % FEATURE_STRIDE:
            raise ValueError(f"image size {H}x{W} must be a multiple of {FEATURE_STRIDE} (pad the input)")
        for name, m, shape in (("K", K, (B, N, 3, 3)), ("R", R, (B, N, 3, 3)), ("t", t, (B, N, 3))):
            if tuple(m.shape) != shape:
                raise ValueError(f"{name} must have shape {shape}, got {tuple(m.shape)}")
        if isinstance(num_depths, bool) or int(num_depths) != num_depths or num_depths < 2:
            raise ValueError(f"num_depths must be an integer >= 2, got {num_depths!r}")
        D = int(num_depths)

        p = next(self.parameters())
        dtype, device = p.dtype, p.device
        dmin = _bounds(depth_min, B, dtype, device, "depth_min")
        dmax = _bounds(depth_max, B, dtype, device, "depth_max")
        if bool((dmin <= 0).any()) or bool((dmax <= dmin).any()):
            raise ValueError("depth range must satisfy 0 < depth_min < depth_max")

        depth_values = depth_hypotheses(dmin, dmax, D, inverse=cfg.inverse)
        # handed over in a list: the regularisation frees the volume as it reads it
        cost = [self.cost_volume(images, K, R, t, depth_values, as_chunks=self.regularization.streams())]
        logits = self.regularization(cost, all_heads=all_heads)
        depths = []
        prob = k = None
        for lg in logits:
            prob = F.softmax(lg, dim=1)
            depth, k = regress_depth(prob, dmin, dmax, inverse=cfg.inverse)
            depths.append(depth)
        confidence = confidence_from_prob(prob, k)
        return {"depth": depths[-1], "confidence": confidence, "ordinal": k, "depths": depths,
                "prob": prob, "depth_values": depth_values}


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (BatchNorm affine weights included, buffers not)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)
