"""Depth slabs: each slab's planes from just the input planes they need, slab sizes, slab bounds."""
import pytest
import torch

from cider_pipeline.model.engine import InferenceOptions
from cider_pipeline.model.engine.slabs import conv_planes, depth_slabs, planes_for_fast_conv, slab_bounds


@pytest.mark.parametrize("a,b", [(0, 3), (2, 5), (4, 7), (0, 7), (3, 4)])
def test_conv_planes_are_the_full_convolution_planes(a, b):
    """Planes [a, b) of a padded 3x3x3 convolution from just the input planes they need, inside
    the volume (no depth padding) and at either end (the volume's own zero padding): the planes
    of the whole convolution (float64, rounding only)."""
    torch.manual_seed(0)
    layer = torch.nn.Sequential(torch.nn.Conv3d(3, 4, 3, padding=1), torch.nn.ReLU()).double()
    x = torch.randn(2, 3, 7, 5, 6, dtype=torch.float64)
    opts = InferenceOptions()
    with torch.no_grad():
        want = layer(x)[:, :, a:b]
        lo = max(0, a - 1)
        got = conv_planes(layer, x[:, :, lo:min(7, b + 1)], lo, a, b, 7, opts)
        assert got.shape == want.shape
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        got_all = conv_planes(layer, x, 0, a, b, 7, opts)          # more input than needed: the same
        torch.testing.assert_close(got_all, want, rtol=1e-12, atol=1e-12)


def test_streamed_slab_smaller_than_its_context_is_refused():
    conv = torch.nn.Conv3d(1, 1, 3, padding=1)
    with pytest.raises(ValueError, match="at least 2"):
        list(depth_slabs((conv, conv), torch.zeros(1, 1, 6, 3, 3), 1, InferenceOptions()))


def test_cpu_slabs_are_enlarged_to_what_onednn_accepts():
    """ATen runs a CPU convolution in oneDNN only above 20480 = B * C * D * H input elements;
    slabs are made at least that large (unless switched off), and the remainder joins the last
    slab."""
    x = torch.zeros(1, 8, 96, 120, 4)
    p = planes_for_fast_conv(x, 8, 120, InferenceOptions())
    assert 8 * 120 * p > 20480 >= 8 * 120 * (p - 1)
    assert planes_for_fast_conv(x, 8, 120, InferenceOptions(onednn_slabs=False)) == 1
    assert planes_for_fast_conv(x.to("meta"), 8, 120, InferenceOptions()) == 1       # not the CPU
    assert slab_bounds(17, 4) == [(0, 4), (4, 8), (8, 12), (12, 17)]
    assert slab_bounds(16, 4)[-1] == (12, 16) and slab_bounds(3, 8) == [(0, 3)]
