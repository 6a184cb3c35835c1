"""Synthetic scene generator: exact depth, photo-consistency, determinism, writing."""
from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from cider_pipeline.geometry import Camera, look_at
from cider_pipeline.io.images import read_image, write_image
from cider_pipeline.io.mvsnet import read_cam, read_pair
from cider_pipeline.io.pfm import read_pfm
from cider_pipeline.train import textures as tx
from cider_pipeline.train.synthetic import (RIGS, Renderer, SceneConfig, SceneObject, generate_dataset,
                                            generate_scene, make_shape, quad, tabletop_objects,
                                            write_scene_mvsnet)

TINY = dict(width=128, height=96, num_views=3)


def _camera(scale: float = 1.0) -> Camera:
    K = np.array([[110.0, 0, 70.3], [0, 104.0, 41.7], [0, 0, 1]])
    C = np.array([0.3, -2.0, 1.0]) * scale
    R, t = look_at(C, np.array([0.1, 0.2, 0.0]) * scale)
    return Camera(K, R, t, 128, 96)


@pytest.mark.parametrize("scale", [1.0, 40.0])
def test_plane_depth_is_exact(scale):
    # a large slanted plane through P0 with normal n
    n = np.array([0.2, -0.5, 1.0])
    n /= np.linalg.norm(n)
    P0 = np.array([0.1, 0.2, 0.0]) * scale
    e1 = np.cross(n, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    big = 100.0 * scale
    V, T = quad(P0 - big * e1 - big * e2, 2 * big * e1, 2 * big * e2)
    ob = SceneObject(V, T, tx.WeakTexture(np.random.default_rng(0)))
    cam = _camera(scale)
    rgb, depth = Renderer([ob]).render(cam, {"position": cam.center, "ambient": 0.5, "diffuse": 0.5})
    assert depth.dtype == np.float32 and depth.shape == (96, 128)

    def rays(offset):  # camera-frame rays with z = 1 through (c + offset, r + offset)
        u, v = np.meshgrid(np.arange(128) + offset, np.arange(96) + offset)
        return np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.K).T

    def analytic(offset):  # n . (C + z R^T m) = n . P0
        return (n @ P0 - n @ cam.center) / ((rays(offset) @ cam.R) @ n)

    z = analytic(0.5)  # pixel centres at +0.5
    assert np.all(z > 0) and np.all(depth > 0)
    assert np.max(np.abs(depth - z) / z) < 1e-4
    # the test can tell the pixel convention apart: integer pixel centres would be far off
    assert np.max(np.abs(analytic(0.0) - z) / z) > 1e-3
    # and depth is z along the axis, not the distance to the camera centre
    distance = z * np.linalg.norm(rays(0.5), axis=-1)
    assert np.max(np.abs(distance - z) / z) > 1e-2
    assert np.all(rgb > 0)


def _warp(scene, ref, src, factor=1.0, mask=None):
    """Mean abs difference between the reference and the source warped with GT depth."""
    cr, cs = scene.cameras[ref], scene.cameras[src]
    dr = scene.depths[ref].astype(np.float64)
    ds = scene.depths[src].astype(np.float64)
    X = cr.backproject(cr.pixel_grid(), dr * factor)
    uv, zs = cs.project(X)
    mx = (uv[..., 0] - 0.5).astype(np.float32)  # cv2.remap: pixel centres at integers
    my = (uv[..., 1] - 0.5).astype(np.float32)
    warped = cv2.remap(scene.images[src].astype(np.float32), mx, my, cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT)
    if mask is None:  # visible in both: all four bilinear taps see the same surface
        H, W = dr.shape
        x0, y0 = np.floor(mx).astype(int), np.floor(my).astype(int)
        mask = (dr > 0) & (zs > 0) & (x0 >= 0) & (y0 >= 0) & (x0 + 1 < W) & (y0 + 1 < H)
        xa, ya = np.clip(x0, 0, W - 2), np.clip(y0, 0, H - 2)
        for dy in (0, 1):
            for dx in (0, 1):
                z = ds[ya + dy, xa + dx]
                mask &= (z > 0) & (np.abs(z - zs) <= 0.01 * zs)
    diff = np.abs(warped - scene.images[ref].astype(np.float32)).mean(axis=-1)
    return float(diff[mask].mean()), mask


@pytest.mark.parametrize("rig,seed", [("ring", 0), ("hemisphere", 1), ("sideways", 2)])
def test_warping_with_gt_depth_reproduces_reference(rig, seed):
    scene = generate_scene(seed, SceneConfig(rig=rig, appearance_changes=False, **TINY))
    src = scene.pairs[0][0][0]
    good, mask = _warp(scene, 0, src)
    assert mask.mean() > 0.2  # enough overlap to mean something
    wrong, _ = _warp(scene, 0, src, 1.05, mask)
    assert good < 3.0
    assert wrong > 2.0 * good


def test_appearance_changes_are_present_but_mild():
    cfg = dict(rig="ring", **TINY)
    off = generate_scene(5, SceneConfig(appearance_changes=False, **cfg))
    on = generate_scene(5, SceneConfig(appearance_changes=True, **cfg))
    for a, b in zip(off.depths, on.depths):  # geometry is the same
        np.testing.assert_array_equal(a, b)
    d = [np.abs(a.astype(float) - b).mean() for a, b in zip(off.images, on.images)]
    assert min(d) > 0.3  # noise / exposure really applied
    assert max(d) < 15.0
    src = off.pairs[0][0][0]
    good, mask = _warp(off, 0, src)
    changed, _ = _warp(on, 0, src, 1.0, mask)
    assert changed < 12.0


def test_determinism():
    cfg = SceneConfig(width=64, height=48, num_views=2)
    a, b, c = generate_scene(7, cfg), generate_scene(7, cfg), generate_scene(8, cfg)
    for x, y in zip(a.images + a.depths, b.images + b.depths):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(a.cameras, b.cameras):
        np.testing.assert_array_equal(x.P, y.P)
    assert a.pairs == b.pairs and a.depth_ranges == b.depth_ranges
    assert not np.array_equal(a.images[0], c.images[0])
    assert not np.array_equal(a.depths[0], c.depths[0])


def test_scene_contents_and_variety():
    ranges, rigs = [], set()
    for seed in range(6):
        s = generate_scene(seed, SceneConfig(width=48, height=32, num_views=3))
        rigs.add(s.info["rig"])
        assert len(s.images) == len(s.depths) == len(s.cameras) == 3
        for img, d, cam, (lo, hi) in zip(s.images, s.depths, s.cameras, s.depth_ranges):
            assert img.shape == (32, 48, 3) and img.dtype == np.uint8
            assert d.shape == (32, 48) and d.dtype == np.float32
            assert np.all(d > 0) and np.all(np.isfinite(d))  # the room encloses everything
            assert 0 < lo < d.min() and d.max() < hi
            assert cam.depth_range == (lo, hi)
            assert (cam.width, cam.height) == (48, 32)
            fov = 2 * np.degrees(np.arctan(0.5 * 48 / cam.K[0, 0]))
            assert 39 < fov < 71
        for ref, srcs in enumerate(s.pairs):
            assert all(j != ref and 0 <= j < 3 and sc > 0 for j, sc in srcs)
            assert [sc for _, sc in srcs] == sorted([sc for _, sc in srcs], reverse=True)
        assert 1 <= s.info["num_objects"] <= 12
        ranges.append(s.depth_ranges[0][0])
    assert max(ranges) / min(ranges) > 5  # scene scale varies across scenes
    assert len(rigs) >= 2
    for rig in RIGS:  # every rig makes a valid scene
        s = generate_scene(11, SceneConfig(width=32, height=32, num_views=3, rig=rig))
        assert all(len(p) >= 1 for p in s.pairs[:1])


def test_textures_fade_with_footprint_and_photos(tmp_path):
    rng = np.random.default_rng(3)
    p = rng.uniform(-1, 1, (4000, 3))
    n = np.tile([0.0, 0.0, 1.0], (4000, 1))
    for kind in ("noise", "stripes", "checkers", "blobs", "repetitive"):
        t = tx.random_texture(np.random.default_rng(1), kind=kind)
        sharp = t(p, n, np.full(4000, 1e-4)).std(axis=0).max()
        blurred = t(p, n, np.full(4000, 10.0)).std(axis=0).max()
        assert sharp > 0.05, kind
        assert blurred < 0.5 * sharp, kind
    weak = tx.random_texture(np.random.default_rng(1), kind="weak")
    assert weak(p, n, np.full(4000, 1e-4)).std(axis=0).max() < 0.02
    # photo textures from a folder
    img = (np.random.default_rng(0).random((64, 80, 3)) * 255).astype(np.uint8)
    write_image(tmp_path / "a.png", img)
    s = generate_scene(2, SceneConfig(width=32, height=32, num_views=2, texture_dir=str(tmp_path)))
    assert "photo" in s.info["textures"]
    s = generate_scene(2, SceneConfig(family="tabletop", width=32, height=32, num_views=2, texture_dir=str(tmp_path),
                                      tabletop_photo_probability=1.0))
    assert s.info["textures"][:s.info["num_objects"]] == ["photo"] * s.info["num_objects"]
    s = generate_scene(2, SceneConfig(family="tabletop", width=32, height=32, num_views=2))
    assert "photo" not in s.info["textures"]


def test_write_and_generate_dataset_resume(tmp_path):
    cfg = SceneConfig(width=40, height=32, num_views=2)
    # a leftover of a crashed run (dead pid) is cleaned up
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = int(proc.stdout)
    stale = tmp_path / f".scene_00001.tmp-{dead}-abc"
    stale.mkdir(parents=True)
    paths = generate_dataset(tmp_path, 2, seed=3, config=cfg, progress=False)
    assert [p.name for p in paths] == ["scene_00000", "scene_00001"]
    assert not stale.exists()
    s0 = paths[0]
    for sub, name in (("images", "00000001.png"), ("cams", "00000001_cam.txt"), ("depths", "00000001.pfm")):
        assert (s0 / sub / name).is_file()
    ref = generate_scene([3, 0], cfg)
    np.testing.assert_array_equal(read_image(s0 / "images" / "00000000.png"), ref.images[0])
    np.testing.assert_array_equal(read_pfm(s0 / "depths" / "00000000.pfm"), ref.depths[0])
    E, K, (lo, hi) = read_cam(s0 / "cams" / "00000000_cam.txt")
    np.testing.assert_allclose(K, ref.cameras[0].K, rtol=1e-8)
    np.testing.assert_allclose(E, ref.cameras[0].extrinsic, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose((lo, hi), ref.depth_ranges[0], rtol=1e-8)
    assert read_pair(s0 / "pair.txt") == {i: [(j, pytest.approx(sc, rel=1e-5)) for j, sc in p]
                                          for i, p in enumerate(ref.pairs)}
    # resume: complete scenes are kept, a missing one is regenerated identically
    mtime = (s0 / "scene.json").stat().st_mtime_ns
    img1 = read_image(paths[1] / "images" / "00000000.png")
    shutil.rmtree(paths[1])
    generate_dataset(tmp_path, 3, seed=3, config=cfg, progress=False)
    assert (s0 / "scene.json").stat().st_mtime_ns == mtime
    np.testing.assert_array_equal(read_image(paths[1] / "images" / "00000000.png"), img1)
    assert (tmp_path / "scene_00002" / "scene.json").is_file()
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]
    # write_scene_mvsnet on its own
    out = write_scene_mvsnet(ref, tmp_path / "single")
    assert sorted(p.name for p in (out / "images").iterdir()) == ["00000000.png", "00000001.png"]


# --- tabletop scenes and the photo-like look -----------------------------------------------------

SMALL = dict(width=64, height=48, num_views=3)
MARGIN = 1.1 / 0.9  # depth_margins of SceneConfig


def _same(a, b) -> bool:
    return (all(np.array_equal(x, y) for x, y in zip(a.images + a.depths, b.images + b.depths))
            and all(np.array_equal(x.P, y.P) for x, y in zip(a.cameras, b.cameras))
            and a.pairs == b.pairs and a.depth_ranges == b.depth_ranges)


def test_tabletop_determinism_and_families():
    cfg = SceneConfig(family="tabletop", **SMALL)
    a, b, c = generate_scene(4, cfg), generate_scene(4, cfg), generate_scene(5, cfg)
    assert _same(a, b) and not _same(a, c)
    assert all(np.array_equal(x, y) for x, y in zip(a.backgrounds, b.backgrounds))
    assert a.info["family"] == "tabletop" and 1 <= a.info["num_objects"] <= 3
    # family 'room' is the default; 'mixed' draws the family apart from the scene's stream
    room = generate_scene(4, SceneConfig(**SMALL))
    assert room.backgrounds is None and room.info["family"] == "room"
    assert _same(room, generate_scene(4, SceneConfig(family="room", **SMALL)))
    assert _same(room, generate_scene(4, SceneConfig(family="mixed", tabletop_share=0.0, **SMALL)))
    assert _same(a, generate_scene(4, SceneConfig(family="mixed", tabletop_share=1.0, **SMALL)))
    fams = {generate_scene([0, i], SceneConfig(family="mixed", width=16, height=16, num_views=2)).info["family"]
            for i in range(8)}
    assert fams == {"room", "tabletop"}


def test_tabletop_depth_ranges_are_dtu_like_and_exclude_the_background():
    for seed in range(6):
        s = generate_scene(seed, SceneConfig(family="tabletop", **SMALL))
        for d, bg, (lo, hi) in zip(s.depths, s.backgrounds, s.depth_ranges):
            assert 1.2 * MARGIN <= hi / lo <= 2.5 * MARGIN, (seed, hi / lo)
            fg = d[~bg]
            assert fg.size and np.all(fg > 0)  # object and table pixels all have depth
            assert lo < fg.min() and fg.max() < hi
            z = d[bg]
            assert np.all((z == 0) | ((z >= lo) & (z <= hi)))  # background beyond the range: 0


@pytest.mark.parametrize("kind", ["black", "white", "uniform"])
def test_uniform_backgrounds_are_textureless(kind):
    cfg = SceneConfig(family="tabletop", tabletop_backgrounds=(kind,), appearance_changes=False,
                      vignetting=0.0, jpeg_probability=0.0, **SMALL)
    s = generate_scene(3, cfg)
    assert s.info["background"] == kind
    for img, d, bg in zip(s.images, s.depths, s.backgrounds):
        assert 0.05 < bg.mean() < 0.95
        assert np.all(d[bg] == 0)  # the dome is far beyond the range
        inner = cv2.erode(bg.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        px = img[inner].astype(float)
        assert px.std(axis=0).max() < 1.0
        assert np.abs(img[~bg].astype(float) - px.mean(axis=0)).max() > 20  # objects do differ
        mean = px.mean() / 255
        assert {"black": mean <= 0.05, "white": mean >= 0.78, "uniform": 0.1 < mean < 0.8}[kind]
    room = generate_scene(3, dataclasses.replace(cfg, tabletop_backgrounds=("room",)))
    assert max(img[bg].astype(float).std(axis=0).max() for img, bg in zip(room.images, room.backgrounds)) > 3


def test_objects_rest_on_the_table():
    touching = 0
    for seed in range(10):
        objects = tabletop_objects(np.random.default_rng(seed), 3, None)
        bottoms = np.array([ob.vertices[:, 2].min() for ob in objects])
        assert np.all(bottoms >= -1e-9)  # nothing sinks into the table top (z = 0)
        assert np.min(np.abs(bottoms)) < 1e-9
        touching += int(np.sum(np.abs(bottoms) < 1e-9))
        tops = [ob.vertices[:, 2].max() for ob in objects]
        for b in bottoms[np.abs(bottoms) > 1e-9]:  # stacked: on the top of another object
            assert any(b <= t + 1e-9 for t in tops)
    assert touching > 10
    s = generate_scene(1, SceneConfig(family="tabletop", **SMALL))
    assert np.min(np.abs(np.array(s.info["object_bottoms"]) - s.info["table_top"])) < 1e-9


def test_jpeg_changes_the_image_a_little():
    cfg = dict(family="tabletop", appearance_changes=False, **SMALL)
    raw = generate_scene(2, SceneConfig(jpeg_probability=0.0, **cfg))
    jpg = generate_scene(2, SceneConfig(jpeg_probability=1.0, **cfg))
    assert raw.info["jpeg_quality"] is None and 50 <= jpg.info["jpeg_quality"] <= 95
    for a, b in zip(raw.images, jpg.images):
        assert not np.array_equal(a, b)
        mse = np.mean((a.astype(float) - b) ** 2)
        assert 10 * np.log10(255 ** 2 / mse) > 25
    for a, b in zip(raw.depths, jpg.depths):
        np.testing.assert_array_equal(a, b)


def test_specular_highlight_moves_between_views():
    V, T, _ = make_shape("sphere", np.random.default_rng(0))
    light = {"position": np.array([1.5, -3.0, 3.0]), "ambient": 0.2, "diffuse": 0.8}
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    cams = []
    for a in (-0.6, 0.6):
        C = 4.0 * np.array([np.sin(a), -np.cos(a), 0.3])
        R, t = look_at(C, np.zeros(3))
        cams.append(Camera(K, R, t, 64, 48))

    def brightest(specular):
        ob = SceneObject(V, T, tx.UniformTexture([0.5, 0.5, 0.5]), smooth=True, specular=specular, shininess=40.0)
        r = Renderer([ob])
        pts = []
        for cam in cams:
            rgb, depth = r.render(cam, light)
            i = np.unravel_index(np.argmax(rgb.sum(axis=-1)), depth.shape)
            pts.append(cam.backproject(cam.pixel_grid()[i], depth[i]))
        return np.linalg.norm(pts[0] - pts[1])

    assert brightest(0.0) < 0.1  # Lambertian: the same surface point in both views
    assert brightest(0.5) > 0.3  # the highlight moves over the surface


def test_written_tabletop_scene_has_masks_and_reads(tmp_path):
    from cider_pipeline.train.dataset import MVSDataset

    s = generate_scene(0, SceneConfig(family="tabletop", tabletop_backgrounds=("black",), **SMALL))
    out = write_scene_mvsnet(s, tmp_path / "scene_00000")
    for i, bg in enumerate(s.backgrounds):
        m = read_image(out / "masks" / f"{i:08d}.png")
        m = m[..., 0] if m.ndim == 3 else m
        np.testing.assert_array_equal(m == 255, bg)
        assert set(np.unique(m)) <= {0, 255}
    ds = MVSDataset(tmp_path, num_views=2, num_depths=8)
    assert len(ds) == 3
    item = ds[0]
    assert item["images"].shape[0] == 2
    assert 0 < float(item["mask"].float().mean()) < 1  # background without depth
    room = generate_scene(0, SceneConfig(**SMALL))
    assert not (write_scene_mvsnet(room, tmp_path / "room") / "masks").exists()


# --- views written as they are rendered ------------------------------------------------------------

@pytest.mark.parametrize("family", ["room", "tabletop"])
def test_sink_gets_the_views_of_the_scene(family):
    cfg = SceneConfig(family=family, photo_look="all", **SMALL)
    ref = generate_scene(6, cfg)
    got = []
    streamed = generate_scene(6, cfg, sink=lambda k, img, d, cam, bg: got.append((k, img, d.copy(), cam, bg)))
    assert [g[0] for g in got] == list(range(cfg.num_views)) and streamed.images == []
    for k, img, d, cam, bg in got:
        np.testing.assert_array_equal(img, ref.images[k])
        np.testing.assert_array_equal(d, ref.depths[k])
        assert np.array_equal(cam.P, ref.cameras[k].P) and cam.depth_range == ref.depth_ranges[k]
        if family == "tabletop":
            np.testing.assert_array_equal(bg, ref.backgrounds[k])
        else:
            assert bg is None
    assert streamed.pairs == ref.pairs and streamed.depth_ranges == ref.depth_ranges
    # without view selection: no pairs, and nothing of the views is kept
    bare = generate_scene(6, cfg, sink=lambda *a: None, view_selection=False)
    assert bare.pairs is None and bare.depths == [] and bare.images == []
    assert bare.depth_ranges == ref.depth_ranges


def test_dataset_without_view_selection(tmp_path):
    cfg = SceneConfig(**SMALL)
    a = generate_dataset(tmp_path / "a", 1, seed=2, config=cfg, progress=False)[0]
    b = generate_dataset(tmp_path / "b", 1, seed=2, config=cfg, progress=False, view_selection=False)[0]
    assert (a / "pair.txt").is_file() and not (b / "pair.txt").exists()
    for sub in ("images", "cams", "depths"):
        for f in sorted((a / sub).iterdir()):
            assert f.read_bytes() == (b / sub / f.name).read_bytes(), f
    import json
    info_a, info_b = json.loads((a / "scene.json").read_text()), json.loads((b / "scene.json").read_text())
    assert "pairs" not in info_a and info_b.pop("pairs") is False and info_a == info_b


def test_memory_does_not_grow_with_the_views(tmp_path, monkeypatch):
    import tracemalloc
    from cider_pipeline.train import synthetic
    views, W, H = 40, 32, 24
    held, peaks = [], []
    write_view = synthetic.write_view

    def traced_write_view(out, k, *args):
        write_view(out, k, *args)
        held.append(tracemalloc.get_traced_memory()[0])  # what stays allocated after view k
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.reset_peak()

    monkeypatch.setattr(synthetic, "write_view", traced_write_view)
    cfg = SceneConfig(width=W, height=H, num_views=views, rig="sideways", num_objects=(1, 1))
    tracemalloc.start()
    try:
        generate_dataset(tmp_path, 1, seed=1, config=cfg, progress=False, view_selection=False)
    finally:
        tracemalloc.stop()
    assert len(held) == views
    # what keeping the views would add: an image (uint8 RGB) and a depth map (float32) each
    kept = (views - 1) * W * H * (3 + 4)
    assert max(held) - held[0] < kept / 10, (max(held) - held[0], kept)
    assert max(peaks[1:]) - peaks[1] < kept / 10, (max(peaks[1:]) - peaks[1], kept)
