"""Self-supervised losses: the photometric warp against GT depth, robust aggregation, terms."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from cider_pipeline.model.selfsup import (SelfSupWeights, best_k_mean, keypoint_rel_errors, photometric_cost,
                                          photometric_loss,
                                          selfsup_loss, smoothness_loss, sparse_loss, ssim, upsample_depth,
                                          warp_sources)
from cider_pipeline.train.synthetic import SceneConfig, generate_scene


def _tensors(scene, views):
    imgs = torch.stack([torch.from_numpy(scene.images[i]).permute(2, 0, 1).float() / 255 for i in views])[None]
    K = torch.stack([torch.from_numpy(scene.cameras[i].K).float() for i in views])[None]
    R = torch.stack([torch.from_numpy(scene.cameras[i].R).float() for i in views])[None]
    t = torch.stack([torch.from_numpy(scene.cameras[i].t).float() for i in views])[None]
    return imgs, K, R, t


@pytest.fixture(scope="module")
def scene():
    cfg = SceneConfig(num_views=3, width=128, height=96, appearance_changes=False, shadows=False,
                      rig="ring")
    return generate_scene(3, cfg)


def test_upsample_depth_puts_feature_pixel_k_on_image_pixel_4k():
    h, w = 5, 7
    yy, xx = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    low = (2.0 + 0.3 * xx + 0.1 * yy)[None]  # linear in the feature index
    up = upsample_depth(low, 4 * h, 4 * w)
    Y, X = torch.meshgrid(torch.arange(4 * h).float(), torch.arange(4 * w).float(), indexing="ij")
    expect = 2.0 + 0.3 * (X / 4).clamp(max=w - 1) + 0.1 * (Y / 4).clamp(max=h - 1)
    assert torch.allclose(up[0], expect, atol=1e-5)
    assert torch.allclose(up[0, ::4, ::4], low[0], atol=1e-6)  # exactly the feature values at pixels 4k


def test_warp_with_gt_depth_reproduces_the_reference_and_wrong_depth_does_not(scene):
    ref, src = 0, scene.pairs[0][0][0]
    imgs, K, R, t = _tensors(scene, [ref, src])
    depth = torch.from_numpy(scene.depths[ref])[None]
    warped, valid = warp_sources(imgs, K, R, t, depth)
    assert valid.float().mean() > 0.3
    cost = photometric_cost(imgs[:, 0], warped[:, 0])
    good = cost[valid[:, 0]].median()
    wrong_w, wrong_v = warp_sources(imgs, K, R, t, depth * 1.05)
    m = valid[:, 0] & wrong_v[:, 0]
    wrong = photometric_cost(imgs[:, 0], wrong_w[:, 0])[m].median()
    assert good < 0.02          # the warp is exact up to resampling
    assert wrong > 3 * good     # and a 5 % depth error shows


def test_photometric_loss_grows_with_the_depth_error(scene):
    views = [0] + [s for s, _ in scene.pairs[0][:2]]
    imgs, K, R, t = _tensors(scene, views)
    gt_low = torch.from_numpy(scene.depths[0][::4, ::4].copy())[None]  # feature pixel k = image pixel 4k
    losses = [float(photometric_loss(imgs, K, R, t, gt_low * f)) for f in (1.0, 1.02, 1.05, 1.15)]
    assert losses[0] < losses[1] < losses[2] < losses[3]
    # over the pixels some source sees (no constant cost for unseen ones): GT depth sampled at 1/4
    # and interpolated back blurs the occlusion edges, ~0.09 remains
    seen = [float(photometric_loss(imgs, K, R, t, gt_low * f, SelfSupWeights(invalid_cost=None)))
            for f in (1.0, 1.05)]
    assert seen[0] < 0.75 * seen[1]


def test_photometric_loss_is_differentiable_in_depth(scene):
    views = [0, scene.pairs[0][0][0]]
    imgs, K, R, t = _tensors(scene, views)
    d = (torch.from_numpy(scene.depths[0][::4, ::4].copy())[None] * 1.05).requires_grad_(True)
    photometric_loss(imgs, K, R, t, d).backward()
    assert torch.isfinite(d.grad).all() and d.grad.abs().sum() > 0


def test_best_k_mean_ignores_invalid_and_worst_sources():
    costs = torch.tensor([1.0, 5.0, 2.0, 0.5]).view(1, 4, 1, 1)
    valid = torch.tensor([True, True, True, False]).view(1, 4, 1, 1)
    c, ok = best_k_mean(costs, valid, 2)
    assert ok.item() and c.item() == pytest.approx(1.5)  # mean of 1 and 2; 0.5 is not seen
    c1, _ = best_k_mean(costs, valid, 1)
    assert c1.item() == pytest.approx(1.0)
    none = torch.zeros_like(valid)
    c0, ok0 = best_k_mean(costs, none, 2)
    assert not ok0.item() and c0.item() == 0
    one = torch.tensor([False, False, True, False]).view(1, 4, 1, 1)
    c2, ok2 = best_k_mean(costs, one, 3)  # fewer valid than k: the valid ones are averaged
    assert ok2.item() and c2.item() == pytest.approx(2.0)


def test_ssim_is_one_for_equal_images_and_lower_otherwise():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(1, 3, 16, 16, generator=g)
    assert torch.allclose(ssim(x, x), torch.ones(1, 3, 16, 16), atol=1e-4)
    assert ssim(x, torch.rand(1, 3, 16, 16, generator=g)).mean() < 0.5
    assert photometric_cost(x, x).abs().max() < 1e-4


def test_smoothness_is_zero_for_constant_depth_and_edges_lower_the_penalty():
    img = torch.zeros(1, 3, 32, 32)
    flat = torch.full((1, 8, 8), 3.0)
    assert smoothness_loss(flat, img).item() == pytest.approx(0.0, abs=1e-7)
    step = flat.clone()
    step[..., 4:] = 6.0
    edge = img.clone()
    edge[..., 16:] = 1.0  # an image edge where the depth steps
    assert smoothness_loss(step, edge) < 0.5 * smoothness_loss(step, img)


def test_sparse_loss_samples_the_depth_at_keypoints():
    d = torch.full((1, 6, 8), 2.0)
    d[0, 2, 3] = 3.0
    uv = torch.tensor([[4 * 3 + 0.5, 4 * 2 + 0.5], [0.5, 0.5]])  # image pixels (12, 8) and (0, 0)
    z = torch.tensor([3.0, 2.5])
    expect = (0.0 + 0.5 / 2.5) / 2
    assert sparse_loss(d, [uv], [z]).item() == pytest.approx(expect, rel=1e-5)
    assert sparse_loss(d, [None], [None]).item() == 0.0
    e = keypoint_rel_errors(d, [uv, None], [z, None])  # per keypoint, what --real-val counts
    np.testing.assert_allclose(e.numpy(), [0.0, 0.2], atol=1e-6)
    assert keypoint_rel_errors(d, [None], [None]).numel() == 0


def test_selfsup_loss_weights_the_heads_and_the_terms(scene):
    views = [0, scene.pairs[0][0][0]]
    imgs, K, R, t = _tensors(scene, views)
    d = torch.from_numpy(scene.depths[0][::4, ::4].copy())[None] * 1.03
    w = SelfSupWeights(smoothness=0.0, sparse=0.0)
    one, _ = selfsup_loss([d], imgs, K, R, t, w, head_weights=[1.0])
    three, terms = selfsup_loss([d, d, d], imgs, K, R, t, w)
    assert three.item() == pytest.approx((0.5 + 0.5 + 0.7) * one.item(), rel=1e-5)
    assert terms["photometric"] == pytest.approx(one.item(), rel=1e-5)
    uv = [torch.tensor([[10.5, 10.5]])]  # feature index (2.5, 2.5): the mean of d[2:4, 2:4]
    z = [d[0, 2:4, 2:4].mean().view(1) / 1.03]
    with_sparse, t2 = selfsup_loss([d], imgs, K, R, t, SelfSupWeights(smoothness=0.0, sparse=2.0), uv, z,
                                   head_weights=[1.0])
    assert t2["sparse"] == pytest.approx(0.03, rel=1e-4)
    assert with_sparse.item() == pytest.approx(one.item() + 2.0 * t2["sparse"], rel=1e-5)
    assert np.isfinite(with_sparse.item())
