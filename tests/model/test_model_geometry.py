"""Depth sampling formulas and homography warping against analytic projections."""

import math

import numpy as np
import pytest
import torch

from cider_pipeline.model import (depth_hypotheses, depth_to_ordinal, homography_warp, ordinal_to_depth,
                                  scale_intrinsics)
from cider_pipeline.model.regression import regress_depth


# ----------------------------------------------------------------------------- helpers

def rot(axis, deg):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def two_cameras():
    """Reference and source cameras (world-to-camera), numpy float64.

    The reference is itself rotated/translated w.r.t. the world so that the
    world->camera composition is exercised.
    """
    R_ref = rot("y", 7.0) @ rot("x", -4.0)
    t_ref = np.array([0.3, -0.2, 0.5])
    # Source: camera centre moved sideways/up, rotated a few degrees.
    R_rel = rot("y", -5.0) @ rot("z", 3.0)
    C_rel = np.array([0.35, 0.1, -0.05])             # source centre in the ref frame
    R_src = R_rel @ R_ref
    t_src = R_rel @ (t_ref - C_rel)                  # x_src = R_rel (x_ref - C_rel)
    return R_ref, t_ref, R_src, t_src


def intrinsics(f, cx, cy):
    return np.array([[f, 0.0, cx], [0.0, f * 1.05, cy], [0.0, 0.0, 1.0]])


def analytic_projection(K_ref, R_ref, t_ref, K_src, R_src, t_src, depth_map):
    """Source pixel coords (u, v) of the point at z = depth_map[r, c] on each ref pixel's ray."""
    H, W = depth_map.shape
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    pix = np.stack([u, v, np.ones_like(u)], axis=-1)                # (H, W, 3)
    x_ref = (pix @ np.linalg.inv(K_ref).T) * depth_map[..., None]   # z-depth: third coord == depth
    x_world = (x_ref - t_ref) @ R_ref                               # R^T (x - t)
    x_src = x_world @ R_src.T + t_src
    proj = x_src @ K_src.T
    return proj[..., 0] / proj[..., 2], proj[..., 1] / proj[..., 2]


def coordinate_features(Hs, Ws, dtype):
    """Channels: u, v and a linear mix, evaluated at the source pixel centres."""
    v, u = torch.meshgrid(torch.arange(Hs, dtype=dtype) + 0.5, torch.arange(Ws, dtype=dtype) + 0.5,
                          indexing="ij")
    return torch.stack([u, v, 2.0 * u - 3.0 * v + 1.0]).unsqueeze(0)


def t64(*arrs, dtype=torch.float64):
    return [torch.tensor(a, dtype=dtype).unsqueeze(0) for a in arrs]


# ----------------------------------------------------------------------------- depth formulas

def test_inverse_hypotheses_endpoints_and_even_inverse_spacing():
    dmin = torch.tensor([0.5, 2.0], dtype=torch.float64)
    dmax = torch.tensor([10.0, 4.0], dtype=torch.float64)
    d = depth_hypotheses(dmin, dmax, 6, inverse=True)
    assert d.shape == (2, 6)
    torch.testing.assert_close(d[:, 0], dmax, rtol=1e-14, atol=0)
    torch.testing.assert_close(d[:, -1], dmin, rtol=1e-14, atol=0)
    inv_steps = torch.diff(1.0 / d, dim=1)
    torch.testing.assert_close(inv_steps, inv_steps[:, :1].expand_as(inv_steps), rtol=1e-12, atol=1e-14)
    expected_step = (1 / dmin - 1 / dmax) / 5
    torch.testing.assert_close(inv_steps[:, 0], expected_step, rtol=1e-12, atol=0)
    assert bool((torch.diff(d, dim=1) < 0).all())


def test_linear_hypotheses():
    d = depth_hypotheses(torch.tensor([1.0, 3.0]), torch.tensor([5.0, 4.0]), 5, inverse=False)
    torch.testing.assert_close(d[0], torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0]))
    torch.testing.assert_close(d[1], torch.tensor([3.0, 3.25, 3.5, 3.75, 4.0]))


def test_hypotheses_from_floats_give_batch_of_one():
    d = depth_hypotheses(1.0, 2.0, 3)
    assert d.shape == (1, 3) and d.dtype == torch.float32
    torch.testing.assert_close(d[0], torch.tensor([2.0, 1.0 / 0.75, 1.0]))


@pytest.mark.parametrize("inverse", [True, False])
def test_ordinal_depth_roundtrip_and_batch_broadcast(inverse):
    g = torch.Generator().manual_seed(0)
    dmin = torch.tensor([0.4, 2.0, 10.0], dtype=torch.float64)
    dmax = torch.tensor([1.0, 9.0, 50.0], dtype=torch.float64)
    D = 48
    k = torch.rand(3, 4, 5, generator=g, dtype=torch.float64) * (D - 1)
    depth = ordinal_to_depth(k, dmin, dmax, D, inverse=inverse)
    for b in range(3):  # batch b must use its own bounds
        ref = ordinal_to_depth(k[b], float(dmin[b]), float(dmax[b]), D, inverse=inverse)
        torch.testing.assert_close(depth[b], ref, rtol=1e-14, atol=0)
        assert bool((depth[b] >= dmin[b] - 1e-12).all() and (depth[b] <= dmax[b] + 1e-12).all())
    torch.testing.assert_close(depth_to_ordinal(depth, dmin, dmax, D, inverse=inverse), k, rtol=1e-12, atol=1e-12)
    x = dmin.view(3, 1, 1) + (dmax - dmin).view(3, 1, 1) * torch.rand(3, 4, 5, generator=g, dtype=torch.float64)
    back = ordinal_to_depth(depth_to_ordinal(x, dmin, dmax, D, inverse=inverse), dmin, dmax, D, inverse=inverse)
    torch.testing.assert_close(back, x, rtol=1e-12, atol=0)


def test_inverse_ordinal_is_not_linear_in_depth():
    # halfway in ordinal is the harmonic mean for inverse sampling, the arithmetic mean for linear
    mid_inv = ordinal_to_depth(torch.tensor([2.0]), 1.0, 3.0, 5, inverse=True)
    mid_lin = ordinal_to_depth(torch.tensor([2.0]), 1.0, 3.0, 5, inverse=False)
    torch.testing.assert_close(mid_inv, torch.tensor([1.5]))
    torch.testing.assert_close(mid_lin, torch.tensor([2.0]))


@pytest.mark.parametrize("inverse", [True, False])
def test_one_hot_probability_regresses_to_the_hypothesis(inverse):
    D = 7
    dmin, dmax = torch.tensor([0.7, 3.0]), torch.tensor([4.0, 20.0])
    d = depth_hypotheses(dmin, dmax, D, inverse=inverse)
    for j in range(D):
        prob = torch.zeros(2, D, 3, 2)
        prob[:, j] = 1.0
        depth, k = regress_depth(prob, dmin, dmax, inverse=inverse)
        assert torch.equal(k, torch.full((2, 3, 2), float(j)))
        torch.testing.assert_close(depth, d[:, j].view(2, 1, 1).expand(2, 3, 2), rtol=1e-6, atol=0)


def test_scale_intrinsics_scales_focal_and_principal_point():
    K = torch.tensor([[100.0, 0.5, 64.0], [0.0, 110.0, 48.0], [0.0, 0.0, 1.0]])
    Ks = scale_intrinsics(K, 0.25)
    torch.testing.assert_close(Ks, torch.tensor([[25.0, 0.125, 16.0], [0.0, 27.5, 12.0], [0.0, 0.0, 1.0]]))
    assert K[0, 0] == 100.0  # input untouched


# ----------------------------------------------------------------------------- warping

H, W = 16, 24            # reference grid
HS, WS = 20, 28          # source feature map (different size on purpose)


def _cams():
    R_ref, t_ref, R_src, t_src = two_cameras()
    K_ref = intrinsics(20.0, 12.3, 7.9)
    K_src = intrinsics(22.0, 14.2, 10.1)
    return K_ref, R_ref, t_ref, K_src, R_src, t_src


def _check_against_analytic(warped, us, vs, tol):
    inside = (us >= 0.5) & (us <= WS - 0.5) & (vs >= 0.5) & (vs <= HS - 0.5)
    assert inside.mean() > 0.5, "test geometry should keep most points inside the source"
    us_t, vs_t = torch.from_numpy(us), torch.from_numpy(vs)
    m = torch.from_numpy(inside)
    got_u = warped[0].double()
    got_v = warped[1].double()
    assert (got_u[m] - us_t[m]).abs().max() < tol
    assert (got_v[m] - vs_t[m]).abs().max() < tol
    torch.testing.assert_close(warped[2].double()[m], 2.0 * us_t[m] - 3.0 * vs_t[m] + 1.0, rtol=0, atol=6 * tol)
    return inside


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-3), (torch.float64, 1e-9)])
def test_warp_fronto_parallel_plane_matches_analytic_projection(dtype, tol):
    K_ref, R_ref, t_ref, K_src, R_src, t_src = _cams()
    z0 = 2.5
    us, vs = analytic_projection(K_ref, R_ref, t_ref, K_src, R_src, t_src, np.full((H, W), z0))
    feat = coordinate_features(HS, WS, dtype)
    cams = t64(K_ref, R_ref, t_ref, K_src, R_src, t_src, dtype=dtype)
    depths = torch.tensor([[1.0, z0, 7.0]], dtype=dtype)
    warped, mask = homography_warp(feat, *cams, depths, out_hw=(H, W), return_mask=True)
    assert warped.shape == (1, 3, 3, H, W) and mask.shape == (1, 3, H, W)
    inside = _check_against_analytic(warped[0, :, 1], us, vs, tol)
    # the mask is True on (at least) all strictly-inside points and False outside the image
    assert bool(mask[0, 1][torch.from_numpy(inside)].all())
    outside = (us < -0.01) | (us > WS + 0.01) | (vs < -0.01) | (vs > HS + 0.01)
    assert not bool(mask[0, 1][torch.from_numpy(outside)].any())
    # a different plane gives different coordinates (the depth is really used)
    us2, _ = analytic_projection(K_ref, R_ref, t_ref, K_src, R_src, t_src, np.full((H, W), 7.0))
    assert np.abs(us2 - us).max() > 1.0


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-3), (torch.float64, 1e-9)])
def test_warp_tilted_plane_with_per_pixel_depths(dtype, tol):
    K_ref, R_ref, t_ref, K_src, R_src, t_src = _cams()
    n = np.array([0.25, -0.15, 1.0])
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K_ref).T
    planes = []
    for c in (2.0, 3.1):   # plane n . X = c in the ref camera frame -> z = c / (n . ray)
        planes.append(c / (rays @ n))
    depth_maps = np.stack(planes)                                   # (2, H, W)
    assert depth_maps.std() > 0.05                                  # really tilted
    feat = coordinate_features(HS, WS, dtype)
    cams = t64(K_ref, R_ref, t_ref, K_src, R_src, t_src, dtype=dtype)
    depths = torch.tensor(depth_maps, dtype=dtype).unsqueeze(0)
    warped = homography_warp(feat, *cams, depths)
    assert warped.shape == (1, 3, 2, H, W)
    for i in range(2):
        us, vs = analytic_projection(K_ref, R_ref, t_ref, K_src, R_src, t_src, depth_maps[i])
        _check_against_analytic(warped[0, :, i], us, vs, tol)


def test_identical_cameras_reproduce_the_source_exactly():
    K = torch.tensor([[[15.0, 0.0, 12.0], [0.0, 15.0, 8.0], [0.0, 0.0, 1.0]]])
    R = torch.tensor(rot("y", 10.0), dtype=torch.float32).unsqueeze(0)
    t = torch.tensor([[0.1, 0.2, 0.3]])
    feat = torch.randn(1, 4, H, W, generator=torch.Generator().manual_seed(1))
    warped, mask = homography_warp(feat, K, R, t, K, R, t, torch.tensor([[0.5, 3.0]]), return_mask=True)
    torch.testing.assert_close(warped, feat.unsqueeze(2).expand(1, 4, 2, H, W), rtol=0, atol=1e-5)
    assert bool(mask.all())


def test_points_behind_the_source_camera_are_zero_and_invalid():
    K = torch.tensor([[[15.0, 0.0, 12.0], [0.0, 15.0, 8.0], [0.0, 0.0, 1.0]]])
    I = torch.eye(3).unsqueeze(0)
    R_back = torch.tensor(rot("y", 180.0), dtype=torch.float32).unsqueeze(0)  # looks the other way
    zero = torch.zeros(1, 3)
    feat = torch.rand(1, 2, H, W) + 1.0
    warped, mask = homography_warp(feat, K, I, zero, K, R_back, zero, torch.tensor([[1.0, 2.0]]),
                                   out_hw=(H, W), return_mask=True)
    assert torch.count_nonzero(warped) == 0
    assert not bool(mask.any())


def test_warp_gradcheck_float64():
    g = torch.Generator().manual_seed(3)
    K_ref, R_ref, t_ref, K_src, R_src, t_src = _cams()
    K_ref = K_ref.copy(); K_ref[:2] *= 0.25
    K_src = K_src.copy(); K_src[:2] *= 0.25                      # 5x7 source, 4x6 ref grid
    cams = t64(K_ref, R_ref, t_ref, K_src, R_src, t_src)
    feat = torch.randn(1, 2, 5, 7, dtype=torch.float64, generator=g, requires_grad=True)
    depths = torch.tensor([[1.7, 2.6, 4.1]], dtype=torch.float64, requires_grad=True)
    pix_depths = (2.0 + torch.rand(1, 2, 4, 6, dtype=torch.float64, generator=g)).requires_grad_(True)

    def f_sample(fe, d):
        return homography_warp(fe, *cams, d, out_hw=(4, 6))

    def f_pixel(fe, d):
        return homography_warp(fe, *cams, d)

    out = f_sample(feat, depths)
    assert out.abs().sum() > 0
    assert torch.autograd.gradcheck(f_sample, (feat, depths), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradcheck(f_pixel, (feat, pix_depths), eps=1e-6, atol=1e-6)
    # depth gradients are really non-zero
    gd, = torch.autograd.grad(f_sample(feat, depths).sum(), depths)
    assert gd.abs().sum() > 0


def test_channels_last_sampling_gives_the_same_values_and_gradients():
    """The CPU warp samples a channels-last copy of the features (faster): equal, to the bit, to
    sampling the plain layout, and so are the gradients."""
    K_ref, R_ref, t_ref, K_src, R_src, t_src = _cams()
    cams = t64(K_ref, R_ref, t_ref, K_src, R_src, t_src, dtype=torch.float32)
    feat = torch.randn(2, 32, HS, WS, generator=torch.Generator().manual_seed(0))
    depths = torch.tensor([[1.0, 2.5, 7.0], [1.5, 3.0, 6.0]])
    results = {}
    for flag in (False, True):
        f = feat.clone().requires_grad_()
        out = homography_warp(f, *[c.expand(2, *c.shape[1:]) for c in cams], depths, out_hw=(H, W),
                              channels_last=flag)
        out.pow(2).sum().backward()
        results[flag] = (out.detach(), f.grad)
    torch.testing.assert_close(results[True][0], results[False][0], rtol=0, atol=0)
    torch.testing.assert_close(results[True][1], results[False][1], rtol=1e-6, atol=1e-6)
