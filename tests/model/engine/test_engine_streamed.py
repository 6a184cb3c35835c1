"""The streamed regularisation (depth slabs, oneDNN's fused operators, the compiled kernels) and
the whole inference forward against the autograd network."""
import dataclasses
import weakref

import pytest
import torch
from engine_scenes import random_bn_stats, scene

from cider_pipeline.model import CIDER, PRESETS
from cider_pipeline.model.engine import InferenceOptions, agckernel, for_inference, ops, streamed
from cider_pipeline.model.engine.inference import regularize
from cider_pipeline.model.network import UNet3D

#: slabs as requested: no enlarging for oneDNN's size rule (the tests' volumes are small)
EXACT = InferenceOptions(onednn_slabs=False)


def exact(**kw):
    return dataclasses.replace(EXACT, **kw)


def fast_kernel() -> bool:
    return agckernel.LIB is not None and bool(agckernel.LIB.cider_conv_fast(16))


def on_layer(monkeypatch, layer, fn):
    """Call ``fn()`` whenever the streamed path runs ``layer`` (it calls layers through
    ``ops.conv``, not their ``forward``, so module hooks do not see them)."""
    plain_conv = ops.conv

    def counted(module, *a, **k):
        if module is layer:
            fn()
        return plain_conv(module, *a, **k)

    monkeypatch.setattr(ops, "conv", counted)


@pytest.mark.parametrize("preset", ["cider", "base"])
@pytest.mark.parametrize("D,slab,n_slabs", [(17, 2, 8), (17, 3, 5), (24, 8, 3), (5, 4, 1), (9, 100, 1)])
def test_streamed_regularisation_equals_the_plain_path(monkeypatch, preset, D, slab, n_slabs):
    """Eval mode without gradients runs the full-resolution layers in depth slabs: same logits
    (float64: to rounding) for every head, slabs that do not divide D (the remainder joins the
    last slab) and a slab larger than the volume."""
    torch.manual_seed(0)
    model = random_bn_stats(CIDER(PRESETS[preset])).double().eval()
    reg = model.regularization
    cin = model.config.cost_channels
    cost = torch.randn(2, cin, D, 7, 5, dtype=torch.float64)      # odd H, W and B = 2
    with torch.enable_grad():                                       # gradients on: the plain path
        plain = [x.detach() for x in reg(cost.clone().requires_grad_(), all_heads=True)]
    calls = {"conv9": 0, "conv6": 0}
    on_layer(monkeypatch, reg.res.conv9, lambda: calls.__setitem__("conv9", calls["conv9"] + 1))
    hooks = [reg.unets[-1].conv6.deconv.register_forward_hook(
        lambda *a: calls.__setitem__("conv6", calls["conv6"] + 1))]
    opts = exact(depth_slab=slab)
    with torch.no_grad():
        got = regularize(reg, [cost.clone()], True, opts)
        # the same volume handed over as uneven depth chunks (as cost_volume(as_chunks=True) gives)
        sizes = [D // 3, D - D // 3 - 1, 1] if D >= 3 else [D]
        chunked = regularize(reg, [list(cost.clone().split(sizes, dim=2))], True, opts)
    for a, b in zip(chunked, got):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for hk in hooks:
        hk.remove()
    assert calls == {"conv9": 2 * n_slabs, "conv6": 2 * n_slabs}
    assert len(got) == len(plain) == model.config.num_heads
    for a, b in zip(got, plain):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_training_mode_and_slab_0_run_the_whole_volume(monkeypatch):
    """The regularisation is streamed in eval mode only (BatchNorm on batch statistics needs the
    whole volume) and not with ``depth_slab=0``: the modules' own forward runs then."""
    torch.manual_seed(0)
    reg = CIDER(PRESETS["cider"]).regularization.double()
    cost = torch.randn(1, 8, 6, 4, 4, dtype=torch.float64)
    calls = []
    monkeypatch.setattr(streamed, "regularization", lambda *a: calls.append(1))
    with torch.no_grad():
        reg.train()
        want = reg(cost.clone())
        got = regularize(reg, [cost.clone()], True, InferenceOptions())
        for a, b in zip(got, want):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        reg.eval()
        regularize(reg, [cost.clone()], True, InferenceOptions(depth_slab=0))
        assert calls == []
        regularize(reg, [cost.clone()], True, InferenceOptions())
        assert calls == [1]


@pytest.mark.parametrize("fused,plane_convs", [(True, True), (True, False), (False, False)])
def test_streamed_path_with_folded_channels_last_weights_equals_the_plain_model(monkeypatch, fused, plane_convs):
    """What `cider depth` runs (BatchNorm folded, channels-last 3D, float32, default slabs; with
    the compiled convolutions where the CPU has AVX-512, with oneDNN's fused operators and the
    compiled skip sums, or with neither) against the unoptimised network with gradients on."""
    torch.manual_seed(0)
    model = random_bn_stats(CIDER(PRESETS["cider"])).eval()
    fast = for_inference(model, exact(depth_slab=8, fused_ops=fused, plane_convs=plane_convs))   # 5 slabs
    images, K, R, t, dmin, dmax = scene(N=3, H=32, W=40)
    with torch.enable_grad():
        ref = model(images, K, R, t, dmin, dmax, 40)
    calls = []
    if ops.MKLDNN.available:
        real = ops.MKLDNN.conv_add_
        monkeypatch.setattr(ops.MKLDNN, "conv_add_", lambda *a: calls.append("sum") or real(*a))
    if agckernel.LIB is not None:
        for name in ("add_relu_rows", "conv_planes", "deconv_planes"):
            def spy(*a, _real=getattr(agckernel, name), _name=name, **k):
                calls.append(_name + ("+" if k.get("add") else ""))
                return _real(*a, **k)
            monkeypatch.setattr(agckernel, name, spy)
    by_planes = plane_convs and fast_kernel()
    with torch.no_grad():
        out = fast(images, K, R, t, dmin, dmax, 40)
    if by_planes:       # the residual block and the transposed layers on the compiled kernel (AVX-512)
        assert calls.count("conv_planes") == 3 * 5 and calls.count("conv_planes+") == 5   # layer 12 added
        assert calls.count("deconv_planes+") == 2 * (5 + 5)      # 2 U-Nets, 5 slabs of each layer
        assert "sum" not in calls and "add_relu_rows" not in calls
    elif fused:
        assert "conv_planes" not in calls and "deconv_planes+" not in calls
        if ops.MKLDNN.available:
            assert "sum" in calls                    # layer 12 added into the residual in place
        if agckernel.LIB is not None:
            assert "add_relu_rows" in calls          # the U-Nets' skip sums in one pass
    else:
        assert calls == []
    torch.testing.assert_close(out["prob"], ref["prob"].detach(), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out["depth"], ref["depth"].detach(), rtol=1e-4, atol=1e-5)


def test_handed_over_cost_volume_is_freed_before_the_regularisation_goes_on(monkeypatch):
    torch.manual_seed(0)
    model = CIDER(PRESETS["cider"]).eval()
    reg = model.regularization
    cost = torch.randn(1, model.config.cost_channels, 12, 6, 6)
    ref = weakref.ref(cost)
    alive_at_layer11 = []
    on_layer(monkeypatch, reg.res.conv11, lambda: alive_at_layer11.append(ref() is not None))
    holder = [cost]
    del cost
    with torch.no_grad():
        regularize(reg, holder, False, EXACT)
    assert holder == [] and alive_at_layer11 and not any(alive_at_layer11)


def test_cost_chunks_are_freed_as_the_slabs_pass_them(monkeypatch):
    torch.manual_seed(0)
    model = CIDER(PRESETS["cider"]).eval()
    reg = model.regularization
    chunks = list(torch.randn(1, model.config.cost_channels, 24, 6, 6).split(8, dim=2))
    refs = [weakref.ref(c) for c in chunks]
    alive = []                     # per conv9 call: which chunks still exist
    on_layer(monkeypatch, reg.res.conv9, lambda: alive.append([r() is not None for r in refs]))
    holder = [chunks]
    del chunks
    with torch.no_grad():
        regularize(reg, holder, False, exact(depth_slab=4))
    assert len(alive) == 6 and alive[0] == [True, True, True]
    assert alive[-1] == [False, False, True]          # the last slab (planes 20-23) reads planes 18-23 only
    assert all(r() is None for r in refs)


def test_residual_block_on_the_kernel_computes_each_plane_once_and_frees_the_chunks(monkeypatch):
    """The compiled path of streamed.residual_block (AVX-512): each layer's planes are computed
    once (the ring of planes keeps what the next layer reads), the cost volume's chunks are freed
    as soon as layer 9 has passed them, and the result is the plain block's."""
    if not fast_kernel():
        pytest.skip("no fast convolution kernel here (not built, or no AVX-512)")
    torch.manual_seed(0)
    model = random_bn_stats(CIDER(PRESETS["cider"])).eval()
    res = for_inference(model).regularization.res
    cost = torch.randn(1, model.config.cost_channels, 24, 6, 7)
    with torch.no_grad():
        want = model.regularization.res(cost)
    chunks = [c.contiguous(memory_format=torch.channels_last_3d) for c in cost.split(8, dim=2)]
    refs = [weakref.ref(c) for c in chunks]
    calls, real = [], agckernel.conv_planes

    def spy(src, dst, H, W, cin, weights, d0, d1, relu=False, add=False):
        calls.append((cin, add, d0, d1, [r() is not None for r in refs]))
        return real(src, dst, H, W, cin, weights, d0, d1, relu=relu, add=add)

    monkeypatch.setattr(agckernel, "conv_planes", spy)
    holder = [chunks]
    del chunks
    with torch.no_grad():
        got = streamed.residual_block(res, holder, 4, InferenceOptions())
    layer9 = [c for c in calls if c[0] == 8]
    layer12 = [c for c in calls if c[1]]
    rest = [c for c in calls if c[0] != 8 and not c[1]]
    layer10, layer11 = rest[:len(rest) // 2], rest[len(rest) // 2:]
    for layer in (layer9, layer10, layer11, layer12):      # [d0, d1) ranges that tile [0, 24) once
        assert [c[2] for c in layer] == [0] + [c[3] for c in layer[:-1]] and layer[-1][3] == 24
    assert [c[4] for c in layer9] == [[True] * 3] * 2 + [[False, True, True]] * 2 + [[False, False, True]] * 2
    assert all(r() is None for r in refs)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)


def test_regularisation_on_the_kernels_for_a_batch_of_two_equals_the_plain_path():
    """The compiled residual block and transposed convolutions (where the CPU has AVX-512) run
    batch item by batch item: a batch of two at odd sizes against the autograd modules."""
    torch.manual_seed(4)
    model = random_bn_stats(CIDER(PRESETS["cider"]), seed=4).eval()
    reg = for_inference(model).regularization
    cost = torch.randn(2, model.config.cost_channels, 13, 9, 11)
    with torch.enable_grad():
        want = [x.detach() for x in model.regularization(cost.clone().requires_grad_())]
    with torch.no_grad():
        got = regularize(reg, [cost.clone()], True, InferenceOptions(depth_slab=5))
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=2e-5)


@pytest.mark.parametrize("D,slab", [(17, 4), (12, 6), (5, 2)])
def test_unet_streamed_adds_both_transposed_layers_slab_by_slab(D, slab):
    """streamed.unet: layer 5 (into the half-resolution skip, in place) and layer 6 (into the
    input) both run in depth slabs, and the result equals the plain forward (float64, rounding)."""
    torch.manual_seed(1)
    unet = random_bn_stats(UNet3D(4, 6, 8)).double().eval()
    x = torch.randn(2, 4, D, 7, 6, dtype=torch.float64)
    calls = {"conv5": 0, "conv6": 0}
    hooks = [getattr(unet, k).deconv.register_forward_hook(lambda *a, k=k: calls.__setitem__(k, calls[k] + 1))
             for k in calls]
    with torch.no_grad():
        want = unet(x.clone())
        for k in calls:
            calls[k] = 0
        got = streamed.unet(unet, x.clone(), slab, EXACT)
    for h in hooks:
        h.remove()
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    half = (D + 1) // 2
    assert calls["conv5"] == max(1, half // max(2, slab // 2)) and calls["conv6"] == max(1, D // slab)


def test_fast_inference_path_at_odd_sizes_equals_the_plain_model():
    """Odd feature sizes (11 x 9, so the U-Nets' transposed convolutions are cropped), an odd D
    and slabs that do not divide it: what `cider depth` runs against the autograd network."""
    torch.manual_seed(3)
    model = random_bn_stats(CIDER(PRESETS["cider"]), seed=3).eval()
    fast = for_inference(model, exact(depth_slab=5))
    images, K, R, t, dmin, dmax = scene(N=3, H=44, W=36)
    with torch.enable_grad():
        ref = model(images, K, R, t, dmin, dmax, 23)
    with torch.no_grad():
        out = fast(images, K, R, t, dmin, dmax, 23)
    assert out["prob"].shape == (1, 23, 11, 9)
    torch.testing.assert_close(out["prob"], ref["prob"].detach(), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out["depth"], ref["depth"].detach(), rtol=1e-4, atol=1e-5)


def test_options_are_frozen_and_for_inference_stores_them():
    opts = InferenceOptions(depth_slab=6, plane_heads=False)
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.depth_slab = 3
    model = CIDER(PRESETS["agc"])
    assert model.inference_options == InferenceOptions()
    fast = for_inference(model, opts)
    assert fast.inference_options is opts and model.inference_options == InferenceOptions()
    assert for_inference(fast).inference_options == opts          # None: the model's own (copied)
