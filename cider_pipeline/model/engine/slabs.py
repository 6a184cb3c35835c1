"""Depth slabs: a volume's convolutions run a few depth planes at a time.

The streamed regularisation (:mod:`.streamed`) never holds a layer's whole output beside its
input: it computes consecutive slabs of depth planes, each from just the input planes it reads
(:func:`conv_planes`, :func:`depth_slabs`), and drops the chunks of a volume handed over in
pieces once no later slab reads them (:class:`Planes`).
"""
from __future__ import annotations

import itertools
from typing import Optional, Union

import torch
import torch.nn as nn
from torch import Tensor

from . import ops
from .options import InferenceOptions

#: PyTorch's CPU convolution uses oneDNN only when batch x channels x the first two spatial sizes
#: of the input exceed this (``use_mkldnn`` in ATen's Convolution.cpp); below it a much slower
#: native kernel runs.  Slabs are made at least this large on the CPU.
MKLDNN_MIN_ELEMENTS = 20480


def default_depth_slab(num_depths: int) -> int:
    """Depth planes per slab of the streamed inference: 1/16 of the volume, at least 8 planes
    (the first layer of a pair computes 2 planes beyond each slab, which its neighbours compute
    again)."""
    return max(8, -(-num_depths // 16))


def planes_for_fast_conv(x: Tensor, channels: int, rows: int, options: InferenceOptions) -> int:
    """Fewest input depth planes for which a CPU convolution of ``x``'s slabs runs in oneDNN
    (1 off the CPU, or without :attr:`~.InferenceOptions.onednn_slabs`)."""
    if x.device.type != "cpu" or not options.onednn_slabs:
        return 1
    return MKLDNN_MIN_ELEMENTS // (x.shape[0] * channels * rows) + 1


def slab_bounds(D: int, slab: int) -> list[tuple[int, int]]:
    """[d0, d1) of consecutive slabs of ``slab`` planes; a shorter remainder joins the last one."""
    bounds = [(d0, min(D, d0 + slab)) for d0 in range(0, D, slab)]
    if len(bounds) > 1 and bounds[-1][1] - bounds[-1][0] < slab:
        bounds[-2:] = [(bounds[-2][0], D)]
    return bounds


def memory_format(x: Tensor) -> torch.memory_format:
    return torch.channels_last_3d if x.is_contiguous(memory_format=torch.channels_last_3d) \
        and not x.is_contiguous() else torch.contiguous_format


class Planes:
    """A (B, C, D, H, W) volume held as consecutive depth chunks, each dropped once released."""

    def __init__(self, chunks: Union[Tensor, list]):
        self.chunks = [chunks] if torch.is_tensor(chunks) else list(chunks)
        first = self.chunks[0]
        self.ends = list(itertools.accumulate(c.shape[2] for c in self.chunks))
        self.shape = (*first.shape[:2], self.ends[-1], *first.shape[3:])
        self.dtype, self.device, self.memory_format = first.dtype, first.device, memory_format(first)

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


def conv_planes(layer: nn.Module, h: Tensor, h_lo: int, a: int, b: int, D: int, options: InferenceOptions,
                into: Optional[Tensor] = None) -> Tensor:
    """Planes [a, b) of ``layer``'s output (a stride-1 3x3x3 convolution with zero padding 1,
    plus pointwise work) on a D-plane volume, from ``h`` holding its input's planes from
    ``h_lo``, at least [a - 1, b + 1) within [0, D).  Inside the volume the convolution runs
    without depth padding, on exactly the planes it needs; a slab at an end of the volume uses
    the zero padding there (and one extra plane at its other side)."""
    lo, hi = max(0, a - 1), min(D, b + 1)
    x = h[:, :, lo - h_lo:hi - h_lo]
    if 0 < a and b < D:
        return ops.conv(layer, x, options, depth_pad=0, into=into)
    out = ops.conv(layer, x, options, depth_pad=1)[:, :, a - lo:b - lo]   # output plane j is plane lo + j
    return out if into is None else into.add_(out)


def depth_slabs(layers, x: Union[Tensor, Planes], slab: int, options: InferenceOptions):
    """Yield ``(d0, d1, y[:, :, d0:d1])`` of ``y = layers[-1](...layers[0](x))``, slab by slab.

    Every layer is a stride-1 3x3x3 convolution with zero padding 1 (plus pointwise work), so
    planes [d0, d1) of the last layer need planes [d0 - 1, d1 + 1) of its input, and so on: a
    slab reads ``len(layers)`` planes of context on each side, and each layer computes just the
    planes the next one reads (:func:`conv_planes`).  ``x`` may be a :class:`Planes`, whose
    chunks are released as soon as no later slab reads them.
    """
    if torch.is_tensor(x):
        x = Planes(x)
    D = x.shape[2]
    n = len(layers)
    if slab < n:
        raise ValueError(f"depth slab must be at least {n} planes, got {slab}")
    rows = x.shape[3]
    slab = max([slab] + [planes_for_fast_conv(x, layer[0].in_channels, rows, options) for layer in layers])
    for d0, d1 in slab_bounds(D, slab):
        lo, hi = max(0, d0 - n), min(D, d1 + n)
        x.release_below(lo)
        h, h_lo = x.get(lo, hi), lo
        for i, layer in enumerate(layers):
            k = n - 1 - i                          # planes of context the later layers still need
            a, b = max(0, d0 - k), min(D, d1 + k)
            h, h_lo = conv_planes(layer, h, h_lo, a, b, D, options), a
        yield d0, d1, h
