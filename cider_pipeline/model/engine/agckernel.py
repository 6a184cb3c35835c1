"""The compiled kernels of the CPU inference path (``_agckernel.c``), loaded with ctypes, or None.

The AGC cost volume in one pass per plane and pixel instead of ``grid_sample``, a product and a
group sum per source: no warped (C, planes, H, W) temporary, faster than that path
(docs/BENCHMARKS.md), the same values to float32 rounding
(``tests/model/engine/test_engine_agckernel.py``).  Beside it the streamed regularisation's
kernels: the U-Nets' skip sum and ReLU (:func:`add_relu_rows`), the output heads
(:func:`head_conv`), the residual block's convolutions (:func:`conv_planes`) and the U-Nets'
transposed ones (:func:`deconv_planes`).  Built by ``setup.py`` as an optional extension
(:mod:`cider_pipeline.ckernel`); ``CIDER_AGC_KERNEL=0`` in the environment chooses the torch
paths even where it is built.
"""
from __future__ import annotations

import ctypes
from concurrent.futures import ThreadPoolExecutor
from typing import Sequence

import torch
from torch import Tensor

from ... import ckernel
from ..geometry import source_rays

VERSION = 3  # cider_agckernel_version() of the source beside this file
ENV = "CIDER_AGC_KERNEL"
MAX_CHANNELS = 256  # MAX_C there

_P, _I = ctypes.c_void_p, ctypes.c_int64


def load():
    lib = ckernel.load("cider_pipeline.model.engine._agckernel", "cider_agckernel_version", VERSION, ENV)
    if lib is not None:
        lib.cider_agc_volume.argtypes = [_P, _P, _I, _I, _I, _I, _I, _I, _I, _P, _P, _P, _I, _I, _P]
        lib.cider_agc_volume.restype = ctypes.c_int
        lib.cider_add_relu_rows.argtypes = [_P, _P, _I, _I, _I, _I, _I, _I, _I]
        lib.cider_add_relu_rows.restype = None
        lib.cider_agc_set_isa.argtypes = [ctypes.c_int]
        lib.cider_agc_set_isa.restype = ctypes.c_int
        lib.cider_head_fast.argtypes = [_I]
        lib.cider_head_fast.restype = ctypes.c_int
        lib.cider_head_conv.argtypes = [_P, _I, _I, _I, _I, _P, _P, _I, _I]
        lib.cider_head_conv.restype = ctypes.c_int
        lib.cider_conv_fast.argtypes = [_I]
        lib.cider_conv_fast.restype = ctypes.c_int
        lib.cider_conv3.argtypes = [_P, _I, _I, _I, _I, _I, _P, _P, _P, _I, _I, _I, _I, ctypes.c_int]
        lib.cider_conv3.restype = ctypes.c_int
        lib.cider_deconv3.argtypes = [_P, _I, _I, _I, _I, _I, _P, _P, _P, _I, _I, _I, _I, _I, _I, _I, ctypes.c_int]
        lib.cider_deconv3.restype = ctypes.c_int
    return lib


LIB = load()


def set_isa(best: bool) -> bool:
    """Whether the volume runs the kernel's AVX2 version (``best``: where built and the CPU has
    it; else the baseline x86-64 / portable one).  Both give the same bits (the tests compare
    them); returns whether AVX2 runs now."""
    return bool(LIB.cider_agc_set_isa(1 if best else 0)) if LIB is not None else False


def usable(ref_feat: Tensor, srcs: Sequence[Tensor], depths: Tensor, groups: int) -> bool:
    """Whether :func:`agc_volume` takes these inputs: the kernel built, float32 on the CPU,
    plane depths (B, D), sources of one size, at most ``MAX_CHANNELS`` channels."""
    C = ref_feat.shape[1]
    return (LIB is not None and ref_feat.device.type == "cpu" and ref_feat.dtype == torch.float32
            and depths.dim() == 2 and C <= MAX_CHANNELS and C % groups == 0
            and all(s.dtype == torch.float32 and s.device.type == "cpu" and s.shape == srcs[0].shape
                    for s in srcs))


def agc_volume(ref_feat: Tensor, srcs: Sequence[Tensor], K_ref: Tensor, R_ref: Tensor, t_ref: Tensor,
               K_src: Tensor, R_src: Tensor, t_src: Tensor, depths: Tensor, groups: int,
               chunks: Sequence[tuple[int, int]]) -> list[Tensor]:
    """The AGC volume's planes ``d0`` to ``d1 - 1`` for each ``(d0, d1)`` of ``chunks``, as
    channels-last-3D float32 tensors (B, G, d1 - d0, H, W): the mean over the sources of the
    group-wise correlations of ``cost_volume.group_correlation`` (arguments as
    ``build_cost_volume``'s; ``srcs`` a list of S (B, C, Hs, Ws)).  The rays and the reordered
    features are prepared once for all chunks; the planes run in ``torch.get_num_threads()``
    threads."""
    B, C, H, W = ref_feat.shape
    S, (Hs, Ws) = len(srcs), srcs[0].shape[-2:]
    dtype = ref_feat.dtype
    cams = [m.to(dtype) for m in (K_ref, R_ref, t_ref, K_src, R_src, t_src)]
    rays, trans = zip(*(source_rays(*cams[:3], cams[3][:, s], cams[4][:, s], cams[5][:, s], H, W)
                        for s in range(S)))
    rays = torch.stack(rays, 1).contiguous()             # (B, S, 3, H W)
    trans = torch.stack(trans, 1).contiguous()           # (B, S, 3)

    def group_minor(x):  # (B, C, h, w) -> (B, h, w, C / G, G): channel g C/G + j at j G + g
        return x.permute(0, 2, 3, 1).unflatten(-1, (groups, C // groups)).transpose(-1, -2).contiguous()

    ref_cl = group_minor(ref_feat)
    src_cl = [group_minor(s) for s in srcs]
    dep = depths.to(dtype).contiguous()
    ptrs = [(ctypes.c_void_p * S)(*[s[b].data_ptr() for s in src_cl]) for b in range(B)]
    threads = max(1, torch.get_num_threads())
    outs, tasks = [], []
    for d0, d1 in chunks:
        out = torch.empty((B, groups, d1 - d0, H, W), dtype=dtype, memory_format=torch.channels_last_3d)
        outs.append(out)
        n = min(threads, d1 - d0)
        tasks += [(out, b, d0, d0 + (d1 - d0) * i // n, d0 + (d1 - d0) * (i + 1) // n)
                  for b in range(B) for i in range(n)]

    def run(task):
        out, b, d0, a, e = task
        if e > a:
            # out[b] is (d1 - d0, H W, G) physically, from plane d0 of dep[b]
            rc = LIB.cider_agc_volume(ref_cl[b].data_ptr(), ptrs[b], S, Hs, Ws, H, W, C, groups,
                                      rays[b].data_ptr(), trans[b].data_ptr(), dep[b, d0:].data_ptr(),
                                      a - d0, e - d0, out[b].data_ptr())
            if rc != 0:
                raise ValueError(f"agc kernel: {C} channels in {groups} groups not supported")

    _run_all(run, tasks, threads)
    return outs


def _run_all(run, tasks: list, threads: int) -> None:
    """``run(task)`` for every task, in ``threads`` threads (ctypes releases the GIL) unless one."""
    if len(tasks) == 1:
        run(tasks[0])
    else:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            list(pool.map(run, tasks))


def add_relu_rows(dst: Tensor, src: Tensor) -> None:
    """``dst = relu(dst + src)`` in place, in one pass, for float32 CPU tensors of one shape
    (..., n0, n1, L) whose last dimension is dense (stride 1) in both: the rows of W x C floats of
    a slab of the U-Nets' channels-last skip tensors (``streamed.deconv_add_relu``).
    Leading dimensions loop in Python; ``n0`` is split over ``torch.get_num_threads()`` threads."""
    if LIB is None:
        raise RuntimeError("the compiled kernel is not loaded")
    if dst.shape != src.shape or dst.dim() < 3 or dst.dtype != torch.float32 or src.dtype != torch.float32 \
            or dst.device.type != "cpu" or src.device.type != "cpu" or dst.stride(-1) != 1 or src.stride(-1) != 1:
        raise ValueError("add_relu_rows: float32 CPU tensors of one shape, dense along the last dimension")
    if dst.dim() > 3:
        for d, s in zip(dst, src):          # views: the sums land in dst
            add_relu_rows(d, s)
        return
    n0, n1, L = dst.shape
    es = dst.element_size()
    _rows_in_threads(n0, lambda a, e: LIB.cider_add_relu_rows(
        dst.data_ptr() + a * dst.stride(0) * es, src.data_ptr() + a * src.stride(0) * es,
        e - a, n1, L, dst.stride(0), dst.stride(1), src.stride(0), src.stride(1)), "add_relu_rows failed")


def head_usable(x: Tensor, weight: Tensor) -> bool:
    """Whether :func:`head_conv` takes a head with ``weight`` (1, C, 3, 3, 3) on ``x``: the
    kernel built with its fast version for this CPU (AVX-512) and C, float32 on the CPU, ``x``
    channels-last 3D."""
    return (LIB is not None and x.device.type == "cpu" and x.dtype == torch.float32 and x.dim() == 5
            and weight.dtype == torch.float32 and tuple(weight.shape) == (1, x.shape[1], 3, 3, 3)
            and x.is_contiguous(memory_format=torch.channels_last_3d) and bool(LIB.cider_head_fast(x.shape[1])))


def head_conv(x: Tensor, weight: Tensor) -> Tensor:
    """``conv3d(x, weight, padding=1).squeeze(1)`` for an output head (one channel, no bias): x
    (B, C, D, H, W) channels-last 3D, weight (1, C, 3, 3, 3); returns (B, D, H, W).  The planes
    run in ``torch.get_num_threads()`` threads.  Equal to the convolution to float32 rounding
    (``tests/model/engine/test_engine_agckernel.py``)."""
    if not head_usable(x, weight):
        raise ValueError("head_conv: see head_usable")
    B, C, D, H, W = x.shape
    w = weight[0].permute(1, 2, 3, 0).contiguous()          # (3, 3, 3, C): depth, row, column taps
    out = torch.empty((B, D, H, W), dtype=x.dtype)
    for b in range(B):
        _rows_in_threads(D, lambda d0, d1: LIB.cider_head_conv(x[b].data_ptr(), D, H, W, C, w.data_ptr(),
                                                               out[b].data_ptr(), d0, d1), "head kernel failed")
    return out


def conv_usable(conv: torch.nn.Module, x: Tensor) -> bool:
    """Whether :func:`conv_planes` runs ``conv`` (a ``Conv3d``) on ``x``'s planes: the kernel
    built with its fast version for this CPU (AVX-512), a 3x3x3 stride-1 convolution with zero
    padding 1 to 16 or 32 channels, float32 on the CPU, ``x`` (B, C, D, H, W) channels-last 3D
    with C the convolution's input channels."""
    return (LIB is not None and isinstance(conv, torch.nn.Conv3d) and x.device.type == "cpu"
            and x.dtype == torch.float32 and conv.weight.dtype == torch.float32 and x.dim() == 5
            and x.is_contiguous(memory_format=torch.channels_last_3d)
            and tuple(conv.kernel_size) == (3, 3, 3) and tuple(conv.stride) == (1, 1, 1)
            and tuple(conv.padding) == (1, 1, 1) and tuple(conv.dilation) == (1, 1, 1) and conv.groups == 1
            and conv.padding_mode == "zeros" and conv.in_channels == x.shape[1]
            and bool(LIB.cider_conv_fast(conv.out_channels)))


def conv_weights(conv: torch.nn.Module) -> tuple[Tensor, Tensor | None]:
    """``conv``'s weight in the kernel's layout (27 taps, Cin, Cout) and its bias (or None);
    ``conv`` a ``Conv3d`` (weight (Cout, Cin, 3, 3, 3)) or a ``ConvTranspose3d`` ((Cin, Cout, ...))."""
    order = (2, 3, 4, 0, 1) if isinstance(conv, torch.nn.ConvTranspose3d) else (2, 3, 4, 1, 0)
    wt = conv.weight.detach().permute(*order).reshape(27, conv.in_channels, conv.out_channels).contiguous()
    bias = None if conv.bias is None else conv.bias.detach().contiguous()
    return wt, bias


def conv_planes(src: Sequence[int], dst: Sequence[int], H: int, W: int, cin: int, weights: tuple,
                d0: int, d1: int, relu: bool = False, add: bool = False) -> None:
    """Output planes ``d0`` to ``d1 - 1`` of a 3x3x3 convolution with zero padding 1 (weights
    from :func:`conv_weights`) over a volume of ``len(src)`` planes, plane p of the input at
    address ``src[p]`` and of the output at ``dst[p]``, each (H, W, C) float32 channels-last;
    with ``add`` the output is added into ``dst``'s planes, then with ``relu`` rectified.  The
    addresses of planes no output plane reads may be 0.  The rows run in
    ``torch.get_num_threads()`` threads.  Equal to the convolution to float32 rounding
    (``tests/model/engine/test_engine_agckernel.py``)."""
    wt, bias = weights
    D, cout = len(src), wt.shape[-1]
    if len(dst) != D or tuple(wt.shape) != (27, cin, cout) or wt.dtype != torch.float32 or not 0 <= d0 <= d1 <= D:
        raise ValueError("conv_planes: planes, weights or plane range do not fit")
    ins, outs, b, flags = _plane_args(src, dst, bias, relu, add)
    _rows_in_threads(H, lambda h0, h1: LIB.cider_conv3(ins, D, H, W, cin, cout, wt.data_ptr(), b, outs, d0, d1,
                                                       h0, h1, flags),
                     f"conv kernel: {cout} output channels not supported here")


def _plane_args(src: Sequence[int], dst: Sequence[int], bias: Tensor | None, relu: bool, add: bool) -> tuple:
    """The C arrays of plane addresses, the bias's address and the flags of a kernel call."""
    return ((ctypes.c_void_p * len(src))(*src), (ctypes.c_void_p * len(dst))(*dst),
            None if bias is None else bias.data_ptr(), (1 if relu else 0) | (2 if add else 0))


def _rows_in_threads(rows: int, call, error: str) -> None:
    """``call(h0, h1)`` for ``torch.get_num_threads()`` consecutive ranges of ``rows`` rows (or
    planes), in threads; a non-zero return (None counts as zero) raises ``ValueError(error)``."""
    threads = max(1, min(torch.get_num_threads(), rows))

    def run(i):
        h0, h1 = rows * i // threads, rows * (i + 1) // threads
        if h1 > h0 and call(h0, h1):
            raise ValueError(error)

    _run_all(run, list(range(threads)), threads)


def deconv_usable(deconv: torch.nn.Module, x: Tensor, size: Sequence[int]) -> bool:
    """Whether :func:`deconv_planes` runs ``deconv`` (a ``ConvTranspose3d``) on ``x`` to an
    output of spatial ``size``: the kernel built with its fast version for this CPU (AVX-512),
    3x3x3, stride 2, padding 1 to 16 or 32 channels, each output size twice the input's or one
    less, float32 on the CPU, ``x`` channels-last 3D."""
    return (LIB is not None and isinstance(deconv, torch.nn.ConvTranspose3d) and x.device.type == "cpu"
            and x.dtype == torch.float32 and deconv.weight.dtype == torch.float32 and x.dim() == 5
            and x.is_contiguous(memory_format=torch.channels_last_3d)
            and tuple(deconv.kernel_size) == (3, 3, 3) and tuple(deconv.stride) == (2, 2, 2)
            and tuple(deconv.padding) == (1, 1, 1) and tuple(deconv.dilation) == (1, 1, 1)
            and deconv.groups == 1 and deconv.in_channels == x.shape[1] and len(size) == 3
            and all(2 * i - 1 <= o <= 2 * i for i, o in zip(x.shape[2:], size))
            and bool(LIB.cider_conv_fast(deconv.out_channels)))


def deconv_planes(src: Sequence[int], dst: Sequence[int], size_in: Sequence[int], size_out: Sequence[int],
                  cin: int, weights: tuple, d0: int, d1: int, relu: bool = False, add: bool = False) -> None:
    """Output planes ``d0`` to ``d1 - 1`` of a 3x3x3 transposed convolution with stride 2 and
    padding 1 (weights from :func:`conv_weights`) from an input of ``size_in`` (D, H, W) to an
    output of ``size_out``, plane addresses as for :func:`conv_planes`; with ``add`` added
    into ``dst``'s planes, then with ``relu`` rectified (the U-Nets' skip sums).  The rows run
    in ``torch.get_num_threads()`` threads."""
    wt, bias = weights
    (Di, Hi, Wi), (Do, Ho, Wo) = size_in, size_out
    cout = wt.shape[-1]
    if len(src) != Di or len(dst) != Do or tuple(wt.shape) != (27, cin, cout) or wt.dtype != torch.float32 \
            or not 0 <= d0 <= d1 <= Do or not all(2 * i - 1 <= o <= 2 * i for i, o in zip(size_in, size_out)):
        raise ValueError("deconv_planes: planes, weights or plane range do not fit")
    ins, outs, b, flags = _plane_args(src, dst, bias, relu, add)
    _rows_in_threads(Ho, lambda h0, h1: LIB.cider_deconv3(ins, Di, Hi, Wi, cin, cout, wt.data_ptr(), b, outs,
                                                          Do, Ho, Wo, d0, d1, h0, h1, flags),
                     "deconv kernel: these sizes or channels are not supported here")


def plane_addresses(x: Tensor, b: int = 0) -> list[int]:
    """The address of each depth plane of batch item ``b`` of a channels-last-3D (B, C, D, H, W)
    tensor (each plane (H, W, C) dense), for :func:`conv_planes` and :func:`deconv_planes`."""
    if not x.is_contiguous(memory_format=torch.channels_last_3d) and x.shape[1] > 1:
        raise ValueError("plane_addresses: a channels-last-3D tensor")
    es = x.element_size()
    base = x.data_ptr() + b * x.stride(0) * es
    return [base + p * x.stride(2) * es for p in range(x.shape[2])]
