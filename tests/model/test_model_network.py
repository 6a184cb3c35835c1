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


def test_features_in_channels_last_equal_the_training_layout():
    """``CIDER.features(channels_last=True)`` (the inference engine's call): the CPU feature net on
    channels-last images gives the features of the plain (NCHW, autograd) layout, to float32
    rounding, in channels-last layout."""
    torch.manual_seed(0)
    model = CIDER(PRESETS["cider"]).eval()
    g = torch.Generator().manual_seed(0)
    for m in model.feature.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)
    images = torch.rand(1, 3, 3, 20, 28, generator=g)
    with torch.enable_grad():
        want = model.features(images).detach()
    with torch.no_grad():
        got = model.features(images, channels_last=True)
    assert got.shape == want.shape == (1, 3, 32, 5, 7)
    assert got[0].is_contiguous(memory_format=torch.channels_last) and not got[0].is_contiguous()
    assert want[0].is_contiguous()
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_forward_without_gradients_runs_the_engine_with_the_networks_options(monkeypatch):
    """With gradients the forward runs the layers themselves; without them (no_grad or
    inference_mode) it hands the cost volume and its regularisation to the engine, with the
    options stored on the network; the two give the same depth to float rounding."""
    from cider_pipeline.model import engine
    from cider_pipeline.model.engine import InferenceOptions

    torch.manual_seed(0)
    model = CIDER(PRESETS["cider"]).eval()
    model.inference_options = InferenceOptions(depth_slab=4, plane_heads=False)
    images, K, R, t, dmin, dmax, _ = scene(N=2, H=16, W=16)
    seen, real = [], engine.logits
    monkeypatch.setattr(engine, "logits", lambda *a: seen.append(a[-1]) or real(*a))
    with torch.enable_grad():
        plain = model(images, K, R, t, dmin, dmax, 6)
    assert seen == [] and plain["depth"].requires_grad
    with torch.no_grad():
        fast = model(images, K, R, t, dmin, dmax, 6)
    with torch.inference_mode():
        model(images, K, R, t, dmin, dmax, 6)
    assert seen == [model.inference_options] * 2
    torch.testing.assert_close(fast["depth"], plain["depth"].detach(), rtol=1e-5, atol=1e-5)
