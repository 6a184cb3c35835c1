"""One layer of the streamed path: oneDNN's fused operators and the plane-wise heads against the
modules."""
import pytest
import torch
from engine_scenes import random_bn_stats

from cider_pipeline.model.engine import InferenceOptions, fold_batchnorm, ops
from cider_pipeline.model.network import ConvBn3d, DeconvBn3d


def _folded_layer(cin, cout, relu, seed=0):
    torch.manual_seed(seed)
    layer = torch.nn.Sequential(ConvBn3d(cin, cout, relu=relu))
    random_bn_stats(layer, seed)
    return fold_batchnorm(layer)[0].to(memory_format=torch.channels_last_3d)   # conv (with bias), Identity, ReLU


@pytest.mark.parametrize("relu", [True, False])
@pytest.mark.parametrize("depth_pad", [None, 0])
def test_fused_convolution_equals_the_modules(monkeypatch, relu, depth_pad):
    """ops.conv on the CPU in float32: oneDNN's convolution with the ReLU as a post-op, and the
    in-place sum into a slab of a larger volume, against the modules and torch's add_ (float32
    rounding: 1e-5); with fused_ops off, the modules."""
    if not ops.MKLDNN.available:
        pytest.skip("this PyTorch has no oneDNN")
    layer = _folded_layer(8, 16, relu)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(1, 8, 6, 9, 11, generator=g).contiguous(memory_format=torch.channels_last_3d)
    conv = layer[0]
    pad = (conv.padding[0] if depth_pad is None else depth_pad, 1, 1)
    want = torch.nn.functional.conv3d(x, conv.weight, conv.bias, padding=pad)
    want = want.relu() if relu else want
    calls = []
    for name in ("conv", "conv_add_"):
        real = getattr(ops.MKLDNN, name)
        monkeypatch.setattr(ops.MKLDNN, name, lambda *a, real=real, name=name: calls.append(name) or real(*a))
    opts = InferenceOptions()
    with torch.no_grad():
        got = ops.conv(layer, x, opts, depth_pad=depth_pad)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        assert calls == ["conv"]
        # into a slab of a channels-last volume (a residual sum), in place
        vol = torch.randn(1, 16, 20, 9, 11, generator=g).contiguous(memory_format=torch.channels_last_3d)
        d = want.shape[2]
        before = vol.clone()
        out = ops.conv(layer, x, opts, depth_pad=depth_pad, into=vol[:, :, 3:3 + d])
        torch.testing.assert_close(vol[:, :, 3:3 + d], before[:, :, 3:3 + d] + want, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(vol[:, :, :3], before[:, :, :3], rtol=0, atol=0)
        torch.testing.assert_close(vol[:, :, 3 + d:], before[:, :, 3 + d:], rtol=0, atol=0)
        assert out.data_ptr() == vol[:, :, 3:3 + d].data_ptr()
        # the in-place post-op takes a convolution without ReLU; with one, the sum is torch's
        assert calls[1:] == (["conv"] if relu else ["conv_add_"])
        del calls[:]
        torch.testing.assert_close(ops.conv(layer, x, InferenceOptions(fused_ops=False), depth_pad=depth_pad),
                                   want, rtol=1e-5, atol=1e-5)
        assert calls == []


@pytest.mark.parametrize("size", [(10, 8, 12), (9, 7, 11), (10, 7, 12)])
def test_transposed_convolution_through_onednn_equals_the_module(size):
    """ops.deconv on the CPU in float32: oneDNN's transposed convolution at twice the input size,
    cropped where an output size is odd, against the module with ``output_size``; its output
    stays channels-last."""
    if not ops.MKLDNN.available:
        pytest.skip("this PyTorch has no oneDNN")
    torch.manual_seed(0)
    layer = DeconvBn3d(6, 4).eval().to(memory_format=torch.channels_last_3d)
    layer.deconv.bias = torch.nn.Parameter(torch.randn(4))
    x = torch.randn(1, 6, 5, 4, 6).contiguous(memory_format=torch.channels_last_3d)
    with torch.no_grad():
        want = layer.deconv(x, output_size=list(size))
        got = ops.deconv(layer.deconv, x, list(size), InferenceOptions())
    assert got.shape == want.shape == (1, 4, *size)
    assert got[:, :, :, :, :].stride(1) == 1            # channels innermost
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("shape,channels_last", [((1, 16, 7, 5, 6), False), ((2, 16, 9, 4, 5), True),
                                                 ((1, 8, 1, 3, 4), True), ((1, 4, 2, 3, 3), False)])
def test_head_by_planes_equals_the_3d_convolution(shape, channels_last):
    """The heads as plane-wise 2D convolutions (three depth taps, shifted sum) equal the 3D
    convolution: 1e-12 in float64 (rounding order only), for one plane, two, and odd sizes."""
    g = torch.Generator().manual_seed(3)
    head = torch.nn.Conv3d(shape[1], 1, 3, padding=1, bias=False).double()
    head.weight.data = torch.randn(head.weight.shape, generator=g, dtype=torch.float64)
    x = torch.randn(shape, generator=g, dtype=torch.float64)
    if channels_last:
        head = head.to(memory_format=torch.channels_last_3d)
        x = x.contiguous(memory_format=torch.channels_last_3d)
    with torch.no_grad():
        want = head(x).squeeze(1)
        got = ops.head_by_planes(head, x, InferenceOptions())
    assert got.shape == want.shape == (shape[0], *shape[2:])
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


def test_head_by_planes_leaves_other_convolutions_to_torch(monkeypatch):
    """A head it cannot rewrite (bias, other kernel) or plane_heads off: the 3D convolution itself."""
    x = torch.randn(1, 4, 3, 5, 5)
    calls = []
    real = torch.nn.functional.conv2d
    monkeypatch.setattr(ops.F, "conv2d", lambda *a, **k: calls.append(1) or real(*a, **k))
    opts = InferenceOptions()
    with torch.no_grad():
        for head in (torch.nn.Conv3d(4, 1, 3, padding=1, bias=True),
                     torch.nn.Conv3d(4, 1, (1, 3, 3), padding=(0, 1, 1), bias=False)):
            torch.testing.assert_close(ops.head_by_planes(head, x, opts), head(x).squeeze(1))
        assert not calls
        head = torch.nn.Conv3d(4, 1, 3, padding=1, bias=False)
        torch.testing.assert_close(ops.head_by_planes(head, x, InferenceOptions(plane_heads=False)),
                                   head(x).squeeze(1))
        assert not calls
        ops.head_by_planes(head, x, opts)
        assert calls
