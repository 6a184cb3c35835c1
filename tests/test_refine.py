"""Photometric refinement to 1/2 and full resolution (cider_pipeline.refine) on exactly rendered scenes.

The scene: a textured background plane z = Z_BG and, in front of its left part, a textured
foreground plane z = Z_FG ending at world x = EDGE_X (a depth step).  Every image is rendered by
intersecting each pixel-centre ray with the planes, so the true depth of every reference pixel at
any resolution is known.  The coarse map given to the refinement is what the network's 1/4 grid
would see, made worse: every depth off by 0.3 of a plane spacing, and the coarse pixels that
straddle the edge blended halfway between foreground and background (the flying points of a 1/4
map).
"""
import math

import cv2
import numpy as np
import pytest
from conftest import grey_network_input

from cider_pipeline.depth import depth_camera
from cider_pipeline.geometry import Camera
from cider_pipeline.model import FEATURE_OFFSET
from cider_pipeline.refine import SCALES, fine_camera, refine

Z_FG, Z_BG, EDGE_X = 4.0, 6.0, 0.05  # the edge at input column 97.9: inside a coarse pixel
DMIN, DMAX, D = 3.0, 9.0, 48
SOURCES = ((0.8, 0, 0), (-0.8, 0, 0), (0, 0.6, 0), (0, -0.6, 0))
W, H, FOCAL = 192, 128, 150.0


def _texture(rng, n=600):
    tex = cv2.GaussianBlur(rng.random((n, n)).astype(np.float32), (0, 0), 1.2)
    return (tex - tex.min()) / (tex.max() - tex.min())


def true_depth(cam: Camera) -> np.ndarray:
    """Depth of every pixel of ``cam`` (a camera at the origin looking down +z, as the reference)."""
    uv = cam.pixel_grid()
    x_over_z = (uv[..., 0] - cam.K[0, 2]) / cam.K[0, 0]
    fg = x_over_z * Z_FG < EDGE_X - cam.center[0]
    return np.where(fg, Z_FG, Z_BG)


def render_step_scene(seed=0, noise=0.003):
    """(NetworkInput, cameras) of the step scene seen by a reference at the origin and 4 sources."""
    rng = np.random.default_rng(seed)
    tex_fg, tex_bg = _texture(rng), _texture(rng)
    step = 0.02
    K = np.array([[FOCAL, 0, W / 2], [0, FOCAL, H / 2], [0, 0, 1.0]])
    cams = [Camera(K, np.eye(3), -np.asarray(C, float), W, H) for C in [(0, 0, 0), *SOURCES]]
    imgs = []
    for cam in cams:
        uv = cam.pixel_grid()
        rays = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], -1) @ np.linalg.inv(K).T
        C = cam.center
        images = []
        for Z, tex in ((Z_FG, tex_fg), (Z_BG, tex_bg)):
            X = C + rays * (Z - C[2])
            gx = (X[..., 0] / step + tex.shape[1] / 2 - 0.5).astype(np.float32)
            gy = (X[..., 1] / step + tex.shape[0] / 2 - 0.5).astype(np.float32)
            images.append((cv2.remap(tex, gx, gy, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT), X))
        (img_fg, X_fg), (img_bg, _) = images
        img = np.where(X_fg[..., 0] < EDGE_X, img_fg, img_bg)
        imgs.append(np.clip(img + rng.normal(0, noise, img.shape), 0.01, 1).astype(np.float32))
    return grey_network_input(imgs, cams, DMIN, DMAX, (W, H)), cams


def coarse_maps(inp, bias_planes=0.3):
    """A network-like 1/4 map: every depth off by ``bias_planes`` plane spacings (nearer), the
    coarse pixels straddling the edge blended halfway; confidence 0.9, 0.5 at the edge."""
    cam4 = depth_camera(inp.ref_camera, FEATURE_OFFSET)
    # the true depth of the 4x4 input pixels each coarse pixel covers
    full = true_depth(inp.ref_camera)
    blocks = full[: cam4.height * 4, : cam4.width * 4].reshape(cam4.height, 4, cam4.width, 4)
    lo, hi = blocks.min(axis=(1, 3)), blocks.max(axis=(1, 3))
    edge = lo != hi
    depth = np.where(edge, 0.5 * (lo + hi), lo)
    spacing = (1 / DMIN - 1 / DMAX) / (D - 1)
    depth = 1.0 / (1.0 / depth + bias_planes * spacing)
    conf = np.where(edge, 0.5, 0.9)
    return depth.astype(np.float32), conf.astype(np.float32), cam4, edge


@pytest.fixture(scope="module")
def scene():
    return render_step_scene()


def test_quarter_is_the_coarse_map_unchanged(scene):
    inp, _ = scene
    d4, c4, cam4, _ = coarse_maps(inp)
    d, c, cam = refine(inp, d4, c4, cam4, D, "quarter")
    assert d is d4 and c is c4 and cam is cam4


@pytest.mark.parametrize("resolution", ["half", "full"])
def test_refined_grid_and_camera(scene, resolution):
    inp, _ = scene
    d4, c4, cam4, _ = coarse_maps(inp)
    d, c, cam = refine(inp, d4, c4, cam4, D, resolution)
    s = SCALES[resolution]
    assert d.shape == c.shape == (math.ceil(H * s), math.ceil(W * s))
    assert (cam.width, cam.height) == (d.shape[1], d.shape[0])
    np.testing.assert_allclose(cam.K[:2], inp.ref_camera.K[:2] * s)
    np.testing.assert_allclose(cam.R, inp.ref_camera.R)


@pytest.mark.parametrize("resolution", ["half", "full"])
def test_refinement_removes_the_bias_on_the_planes(scene, resolution):
    """Away from the edge and the image border, the coarse map's 0.3-plane bias (about 0.9 %
    depth) is removed: the median error falls below 0.15 %, and 95 % are within 0.5 %."""
    inp, _ = scene
    d4, c4, cam4, _ = coarse_maps(inp)
    d, _, cam = refine(inp, d4, c4, cam4, D, resolution)
    gt = true_depth(cam)
    rel = np.abs(d - gt) / gt
    s = SCALES[resolution]
    u = np.arange(cam.width) + 0.5
    x_fg = (u - cam.K[0, 2]) / cam.K[0, 0] * Z_FG
    far_from_edge = np.abs(x_fg - EDGE_X) > 0.3  # world units at the foreground's depth
    border = int(24 * s)
    interior = np.zeros_like(gt, bool)
    interior[border:-border, border:-border] = True
    sel = interior & far_from_edge[None, :]
    coarse_rel = np.abs(1 / (1 / gt[sel] + 0.3 * (1 / DMIN - 1 / DMAX) / (D - 1)) - gt[sel]) / gt[sel]
    assert np.median(coarse_rel) > 0.005  # what the refinement starts from
    assert np.median(rel[sel]) < 0.0015
    assert np.mean(rel[sel] < 0.005) > 0.95


@pytest.mark.parametrize("resolution", ["half", "full"])
def test_edges_get_no_depth_between_foreground_and_background(scene, resolution):
    """The coarse pixels straddling the step are blended halfway; the refined map offers no blend
    across an edge, so no pixel ends between the two planes (a flying point), and next to the edge
    almost every pixel takes its own side's depth."""
    inp, _ = scene
    d4, c4, cam4, _ = coarse_maps(inp)
    d, _, cam = refine(inp, d4, c4, cam4, D, resolution)
    gt = true_depth(cam)
    rows = slice(int(20 * SCALES[resolution]), -int(20 * SCALES[resolution]))
    between = (d > Z_FG * 1.03) & (d < Z_BG * 0.97)
    assert between[rows].sum() == 0
    u = np.arange(cam.width) + 0.5
    x_fg = (u - cam.K[0, 2]) / cam.K[0, 0] * Z_FG
    band = np.abs(x_fg - EDGE_X) < 0.25  # the coarse edge pixels and their neighbours
    right = np.abs(d - gt) / gt < 0.02
    assert np.mean(right[rows][:, band]) > 0.9


def test_refined_confidence_is_the_chosen_coarse_pixels(scene):
    """Confidence is the network's, of the coarse pixel whose depth was kept: 0.9 on the planes,
    only values the coarse map has, and 0 where the depth is 0; no depth where no candidate has one."""
    inp, _ = scene
    d4, c4, cam4, edge = coarse_maps(inp)
    d4 = d4.copy()
    d4[:, :3] = 0  # no depth in the left columns
    c4 = np.where(d4 > 0, c4, 0).astype(np.float32)
    d, c, cam = refine(inp, d4, c4, cam4, D, "full")
    assert set(np.unique(c).tolist()) <= {0.0, np.float32(0.5).item(), np.float32(0.9).item()}
    assert np.mean(c[d > 0] == np.float32(0.9)) > 0.9
    assert np.all(c[d == 0] == 0)
    # fine columns 0-5 have no coarse depth among their 3 x 3 candidates (coarse columns <= 2 + 1)
    assert (d[:, :6] == 0).all()


def test_band_processing_gives_the_one_piece_result(scene, monkeypatch):
    inp, _ = scene
    d4, c4, cam4, _ = coarse_maps(inp)
    d1, c1, _ = refine(inp, d4, c4, cam4, D, "full")
    import cider_pipeline.refine as refine_module
    monkeypatch.setattr(refine_module, "BAND_ROWS", 17)
    d2, c2, _ = refine(inp, d4, c4, cam4, D, "full")
    np.testing.assert_array_equal(d1, d2)
    np.testing.assert_array_equal(c1, c2)


def test_unknown_resolution_is_refused(scene):
    inp, _ = scene
    d4, c4, cam4, _ = coarse_maps(inp)
    with pytest.raises(ValueError, match="resolution"):
        refine(inp, d4, c4, cam4, D, "eighth")


def test_fine_camera_is_the_reference_scaled():
    cam = Camera(np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]]), np.eye(3), np.zeros(3), 101, 81)
    f = fine_camera(cam, 0.5)
    assert (f.width, f.height) == (51, 41)
    np.testing.assert_allclose(f.K[:2], cam.K[:2] * 0.5)
