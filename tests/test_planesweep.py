"""The plane-sweep baseline (cider_pipeline.planesweep) on exactly rendered plane scenes.

Every image is rendered by intersecting each pixel-centre ray with the plane z = Z0 and sampling
a smooth random texture at the hit point (bicubic), so the true depth of every reference pixel
is Z0.  Z0 lies 0.4 of a plane spacing away from a hypothesis, and a spacing is ~2.9 % depth:
winner-take-all alone is off by ~1.2 %, so passing "within 1 %" needs the sub-plane refinement.
"""
import math

import cv2
import numpy as np
import torch
from conftest import grey_network_input

from cider_pipeline.geometry import Camera
from cider_pipeline.model import depth_to_ordinal
from cider_pipeline.planesweep import (DEPTH_MAP_OFFSET, peak_ratio_confidence, plane_sweep,
                                       refine_ordinal)

Z0, DMIN, DMAX, D = 5.0, 3.0, 9.0, 40
SOURCES = ((1.5, 0, 0), (-1.5, 0, 0), (0, 1.2, 0), (0, -1.2, 0))


def render_plane_scene(W=160, H=128, f=120.0, flat_x=None, pad=(0, 0), seed=0, noise=0.004):
    """NetworkInput of a textured plane z = Z0 seen by a reference at the origin and 4 sources.

    Where the plane's x > ``flat_x`` it is untextured (constant grey).  ``pad`` adds
    (right, bottom) zero padding like ``prepare_input`` (K unchanged).
    """
    rng = np.random.default_rng(seed)
    step, n = 0.05, 400  # texture grid on the plane
    tex = cv2.GaussianBlur(rng.random((n, n)).astype(np.float32), (0, 0), 1.5)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    cams = [Camera(K, np.eye(3), -np.asarray(C, float), W, H) for C in [(0, 0, 0), *SOURCES]]
    imgs = []
    for cam in cams:
        X = cam.backproject(cam.pixel_grid(), np.full((H, W), Z0))
        gx = (X[..., 0] / step + n / 2 - 0.5).astype(np.float32)
        gy = (X[..., 1] / step + n / 2 - 0.5).astype(np.float32)
        img = cv2.remap(tex, gx, gy, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
        if flat_x is not None:
            img = np.where(X[..., 0] > flat_x, 0.5, img)
        img = np.clip(img + rng.normal(0, noise, img.shape), 0.01, 1)  # > 0: not padding
        canvas = np.zeros((H + pad[1], W + pad[0]), np.float32)
        canvas[:H, :W] = img
        imgs.append(canvas)
    return grey_network_input(imgs, cams, DMIN, DMAX, (W, H)), cams


def quarter_plane_x(cam, h, w):
    """World x of the plane point seen by each pixel of the 1/4-resolution output."""
    q = cam.scaled(0.25, width=w, height=h)
    return q.backproject(q.pixel_grid(), np.full((h, w), Z0))[..., 0]


def test_hypotheses_do_not_contain_the_true_depth():
    k = float(depth_to_ordinal(torch.tensor(Z0), DMIN, DMAX, D))
    assert 0.3 < k - math.floor(k) < 0.7  # WTA alone is off by >= 0.3 plane (~0.9 %)


def test_recovers_plane_and_confidence_tracks_texture():
    inp, cams = render_plane_scene(flat_x=0.8)
    depth, conf = plane_sweep(inp, D, "cpu")
    assert depth.shape == conf.shape == (128 // 4, 160 // 4)
    assert depth.dtype == conf.dtype == np.float32
    assert DEPTH_MAP_OFFSET == 0.0
    x = quarter_plane_x(cams[0], *depth.shape)
    textured, flat = x < 0.8 - 0.3, x > 0.8 + 0.3  # whole 5x5 patches on one side
    assert textured.sum() > 500 and flat.sum() > 100
    rel = np.abs(depth / Z0 - 1)
    assert np.mean(rel[textured] < 0.01) > 0.9
    assert np.median(rel[textured]) < 0.005
    assert np.median(conf[textured]) > 0.8
    assert np.median(conf[flat]) < 0.3
    assert np.median(conf[flat]) < np.median(conf[textured]) - 0.5
    assert np.all((conf >= 0) & (conf <= 1))


def test_ratio_confidence_tracks_texture():
    inp, cams = render_plane_scene(flat_x=0.8)
    depth, conf = plane_sweep(inp, D, "cpu", confidence="ratio")
    x = quarter_plane_x(cams[0], *depth.shape)
    assert np.median(conf[x < 0.5]) > 0.7
    assert np.median(conf[x > 1.1]) < 0.2


def test_chunking_does_not_change_the_result():
    inp, _ = render_plane_scene(W=96, H=64)
    d1, c1 = plane_sweep(inp, D, "cpu")
    d2, c2 = plane_sweep(inp, D, "cpu", chunk=7)
    np.testing.assert_allclose(d1, d2, rtol=1e-5)
    np.testing.assert_allclose(c1, c2, atol=1e-5)


def test_padding_gets_no_depth_and_changes_nothing():
    plain, _ = render_plane_scene(W=128, H=96)
    padded, _ = render_plane_scene(W=128, H=96, pad=(32, 32))
    d0, c0 = plane_sweep(plain, D, "cpu")
    depth, conf = plane_sweep(padded, D, "cpu")
    assert d0.shape == (24, 32) and depth.shape == (128 // 4, 160 // 4)
    assert np.all(depth[24:] == 0) and np.all(depth[:, 32:] == 0)
    assert np.all(conf[24:] == 0) and np.all(conf[:, 32:] == 0)
    np.testing.assert_allclose(depth[:24, :32], d0, rtol=1e-5)
    np.testing.assert_allclose(conf[:24, :32], c0, atol=1e-5)
    assert np.mean(np.abs(d0 / Z0 - 1) < 0.01) > 0.75  # rims: sources see less


def test_refine_ordinal_is_exact_on_a_parabola():
    j = torch.arange(20, dtype=torch.float32).view(20, 1, 1)
    cost = (j - torch.tensor([[10.3, 4.8]])) ** 2 + 1.0        # (20, 1, 2)
    best, k = refine_ordinal(cost)
    assert best.tolist() == [[10, 5]]
    np.testing.assert_allclose(k.numpy(), [[10.3, 4.8]], atol=1e-4)
    # at the ends of the range no refinement
    _, k0 = refine_ordinal((j - 0.0) ** 2)
    assert float(k0) == 0.0


def test_peak_ratio_confidence():
    j = torch.arange(32, dtype=torch.float32).view(32, 1, 1)
    one = 1.0 - 0.9 * torch.exp(-((j - 10) ** 2) / 4)               # one deep minimum
    two = torch.minimum(one, 1.0 - 0.9 * torch.exp(-((j - 25) ** 2) / 4))  # two equal minima
    flat = torch.ones_like(j) + 0.001 * torch.sin(j)
    c = peak_ratio_confidence(torch.cat([one, two, flat], dim=2))[0]
    assert c[0] > 0.85
    assert c[1] < 0.05
    assert c[2] < 0.01
