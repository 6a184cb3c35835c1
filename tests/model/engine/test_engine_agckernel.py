"""The compiled AGC cost volume (cider_pipeline/model/engine/_agckernel.c) against the torch paths.

The kernel runs on the inference path's float32 CPU cost volume (``engine.volume.cost_volume``);
it must give the volume of the plain autograd code (``build_cost_volume``, computed in float64 as
the reference) to float32 rounding,
as the torch inference path does.  Stated tolerance: 2e-5 absolute on values of order 1 (the
two float32 paths differ in how they round the sample coordinates: grid_sample's normalised
grid against the pixel index directly).
"""
import copy
import math

import pytest
import torch

from cider_pipeline.model import build_cost_volume
from cider_pipeline.model.engine import agckernel
from cider_pipeline.model.engine.volume import cost_volume

needs_kernel = pytest.mark.skipif(agckernel.LIB is None, reason="the AGC kernel is not built (no C compiler?)")


def _rot_y(deg):
    a = math.radians(deg)
    return torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]],
                        dtype=torch.float64)


def scene(B=2, S=3, C=32, H=6, W=7, Hs=9, Ws=11, D=5, seed=0, turn=2.0):
    """Random features; sources of another size than the reference, turned and shifted (with a
    large ``turn`` some planes fall behind a source camera or outside it)."""
    g = torch.Generator().manual_seed(seed)
    ref = torch.randn(B, C, H, W, generator=g, dtype=torch.float64)
    src = torch.randn(B, S, C, Hs, Ws, generator=g, dtype=torch.float64)
    K_ref = torch.tensor([[6.0, 0.0, W / 2], [0.0, 6.0, H / 2], [0.0, 0.0, 1.0]], dtype=torch.float64).expand(B, 3, 3)
    K_src = torch.tensor([[9.0, 0.0, Ws / 2 + 0.2], [0.0, 9.0, Hs / 2 - 0.3], [0.0, 0.0, 1.0]],
                         dtype=torch.float64).expand(B, S, 3, 3)
    R_ref = torch.eye(3, dtype=torch.float64).expand(B, 3, 3)
    t_ref = torch.zeros(B, 3, dtype=torch.float64)
    R_src = torch.stack([torch.stack([_rot_y(turn * (s + 1) * (b + 1)) for s in range(S)]) for b in range(B)])
    t_src = torch.stack([torch.stack([torch.tensor([-0.1 * (s + 1), 0.03 * b, 0.02], dtype=torch.float64)
                                      for s in range(S)]) for b in range(B)])
    depths = torch.linspace(1.0, 3.0, D, dtype=torch.float64).expand(B, D)
    return [x.contiguous() for x in (ref, src, K_ref, R_ref, t_ref, K_src, R_src, t_src, depths)]


def volumes(monkeypatch, args, groups=8, **kw):
    """(float64 autograd reference, float32 kernel, float32 torch inference path)."""
    truth = build_cost_volume(*args, similarity="agc", groups=groups)
    a32 = [x.float() for x in args]
    with torch.no_grad():
        assert agckernel.usable(a32[0], list(a32[1].unbind(1)), a32[-1], groups)
        kernel = cost_volume(*a32, similarity="agc", groups=groups, **kw)
        monkeypatch.setattr(agckernel, "LIB", None)
        torch_path = cost_volume(*a32, similarity="agc", groups=groups, **kw)
    return truth, kernel, torch_path


def cat(v):
    return torch.cat(v, dim=2) if isinstance(v, list) else v


@needs_kernel
@pytest.mark.parametrize("groups", [8, 4])
@pytest.mark.parametrize("turn", [2.0, 30.0])
def test_kernel_volume_equals_the_torch_paths(monkeypatch, groups, turn):
    truth, kernel, torch_path = volumes(monkeypatch, scene(turn=turn), groups)
    assert kernel.dtype == torch.float32 and kernel.is_contiguous(memory_format=torch.channels_last_3d)
    assert kernel.shape == truth.shape
    torch.testing.assert_close(kernel, truth.float(), rtol=0, atol=2e-5)
    torch.testing.assert_close(torch_path, truth.float(), rtol=0, atol=2e-5)


@needs_kernel
@pytest.mark.parametrize("threads", [1, 3])
def test_kernel_as_chunks_and_in_threads(monkeypatch, threads):
    """The streamed form (a list of depth chunks) and any thread count give the same volume."""
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        truth, kernel, torch_path = volumes(monkeypatch, scene(B=1, D=7), as_chunks=True, depth_chunk=3)
    finally:
        torch.set_num_threads(old)
    assert isinstance(kernel, list) and [c.shape[2] for c in kernel] == [3, 3, 1]
    assert all(c.is_contiguous(memory_format=torch.channels_last_3d) for c in kernel)
    torch.testing.assert_close(cat(kernel), truth.float(), rtol=0, atol=2e-5)
    torch.testing.assert_close(cat(kernel), cat(torch_path), rtol=0, atol=2e-5)


@needs_kernel
@pytest.mark.parametrize("turn", [12.0, 100.0])
def test_kernel_zero_padding_at_the_borders_and_behind_the_camera(monkeypatch, turn):
    """Constant features: the volume is the bilinear weight inside the source (1 well inside,
    a fraction within a pixel of the border, 0 beyond or behind the source camera), as
    grid_sample's zero padding gives; turned by 100 and 200 deg, planes fall behind the source."""
    args = scene(B=2, S=1, D=4, turn=turn)
    args[0] = torch.ones_like(args[0])
    args[1] = torch.ones_like(args[1])
    truth, kernel, _ = volumes(monkeypatch, args)
    torch.testing.assert_close(kernel, truth.float(), rtol=0, atol=2e-6)
    assert (truth == 0).any()
    if turn < 90:
        inside = (truth > 1 - 1e-9).float().mean()
        assert 0 < inside < 1 and ((truth > 1e-6) & (truth < 1 - 1e-6)).any()


@needs_kernel
def test_network_forward_with_and_without_the_kernel(monkeypatch):
    """A whole CIDER forward (random weights, for inference) is the same to 1e-4."""
    from cider_pipeline.model import CIDER
    from cider_pipeline.model.engine import for_inference

    torch.manual_seed(0)
    model = for_inference(CIDER().eval())
    B, N, H, W = 1, 3, 64, 80
    images = torch.rand(B, N, 3, H, W)
    K = torch.tensor([[70.0, 0, W / 2], [0, 70.0, H / 2], [0, 0, 1]]).expand(B, N, 3, 3).contiguous()
    R = torch.stack([_rot_y(3.0 * i).float() for i in range(N)]).expand(B, N, 3, 3).contiguous()
    t = torch.tensor([[0.0, 0, 0], [-0.1, 0, 0], [0.1, 0.01, 0]]).expand(B, N, 3).contiguous()
    with torch.no_grad():
        a = model(images, K, R, t, 2.0, 6.0, 16)
        monkeypatch.setattr(agckernel, "LIB", None)
        b = model(images, K, R, t, 2.0, 6.0, 16)
    for key in ("depth", "confidence"):
        torch.testing.assert_close(a[key], b[key], rtol=1e-4, atol=1e-4)


@needs_kernel
def test_avx2_and_baseline_versions_give_the_same_bits():
    """The kernel's AVX2 version (chosen at run time) and its baseline build compute the same
    operations in the same order, without fused multiply-adds: equal volumes, bit for bit."""
    args = [x.float() for x in scene(B=1, S=3, H=9, W=13, Hs=10, Ws=12, D=7, seed=2, turn=8.0)]
    try:
        with torch.no_grad():
            agckernel.set_isa(False)
            base = cat(cost_volume(*args, similarity="agc", groups=8))
            had_avx2 = agckernel.set_isa(True)
            best = cat(cost_volume(*args, similarity="agc", groups=8))
    finally:
        agckernel.set_isa(True)
    assert torch.equal(base, best)
    assert base.abs().max() > 0.1      # not a volume of zeros
    if not had_avx2:
        pytest.skip("this CPU (or build) has no AVX2 version: only the baseline ran")


@needs_kernel
def test_add_relu_rows_equals_torch_on_strided_rows():
    """The U-Nets' fused skip sum: ``dst = relu(dst + src)`` on rows with gaps between them (a
    slab of a channels-last volume, every other plane), leaving the gaps alone."""
    g = torch.Generator().manual_seed(0)
    big = torch.randn(2, 9, 5, 31, generator=g)
    src = torch.randn(2, 9, 7, 40, generator=g)[:, ::2, 1:6, 3:34]        # (2, 5, 5, 31), strided
    dst = big[:, 1::2]                                                     # (2, 4, 5, 31)
    src = src[:, :4]
    want = torch.relu(dst + src)
    before = big.clone()
    agckernel.add_relu_rows(dst, src)
    torch.testing.assert_close(dst, want, rtol=0, atol=0)
    torch.testing.assert_close(big[:, 0::2], before[:, 0::2], rtol=0, atol=0)   # rows between: untouched
    with pytest.raises(ValueError, match="dense"):
        agckernel.add_relu_rows(dst.transpose(-1, -2), src.transpose(-1, -2))
    with pytest.raises(ValueError, match="float32"):
        agckernel.add_relu_rows(dst.double(), src.double())


@pytest.mark.parametrize("shape", [(1, 16, 7, 6, 21), (2, 16, 3, 4, 9), (1, 16, 1, 1, 5), (1, 16, 4, 5, 2),
                                   (1, 16, 5, 3, 18)])
def test_head_kernel_equals_the_3d_convolution(shape):
    """The output heads' compiled convolution (16 channels to one, AVX-512 where the CPU has it):
    the 3D convolution with zero padding, at the faces, for rows shorter than a block of 8 and
    rows that end in a partial block, one plane and one row."""
    g = torch.Generator().manual_seed(5)
    x = torch.randn(shape, generator=g).contiguous(memory_format=torch.channels_last_3d)
    w = torch.randn(1, 16, 3, 3, 3, generator=g)
    if not agckernel.head_usable(x, w):
        pytest.skip("no fast head kernel here (not built, or no AVX-512)")
    got = agckernel.head_conv(x, w)
    want = torch.nn.functional.conv3d(x.double(), w.double(), padding=1).squeeze(1)
    assert got.shape == want.shape
    torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=2e-5)


def test_head_kernel_is_used_only_where_it_applies():
    x = torch.randn(1, 16, 3, 4, 5)                      # not channels-last
    w = torch.randn(1, 16, 3, 3, 3)
    assert not agckernel.head_usable(x, w)
    assert not agckernel.head_usable(x.contiguous(memory_format=torch.channels_last_3d).double(), w.double())
    assert not agckernel.head_usable(torch.randn(1, 8, 3, 4, 5).contiguous(memory_format=torch.channels_last_3d),
                                     torch.randn(1, 8, 3, 3, 3))             # the fast version has 16 channels
    with pytest.raises(ValueError, match="head_usable"):
        agckernel.head_conv(x, w)


needs_fast_conv = pytest.mark.skipif(agckernel.LIB is None or not agckernel.LIB.cider_conv_fast(16),
                                     reason="no fast convolution kernel here (not built, or no AVX-512)")


def _cl(x):
    return x.contiguous(memory_format=torch.channels_last_3d)


@needs_fast_conv
@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("cin,cout,D,H,W", [(8, 16, 5, 13, 29), (16, 16, 3, 1, 1), (16, 16, 2, 2, 2),
                                            (16, 32, 4, 7, 14), (32, 32, 3, 26, 5), (16, 16, 1, 3, 1),
                                            (3, 16, 2, 12, 13)])
def test_conv_kernel_equals_the_3d_convolution(threads, cin, cout, D, H, W):
    """The residual block's compiled convolution (3x3x3, zero padding 1, bias; then added into
    the output and / or rectified): the 3D convolution at the faces, for rows and columns that
    fill no block of 12 or end in a partial one, one plane, one row, one column; in one thread
    or two (rows split)."""
    g = torch.Generator().manual_seed(cin + H)
    x = _cl(torch.randn(1, cin, D, H, W, generator=g))
    w = torch.randn(cout, cin, 3, 3, 3, generator=g) * 0.2
    b = torch.randn(cout, generator=g)
    conv = torch.nn.Conv3d(cin, cout, 3, padding=1)
    conv.weight.data, conv.bias.data = w, b
    start = torch.randn(1, cout, D, H, W, generator=g)
    plain = torch.nn.functional.conv3d(x.double(), w.double(), b.double(), padding=1)
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for relu, add in ((False, False), (True, False), (False, True), (True, True)):
            out = _cl(start.clone())
            assert agckernel.conv_usable(conv, x)
            agckernel.conv_planes(agckernel.plane_addresses(x), agckernel.plane_addresses(out), H, W, cin,
                                  agckernel.conv_weights(conv), 0, D, relu=relu, add=add)
            want = plain + start.double() if add else plain
            want = want.clamp_min(0) if relu else want
            torch.testing.assert_close(out.double(), want, rtol=1e-5, atol=5e-5)
    finally:
        torch.set_num_threads(old)


@needs_fast_conv
def test_conv_kernel_planes_may_lie_anywhere_and_only_the_asked_ones_are_written():
    """Planes given by address: the input as separate tensors (as the cost volume's chunks or a
    ring of planes), the output planes 2-4 of 7 only; the rest untouched."""
    g = torch.Generator().manual_seed(1)
    D, H, W = 7, 5, 15
    x = _cl(torch.randn(1, 16, D, H, W, generator=g))
    pieces = [x[:, :, p].clone() for p in range(D)]                    # (1, 16, H, W) each, apart
    planes = [pc.permute(0, 2, 3, 1).contiguous() for pc in pieces]    # (1, H, W, 16): a plane's layout
    conv = torch.nn.Conv3d(16, 16, 3, padding=1)
    out = _cl(torch.full((1, 16, D, H, W), 7.0))
    agckernel.conv_planes([p.data_ptr() for p in planes], agckernel.plane_addresses(out), H, W, 16,
                          agckernel.conv_weights(conv), 2, 5)
    with torch.no_grad():
        want = conv(x)
    torch.testing.assert_close(out[:, :, 2:5], want[:, :, 2:5], rtol=1e-5, atol=2e-5)
    assert (out[:, :, :2] == 7).all() and (out[:, :, 5:] == 7).all()


@needs_fast_conv
@pytest.mark.parametrize("cin,cout,size_in,size_out", [(32, 16, (3, 4, 15), (6, 8, 30)),
                                                       (32, 16, (3, 4, 15), (5, 7, 29)),
                                                       (32, 32, (2, 7, 13), (4, 13, 26)),
                                                       (16, 32, (1, 1, 1), (1, 2, 1)),
                                                       (32, 16, (2, 1, 25), (3, 1, 49))])
def test_deconv_kernel_equals_the_transposed_convolution(cin, cout, size_in, size_out):
    """The U-Nets' compiled transposed convolution (3x3x3, stride 2, padding 1, bias), added into
    the skip tensor and rectified: torch's at even and odd output sizes (twice the input's or
    one less), one plane, one row, rows longer and shorter than a block."""
    g = torch.Generator().manual_seed(cout + size_in[2])
    x = _cl(torch.randn(1, cin, *size_in, generator=g))
    deconv = torch.nn.ConvTranspose3d(cin, cout, 3, stride=2, padding=1)
    skip = _cl(torch.randn(1, cout, *size_out, generator=g))
    assert agckernel.deconv_usable(deconv, x, size_out)
    def exact():      # the transposed convolution in float64
        pad = [o - (2 * i - 1) for i, o in zip(size_in, size_out)]
        return torch.nn.functional.conv_transpose3d(x.double(), deconv.weight.detach().double(),
                                                    deconv.bias.detach().double(), stride=2, padding=1,
                                                    output_padding=pad)
    want = torch.relu(skip.double() + exact())
    got = skip.clone()
    agckernel.deconv_planes(agckernel.plane_addresses(x), agckernel.plane_addresses(got), size_in, size_out, cin,
                            agckernel.conv_weights(deconv), 0, size_out[0], relu=True, add=True)
    torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=5e-5)
    plain = _cl(torch.zeros(1, cout, *size_out))              # without the sum and the ReLU
    agckernel.deconv_planes(agckernel.plane_addresses(x), agckernel.plane_addresses(plain), size_in, size_out,
                            cin, agckernel.conv_weights(deconv), 0, size_out[0])
    torch.testing.assert_close(plain.double(), exact(), rtol=1e-5, atol=5e-5)


def test_conv_kernels_are_used_only_where_they_apply():
    conv = torch.nn.Conv3d(16, 16, 3, padding=1)
    x = torch.randn(1, 16, 3, 4, 5)
    assert not agckernel.conv_usable(conv, x)                              # not channels-last
    assert not agckernel.conv_usable(copy.deepcopy(conv).double(), _cl(x).double())   # float64
    assert not agckernel.conv_usable(torch.nn.Conv3d(16, 16, 3, padding=1, stride=2), _cl(x))
    assert not agckernel.conv_usable(torch.nn.Conv3d(16, 8, 3, padding=1), _cl(x))    # 8 output channels
    assert not agckernel.conv_usable(torch.nn.Conv3d(8, 16, 3, padding=1), _cl(x))    # input channels differ
    deconv = torch.nn.ConvTranspose3d(32, 16, 3, stride=2, padding=1)
    y = _cl(torch.randn(1, 32, 3, 4, 5))
    assert not agckernel.deconv_usable(deconv, y, (7, 8, 10))              # more than twice the input
    assert not agckernel.deconv_usable(deconv, y, (4, 8, 10))              # less than twice minus one
    assert not agckernel.deconv_usable(torch.nn.ConvTranspose3d(32, 16, 3, stride=2, padding=1,
                                                                output_padding=1), y[:, :16], (6, 8, 10))
    if agckernel.LIB is not None and agckernel.LIB.cider_conv_fast(16):
        assert agckernel.conv_usable(conv, _cl(x)) and agckernel.deconv_usable(deconv, y, (6, 7, 10))
        with pytest.raises(ValueError, match="do not fit"):
            agckernel.conv_planes([0] * 3, [0] * 2, 4, 5, 16, agckernel.conv_weights(conv), 0, 3)
        with pytest.raises(ValueError, match="do not fit"):
            agckernel.deconv_planes([0] * 3, [0] * 6, (3, 4, 5), (6, 8, 10), 16, agckernel.conv_weights(deconv), 0, 6)
