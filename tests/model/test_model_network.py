"""The CIDER network: shapes, parameter counts, gradients and a tiny overfit."""

import pytest
import torch

from cider_pipeline.model import CIDER, PRESETS, ModelConfig, cider_loss, count_parameters, depth_hypotheses
from cider_pipeline.model.network import normalize_images


def scene(B=1, N=3, H=32, W=32, seed=0):
    """A fronto-parallel plane at depth 2 seen by cameras translated along x.

    f = 32 px at image resolution and a baseline of 0.25 per view give a
    disparity of f * b / z = 4 px per view step, so source view i is the
    reference texture shifted by 4 i pixels.
    """
    g = torch.Generator().manual_seed(seed)
    tex = torch.rand(B, 3, H, W + 4 * N, generator=g)
    images = torch.stack([tex[..., 4 * i:4 * i + W] for i in range(N)], dim=1)
    K = torch.tensor([[32.0, 0.0, W / 2], [0.0, 32.0, H / 2], [0.0, 0.0, 1.0]]).expand(B, N, 3, 3).clone()
    R = torch.eye(3).expand(B, N, 3, 3).clone()
    t = torch.zeros(B, N, 3)
    t[..., 0] = -0.25 * torch.arange(N, dtype=torch.float32)     # camera centre at +0.25 i along x
    dmin = torch.full((B,), 1.0)
    dmax = torch.full((B,), 4.0)
    gt = torch.full((B, H // 4, W // 4), 2.0)
    return images, K, R, t, dmin, dmax, gt


@pytest.mark.parametrize("N", [2, 3, 5])
@pytest.mark.parametrize("preset", list(PRESETS))
def test_output_shapes(preset, N):
    torch.manual_seed(0)
    model = CIDER(PRESETS[preset])
    B, H, W, D = 2, 32, 24, 5          # odd D and H/4 = 8, W/4 = 6 exercise the U-Net sizes
    images, K, R, t, dmin, dmax, _ = scene(B=B, N=N, H=H, W=W)
    out = model(images, K, R, t, dmin, dmax, D)
    n_heads = PRESETS[preset].num_heads
    assert len(out["depths"]) == n_heads
    for key in ("depth", "confidence", "ordinal"):
        assert out[key].shape == (B, H // 4, W // 4) and out[key].dtype == torch.float32
    assert all(d.shape == (B, H // 4, W // 4) for d in out["depths"])
    assert out["prob"].shape == (B, D, H // 4, W // 4)
    assert out["depth_values"].shape == (B, D)
    assert out["depth"] is out["depths"][-1]
    assert bool(((out["depth"] >= 1.0 - 1e-5) & (out["depth"] <= 4.0 + 1e-5)).all())
    assert bool(((out["confidence"] >= 0) & (out["confidence"] <= 1 + 1e-6)).all())
    torch.testing.assert_close(out["prob"].sum(1), torch.ones(B, H // 4, W // 4))


def test_eval_mode_only_computes_the_final_head_and_odd_sizes_work():
    torch.manual_seed(0)
    model = CIDER(PRESETS["cider"]).eval()
    images, K, R, t, dmin, dmax, _ = scene(N=2, H=20, W=28)     # 5 x 7 feature map
    with torch.no_grad():
        out = model(images, K, R, t, dmin, dmax, 2)
        full = model(images, K, R, t, dmin, dmax, 2, all_heads=True)
    assert len(out["depths"]) == 1 and len(full["depths"]) == 3
    assert out["depth"].shape == (1, 5, 7)
    torch.testing.assert_close(out["depth"], full["depth"], rtol=0, atol=0)


def test_parameter_counts():
    counts = {name: count_parameters(CIDER(cfg)) for name, cfg in PRESETS.items()}
    assert 250_000 <= counts["cider"] <= 450_000
    # single = cascade minus one U-Net and one head
    assert counts["agc-idr"] < counts["cider"]
    assert counts["agc"] == counts["agc-idr"]              # regression has no parameters
    # variance feeds 32 instead of 8 channels into layer 9 (3x3x3 conv to C=16, no bias)
    assert counts["base"] - counts["agc"] == (32 - 8) * 16 * 27
    assert count_parameters(CIDER(ModelConfig(groups=4))) == counts["cider"] - 4 * 16 * 27


def test_backward_reaches_feature_net_and_every_head():
    torch.manual_seed(0)
    model = CIDER(PRESETS["cider"]).train()
    images, K, R, t, dmin, dmax, gt = scene(N=3, H=16, W=16)
    out = model(images, K, R, t, dmin, dmax, 6)
    total, per = cider_loss(out["depths"], gt)
    assert len(per) == 3
    total.backward()
    feat_first = model.feature.layers[0][0].weight.grad
    feat_last = model.feature.layers[7].weight.grad
    assert feat_first is not None and feat_first.abs().sum() > 0
    assert feat_last is not None and feat_last.abs().sum() > 0
    for i, head in enumerate(model.regularization.heads):
        assert head.weight.grad is not None and head.weight.grad.abs().sum() > 0, f"head {i}"
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing


def test_head_gradient_comes_from_its_own_loss_term():
    torch.manual_seed(0)
    model = CIDER(PRESETS["cider"]).train()
    images, K, R, t, dmin, dmax, gt = scene(N=2, H=16, W=16)
    out = model(images, K, R, t, dmin, dmax, 6)
    # loss on the last head only: the first two heads get no gradient
    total, _ = cider_loss(out["depths"][-1:], gt, weights=[1.0])
    total.backward()
    assert model.regularization.heads[0].weight.grad is None
    assert model.regularization.heads[2].weight.grad.abs().sum() > 0


def test_tiny_overfit_lowers_the_loss():
    torch.manual_seed(0)
    model = CIDER(PRESETS["cider"]).train()
    images, K, R, t, dmin, dmax, gt = scene(N=3, H=32, W=32)
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(20):
        out = model(images, K, R, t, dmin, dmax, 8)
        total, _ = cider_loss(out["depths"], gt)
        opt.zero_grad()
        total.backward()
        opt.step()
        losses.append(total.item())
    assert min(losses[-5:]) < 0.5 * losses[0], losses


def test_invalid_inputs_raise():
    model = CIDER()
    images, K, R, t, dmin, dmax, _ = scene(N=2, H=16, W=16)
    with pytest.raises(ValueError, match="N >= 2"):
        model(images[:, :1], K[:, :1], R[:, :1], t[:, :1], dmin, dmax, 4)
    with pytest.raises(ValueError, match="multiple of 4"):
        model(images[..., :15], K, R, t, dmin, dmax, 4)
    with pytest.raises(ValueError, match="num_depths"):
        model(images, K, R, t, dmin, dmax, 1)
    with pytest.raises(ValueError, match="depth range"):
        model(images, K, R, t, dmax, dmin, 4)
    with pytest.raises(ValueError):
        ModelConfig(groups=5)
    with pytest.raises(ValueError):
        ModelConfig(similarity="ncc")


class _PoolFeatures(torch.nn.Module):
    """Stand-in feature net: 4x4 average pooling + a fixed 1x1 mix to 32 channels.

    A pooled pixel i covers image pixels 4i .. 4i+3, whose centre 4i + 2 =
    4 (i + 0.5) is exactly where the K/4 convention puts it.
    """

    def __init__(self):
        super().__init__()
        self.mix = torch.randn(32, 3, generator=torch.Generator().manual_seed(5))

    def forward(self, x):
        return torch.einsum("oc,bchw->bohw", self.mix, torch.nn.functional.avg_pool2d(x, 4))


@pytest.mark.parametrize("preset", ["base", "cider"])
def test_cost_volume_plumbing_puts_the_true_plane_at_the_best_hypothesis(preset):
    # Source view i sees the reference texture shifted by 4 i image px (= i feature px) at depth 2:
    # with K scaled by exactly 1/4 and the pixel-centre convention the warped features match
    # the reference exactly at d = 2 (hypothesis j = 2 of 7 for both samplings of [1, 4]).
    model = CIDER(PRESETS[preset]).eval()
    model.feature = _PoolFeatures()
    B, N, H, W, D = 1, 3, 32, 48, 7
    images, K, R, t, dmin, dmax, _ = scene(B=B, N=N, H=H, W=W)
    ref = images[:, 0]
    images = torch.stack([torch.roll(ref, -4 * i, dims=-1) for i in range(N)], dim=1)  # same stats per view
    cfg = PRESETS[preset]
    dv = depth_hypotheses(dmin, dmax, D, inverse=cfg.inverse)
    torch.testing.assert_close(dv[0, 2], torch.tensor(2.0))
    with torch.no_grad():
        cost = model.cost_volume(images, K, R, t, dv)
    w_inner = slice(N - 1, W // 4)            # ref columns whose match lies inside every source
    c = cost[..., w_inner]
    if cfg.similarity == "variance":
        score = c.sum(1)                      # exactly 0 at the true depth
        assert score[:, 2].abs().max() < 1e-4
        assert bool((score.argmin(1) == 2).all())
        assert score[:, [0, 1, 3, 4, 5, 6]].min() > 1e-2
    else:
        # agc: at the true depth the warped source features equal the reference ones, so every
        # group's correlation is the group mean of f^2
        with torch.no_grad():
            f = model.feature(normalize_images(images[:, 0]))[..., w_inner]
        expected = (f * f).view(B, cfg.groups, 32 // cfg.groups, H // 4, -1).mean(2)
        torch.testing.assert_close(c[:, :, 2], expected, rtol=1e-4, atol=1e-5)
        assert (c[:, :, 0] - expected).abs().max() > 0.1


def _random_bn_stats(model, seed=0):
    """Non-trivial eval statistics, so the folded / per-slab BatchNorm is really exercised."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(m.weight.shape, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(m.bias.shape, generator=g) * 0.1)
    return model


def on_layer(monkeypatch, layer, fn):
    """Call ``fn()`` whenever the streamed path runs ``layer`` (it calls layers through
    ``network._conv``, not their ``forward``, so module hooks do not see them)."""
    from cider_pipeline.model import network
    plain_conv = network._conv

    def counted(module, *a, **k):
        if module is layer:
            fn()
        return plain_conv(module, *a, **k)

    monkeypatch.setattr(network, "_conv", counted)


@pytest.fixture
def exact_slabs(monkeypatch):
    """Slabs as requested: no enlarging for oneDNN's size rule (the tests' volumes are small)."""
    from cider_pipeline.model import network
    monkeypatch.setattr(network, "_MKLDNN_MIN_ELEMENTS", 0)


@pytest.mark.parametrize("preset", ["cider", "base"])
@pytest.mark.parametrize("D,slab,n_slabs", [(17, 2, 8), (17, 3, 5), (24, 8, 3), (5, 4, 1), (9, 100, 1)])
def test_streamed_regularisation_equals_the_plain_path(exact_slabs, monkeypatch, preset, D, slab, n_slabs):
    """Eval mode without gradients runs the full-resolution layers in depth slabs: same logits
    (float64: to rounding) for every head, slabs that do not divide D (the remainder joins the
    last slab) and a slab larger than the volume."""
    torch.manual_seed(0)
    model = _random_bn_stats(CIDER(PRESETS[preset])).double().eval()
    reg = model.regularization
    cin = model.config.cost_channels
    cost = torch.randn(2, cin, D, 7, 5, dtype=torch.float64)      # odd H, W and B = 2
    with torch.enable_grad():                                       # gradients on: the plain path
        plain = [x.detach() for x in reg(cost.clone().requires_grad_(), all_heads=True)]
    reg.depth_slab = slab
    calls = {"conv9": 0, "conv6": 0}
    on_layer(monkeypatch, reg.res.conv9, lambda: calls.__setitem__("conv9", calls["conv9"] + 1))
    hooks = [reg.unets[-1].conv6.deconv.register_forward_hook(
        lambda *a: calls.__setitem__("conv6", calls["conv6"] + 1))]
    with torch.no_grad():
        streamed = reg([cost.clone()], all_heads=True)
        # the same volume handed over as uneven depth chunks (as build_cost_volume(as_chunks=True) gives)
        sizes = [D // 3, D - D // 3 - 1, 1] if D >= 3 else [D]
        chunked = reg([list(cost.clone().split(sizes, dim=2))], all_heads=True)
    for a, b in zip(chunked, streamed):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for hk in hooks:
        hk.remove()
    assert calls == {"conv9": 2 * n_slabs, "conv6": 2 * n_slabs}
    assert len(streamed) == len(plain) == model.config.num_heads
    for a, b in zip(streamed, plain):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("fused,plane_convs", [(True, True), (True, False), (False, False)])
def test_streamed_path_with_folded_channels_last_weights_equals_the_plain_model(exact_slabs, monkeypatch, fused,
                                                                                plane_convs):
    """What `cider depth` runs (BatchNorm folded, channels-last 3D, float32, default slabs; with
    the compiled convolutions where the CPU has AVX-512, with oneDNN's fused operators and the
    compiled skip sums, or with neither) against the unoptimised network with gradients on."""
    from cider_pipeline.model import network
    from cider_pipeline.model.engine import agckernel
    from cider_pipeline.model.engine.optimize import for_inference
    torch.manual_seed(0)
    model = _random_bn_stats(CIDER(PRESETS["cider"])).eval()
    fast = for_inference(model)
    images, K, R, t, dmin, dmax, _ = scene(N=3, H=32, W=40)
    with torch.enable_grad():
        ref = model(images, K, R, t, dmin, dmax, 40)
    fast.regularization.depth_slab = 8           # 5 slabs
    monkeypatch.setattr(network, "FUSED_OPS", fused)
    monkeypatch.setattr(network, "PLANE_CONVS", plane_convs)
    calls = []
    if network._MKLDNN.available:
        real = network._MKLDNN.conv_add_
        monkeypatch.setattr(network._MKLDNN, "conv_add_", lambda *a: calls.append("sum") or real(*a))
    if agckernel.LIB is not None:
        for name in ("add_relu_rows", "conv_planes", "deconv_planes"):
            def spy(*a, _real=getattr(agckernel, name), _name=name, **k):
                calls.append(_name + ("+" if k.get("add") else ""))
                return _real(*a, **k)
            monkeypatch.setattr(agckernel, name, spy)
    by_planes = plane_convs and agckernel.LIB is not None and bool(agckernel.LIB.cider_conv_fast(16))
    with torch.no_grad():
        out = fast(images, K, R, t, dmin, dmax, 40)
    if by_planes:       # the residual block and the transposed layers on the compiled kernel (AVX-512)
        assert calls.count("conv_planes") == 3 * 5 and calls.count("conv_planes+") == 5   # layer 12 added
        assert calls.count("deconv_planes+") == 2 * (5 + 5)      # 2 U-Nets, 5 slabs of each layer
        assert "sum" not in calls and "add_relu_rows" not in calls
    elif fused:
        assert "conv_planes" not in calls and "deconv_planes+" not in calls
        if network._MKLDNN.available:
            assert "sum" in calls                    # layer 12 added into the residual in place
        if agckernel.LIB is not None:
            assert "add_relu_rows" in calls          # the U-Nets' skip sums in one pass
    else:
        assert calls == []
    torch.testing.assert_close(out["prob"], ref["prob"].detach(), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out["depth"], ref["depth"].detach(), rtol=1e-4, atol=1e-5)


def test_handed_over_cost_volume_is_freed_before_the_regularisation_goes_on(exact_slabs, monkeypatch):
    import weakref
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
        reg(holder, all_heads=False)
    assert holder == [] and alive_at_layer11 and not any(alive_at_layer11)


def test_streamed_slab_smaller_than_its_context_is_refused():
    from cider_pipeline.model.network import _depth_slabs
    conv = torch.nn.Conv3d(1, 1, 3, padding=1)
    with pytest.raises(ValueError, match="at least 2"):
        list(_depth_slabs((conv, conv), torch.zeros(1, 1, 6, 3, 3), 1))


def test_cpu_slabs_are_enlarged_to_what_onednn_accepts():
    """ATen runs a CPU convolution in oneDNN only above 20480 = B * C * D * H input elements;
    slabs are made at least that large, and the remainder joins the last slab."""
    from cider_pipeline.model.network import _planes_for_fast_conv, _slab_bounds
    x = torch.zeros(1, 8, 96, 120, 4)
    p = _planes_for_fast_conv(x, 8, 120)
    assert 8 * 120 * p > 20480 >= 8 * 120 * (p - 1)
    assert _slab_bounds(17, 4) == [(0, 4), (4, 8), (8, 12), (12, 17)]
    assert _slab_bounds(16, 4)[-1] == (12, 16) and _slab_bounds(3, 8) == [(0, 3)]


def test_cost_chunks_are_freed_as_the_slabs_pass_them(exact_slabs, monkeypatch):
    import weakref
    torch.manual_seed(0)
    model = CIDER(PRESETS["cider"]).eval()
    reg = model.regularization
    reg.depth_slab = 4
    chunks = list(torch.randn(1, model.config.cost_channels, 24, 6, 6).split(8, dim=2))
    refs = [weakref.ref(c) for c in chunks]
    alive = []                     # per conv9 call: which chunks still exist
    on_layer(monkeypatch, reg.res.conv9, lambda: alive.append([r() is not None for r in refs]))
    holder = [chunks]
    del chunks
    with torch.no_grad():
        reg(holder, all_heads=False)
    assert len(alive) == 6 and alive[0] == [True, True, True]
    assert alive[-1] == [False, False, True]          # the last slab (planes 20-23) reads planes 18-23 only
    assert all(r() is None for r in refs)


def test_residual_block_on_the_kernel_computes_each_plane_once_and_frees_the_chunks(monkeypatch):
    """The compiled path of ResidualBlock3D.streamed (AVX-512): each layer's planes are computed
    once (the ring of planes keeps what the next layer reads), the cost volume's chunks are freed
    as soon as layer 9 has passed them, and the result is the plain block's."""
    import weakref
    from cider_pipeline.model.engine import agckernel
    from cider_pipeline.model.engine.optimize import for_inference
    if agckernel.LIB is None or not agckernel.LIB.cider_conv_fast(16):
        pytest.skip("no fast convolution kernel here (not built, or no AVX-512)")
    torch.manual_seed(0)
    model = _random_bn_stats(CIDER(PRESETS["cider"])).eval()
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
        got = res.streamed(holder, 4)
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
    from cider_pipeline.model.engine.optimize import for_inference
    torch.manual_seed(4)
    model = _random_bn_stats(CIDER(PRESETS["cider"]), seed=4).eval()
    reg = for_inference(model).regularization
    reg.depth_slab = 5
    cost = torch.randn(2, model.config.cost_channels, 13, 9, 11)
    with torch.enable_grad():
        want = [x.detach() for x in model.regularization(cost.clone().requires_grad_())]
    with torch.no_grad():
        got = reg([cost.clone()])
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=2e-5)


def test_cost_volume_as_chunks_concatenates_to_the_volume():
    from cider_pipeline.model.cost_volume import build_cost_volume
    from cider_pipeline.model.geometry import depth_hypotheses
    g = torch.Generator().manual_seed(0)
    ref, srcs = torch.rand(1, 32, 6, 8, generator=g), torch.rand(1, 2, 32, 6, 8, generator=g)
    K = torch.tensor([[8.0, 0, 4], [0, 8.0, 3], [0, 0, 1]]).expand(1, 3, 3, 3)
    R = torch.eye(3).expand(1, 3, 3, 3)
    t = torch.tensor([[[0.0, 0, 0], [-0.1, 0, 0], [0.1, 0, 0]]])
    depths = depth_hypotheses(torch.tensor([1.0]), torch.tensor([3.0]), 10, inverse=True)
    for sim in ("agc", "variance"):
        whole = build_cost_volume(ref, srcs, K[:, 0], R[:, 0], t[:, 0], K[:, 1:], R[:, 1:], t[:, 1:], depths,
                                  similarity=sim, depth_chunk=3)
        parts = build_cost_volume(ref, srcs, K[:, 0], R[:, 0], t[:, 0], K[:, 1:], R[:, 1:], t[:, 1:], depths,
                                  similarity=sim, depth_chunk=3, as_chunks=True)
        assert [p.shape[2] for p in parts] == [3, 3, 3, 1]
        torch.testing.assert_close(torch.cat(parts, dim=2), whole, rtol=0, atol=0)


@pytest.mark.parametrize("shape,channels_last", [((1, 16, 7, 5, 6), False), ((2, 16, 9, 4, 5), True),
                                                 ((1, 8, 1, 3, 4), True), ((1, 4, 2, 3, 3), False)])
def test_head_by_planes_equals_the_3d_convolution(shape, channels_last):
    """The heads as plane-wise 2D convolutions (three depth taps, shifted sum) equal the 3D
    convolution: 1e-12 in float64 (rounding order only), for one plane, two, and odd sizes."""
    from cider_pipeline.model.network import head_by_planes

    g = torch.Generator().manual_seed(3)
    head = torch.nn.Conv3d(shape[1], 1, 3, padding=1, bias=False).double()
    head.weight.data = torch.randn(head.weight.shape, generator=g, dtype=torch.float64)
    x = torch.randn(shape, generator=g, dtype=torch.float64)
    if channels_last:
        head = head.to(memory_format=torch.channels_last_3d)
        x = x.contiguous(memory_format=torch.channels_last_3d)
    with torch.no_grad():
        want = head(x).squeeze(1)
        got = head_by_planes(head, x)
    assert got.shape == want.shape == (shape[0], *shape[2:])
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


def test_head_by_planes_leaves_other_convolutions_to_torch(monkeypatch):
    """A head it cannot rewrite (bias, other kernel) or the flag off: the 3D convolution itself."""
    from cider_pipeline.model import network

    x = torch.randn(1, 4, 3, 5, 5)
    calls = []
    real = torch.nn.functional.conv2d
    monkeypatch.setattr(network.F, "conv2d", lambda *a, **k: calls.append(1) or real(*a, **k))
    with torch.no_grad():
        for head in (torch.nn.Conv3d(4, 1, 3, padding=1, bias=True),
                     torch.nn.Conv3d(4, 1, (1, 3, 3), padding=(0, 1, 1), bias=False)):
            torch.testing.assert_close(network.head_by_planes(head, x), head(x).squeeze(1))
        assert not calls
        head = torch.nn.Conv3d(4, 1, 3, padding=1, bias=False)
        monkeypatch.setattr(network, "PLANE_HEADS", False)
        torch.testing.assert_close(network.head_by_planes(head, x), head(x).squeeze(1))
        assert not calls
        monkeypatch.setattr(network, "PLANE_HEADS", True)
        network.head_by_planes(head, x)
        assert calls


@pytest.mark.parametrize("D,slab", [(17, 4), (12, 6), (5, 2)])
def test_unet_streamed_adds_both_transposed_layers_slab_by_slab(exact_slabs, D, slab):
    """UNet3D.streamed: layer 5 (into the half-resolution skip, in place) and layer 6 (into the
    input) both run in depth slabs, and the result equals the plain forward (float64, rounding)."""
    from cider_pipeline.model.network import UNet3D

    torch.manual_seed(1)
    unet = _random_bn_stats(UNet3D(4, 6, 8)).double().eval()
    x = torch.randn(2, 4, D, 7, 6, dtype=torch.float64)
    calls = {"conv5": 0, "conv6": 0}
    hooks = [getattr(unet, k).deconv.register_forward_hook(lambda *a, k=k: calls.__setitem__(k, calls[k] + 1))
             for k in calls]
    with torch.no_grad():
        want = unet(x.clone())
        for k in calls:
            calls[k] = 0
        got = unet.streamed(x.clone(), slab)
    for h in hooks:
        h.remove()
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    half = (D + 1) // 2
    assert calls["conv5"] == max(1, half // max(2, slab // 2)) and calls["conv6"] == max(1, D // slab)


def _folded_layer(cin, cout, relu, seed=0):
    from cider_pipeline.model.network import ConvBn3d
    from cider_pipeline.model.engine.optimize import fold_batchnorm
    torch.manual_seed(seed)
    layer = torch.nn.Sequential(ConvBn3d(cin, cout, relu=relu))
    _random_bn_stats(layer, seed)
    return fold_batchnorm(layer)[0].to(memory_format=torch.channels_last_3d)   # conv (with bias), Identity, ReLU


@pytest.mark.parametrize("relu", [True, False])
@pytest.mark.parametrize("depth_pad", [None, 0])
def test_fused_convolution_equals_the_modules(monkeypatch, relu, depth_pad):
    """network._conv on the CPU in float32: oneDNN's convolution with the ReLU as a post-op, and
    the in-place sum into a slab of a larger volume, against the modules and torch's add_
    (float32 rounding: 1e-5)."""
    from cider_pipeline.model import network
    if not network._MKLDNN.available:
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
        real = getattr(network._MKLDNN, name)
        monkeypatch.setattr(network._MKLDNN, name, lambda *a, real=real, name=name: calls.append(name) or real(*a))
    with torch.no_grad():
        got = network._conv(layer, x, depth_pad=depth_pad)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        assert calls == ["conv"]
        # into a slab of a channels-last volume (a residual sum), in place
        vol = torch.randn(1, 16, 20, 9, 11, generator=g).contiguous(memory_format=torch.channels_last_3d)
        d = want.shape[2]
        before = vol.clone()
        out = network._conv(layer, x, depth_pad=depth_pad, into=vol[:, :, 3:3 + d])
        torch.testing.assert_close(vol[:, :, 3:3 + d], before[:, :, 3:3 + d] + want, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(vol[:, :, :3], before[:, :, :3], rtol=0, atol=0)
        torch.testing.assert_close(vol[:, :, 3 + d:], before[:, :, 3 + d:], rtol=0, atol=0)
        assert out.data_ptr() == vol[:, :, 3:3 + d].data_ptr()
        # the in-place post-op takes a convolution without ReLU; with one, the sum is torch's
        assert calls[1:] == (["conv"] if relu else ["conv_add_"])
        monkeypatch.setattr(network, "FUSED_OPS", False)
        del calls[:]
        torch.testing.assert_close(network._conv(layer, x, depth_pad=depth_pad), want, rtol=1e-5, atol=1e-5)
        assert calls == []


@pytest.mark.parametrize("a,b", [(0, 3), (2, 5), (4, 7), (0, 7), (3, 4)])
def test_conv_planes_are_the_full_convolution_planes(a, b):
    """Planes [a, b) of a padded 3x3x3 convolution from just the input planes they need, inside
    the volume (no depth padding) and at either end (the volume's own zero padding): the planes
    of the whole convolution (float64, rounding only)."""
    from cider_pipeline.model.network import _conv_planes
    torch.manual_seed(0)
    layer = torch.nn.Sequential(torch.nn.Conv3d(3, 4, 3, padding=1), torch.nn.ReLU()).double()
    x = torch.randn(2, 3, 7, 5, 6, dtype=torch.float64)
    with torch.no_grad():
        want = layer(x)[:, :, a:b]
        lo = max(0, a - 1)
        got = _conv_planes(layer, x[:, :, lo:min(7, b + 1)], lo, a, b, 7)
        assert got.shape == want.shape
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        got_all = _conv_planes(layer, x, 0, a, b, 7)          # more input than needed: the same
        torch.testing.assert_close(got_all, want, rtol=1e-12, atol=1e-12)


def test_feature_net_inference_in_channels_last_equals_the_training_layout():
    """Without gradients on the CPU the feature net runs on channels-last images: the same
    features as the plain (NCHW, autograd) path, to float32 rounding."""
    from cider_pipeline.model.network import FeatureNet
    torch.manual_seed(0)
    net = _random_bn_stats(FeatureNet()).eval()
    x = torch.randn(3, 3, 20, 28)
    with torch.enable_grad():
        want = net(x).detach()
    with torch.no_grad():
        got = net(x)
    assert got.is_contiguous(memory_format=torch.channels_last) and not got.is_contiguous()
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("size", [(10, 8, 12), (9, 7, 11), (10, 7, 12)])
def test_transposed_convolution_through_onednn_equals_the_module(size):
    """DeconvBn3d._deconv on the CPU in float32: oneDNN's transposed convolution at twice the
    input size, cropped where an output size is odd, against the module with ``output_size``;
    its output stays channels-last."""
    from cider_pipeline.model import network
    from cider_pipeline.model.network import DeconvBn3d
    if not network._MKLDNN.available:
        pytest.skip("this PyTorch has no oneDNN")
    torch.manual_seed(0)
    layer = DeconvBn3d(6, 4).eval().to(memory_format=torch.channels_last_3d)
    layer.deconv.bias = torch.nn.Parameter(torch.randn(4))
    x = torch.randn(1, 6, 5, 4, 6).contiguous(memory_format=torch.channels_last_3d)
    with torch.no_grad():
        want = layer.deconv(x, output_size=list(size))
        got = layer._deconv(x, list(size))
    assert got.shape == want.shape == (1, 4, *size)
    assert got[:, :, :, :, :].stride(1) == 1            # channels innermost
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_fast_inference_path_at_odd_sizes_equals_the_plain_model(exact_slabs):
    """Odd feature sizes (11 x 9, so the U-Nets' transposed convolutions are cropped), an odd D
    and slabs that do not divide it: what `cider depth` runs against the autograd network."""
    from cider_pipeline.model.engine.optimize import for_inference
    torch.manual_seed(3)
    model = _random_bn_stats(CIDER(PRESETS["cider"]), seed=3).eval()
    fast = for_inference(model)
    fast.regularization.depth_slab = 5
    images, K, R, t, dmin, dmax, _ = scene(N=3, H=44, W=36)
    with torch.enable_grad():
        ref = model(images, K, R, t, dmin, dmax, 23)
    with torch.no_grad():
        out = fast(images, K, R, t, dmin, dmax, 23)
    assert out["prob"].shape == (1, 23, 11, 9)
    torch.testing.assert_close(out["prob"], ref["prob"].detach(), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out["depth"], ref["depth"].detach(), rtol=1e-4, atol=1e-5)
