"""The fusion stage (cider_pipeline.fuse.main) on workspaces of sphere views: the PLY, its
colours, the record and resuming, presets, masks, and the sources it checks."""
import logging

import numpy as np
import pytest

from cider_pipeline import fuse, workspace as ws
from cider_pipeline.geometry import camera_from_mvsnet
from cider_pipeline.io import mvsnet
from cider_pipeline.io.images import write_image
from cider_pipeline.io.pfm import read_pfm, write_pfm
from cider_pipeline.io.ply import read_ply
from cider_pipeline.utils import CiderError

from fuse_scenes import floater_scene, radial_error, ring_cameras, sphere_hits


def make_workspace(root, n=8, W=64, H=48):
    """A workspace of n sphere views: images at 2x the depth resolution, top hemisphere red."""
    cams = ring_cameras(n, W, H)
    (root / "images").mkdir(parents=True)
    pairs = []
    for i, cam in enumerate(cams):
        big = cam.scaled(2.0)
        d_big, X_big = sphere_hits(big)
        img = np.zeros((big.height, big.width, 3), np.uint8)
        img[(d_big > 0) & (X_big[..., 2] > 0)] = (230, 20, 20)
        img[(d_big > 0) & (X_big[..., 2] <= 0)] = (20, 20, 230)
        write_image(root / "images" / f"{i:08d}.png", img)
        mvsnet.write_cam(root / "cams" / mvsnet.cam_filename(i), big.extrinsic, big.K, 2.0, 6.0)
        p = ws.depth_paths(root, i)
        depth = sphere_hits(cam)[0]
        write_pfm(p["depth"], depth)
        write_pfm(p["conf"], (depth > 0).astype(np.float32))
        mvsnet.write_cam(p["cam"], cam.extrinsic, cam.K, 2.0, 6.0)
        order = sorted((j for j in range(n) if j != i), key=lambda j: -cam.viewing_direction @ cams[j].viewing_direction)
        pairs.append([(j, float(n - k)) for k, j in enumerate(order)])
    mvsnet.write_pair(root / "pair.txt", pairs)
    return cams


def expected_fusion(root, n, **kw):
    depths, confs, cams = [], [], []
    for i in range(n):
        p = ws.depth_paths(root, i)
        depths.append(read_pfm(p["depth"]))
        confs.append(read_pfm(p["conf"]))
        E, K, _ = mvsnet.read_cam(p["cam"])
        cams.append(camera_from_mvsnet(E, K, depths[-1].shape[1], depths[-1].shape[0]))
    pairs = mvsnet.read_pair(root / "pair.txt")
    sources = [[s for s, _ in pairs[i]] for i in range(n)]
    return fuse.fuse_views(depths, confs, cams, None, sources, **kw)


def test_main_writes_ply_and_resumes(tmp_path):
    root = tmp_path / "ws"
    make_workspace(root)
    s = fuse.main(root, progress=False)
    out = root / "fused.ply"
    expected = expected_fusion(root, 8)
    assert s["skipped"] is False and s["output"] == str(out)
    assert s["num_points"] == expected.stats["num_points"] > 1000
    assert s["views_histogram"] == expected.stats["views_histogram"]
    pts, cols, nrm = read_ply(out)
    assert len(pts) == s["num_points"]
    assert radial_error(pts).max() < 2e-3
    # colours come from the images (2x larger, resized to the depth grid, not flipped)
    top, bottom = pts[:, 2] > 0.15, pts[:, 2] < -0.15
    assert top.sum() > 100 and bottom.sum() > 100
    # (limb pixels are blended with the black background, so compare channels, not values)
    assert np.all(cols[top, 0] > 3 * cols[top, 2]) and np.median(cols[top, 0]) > 200
    assert np.all(cols[bottom, 2] > 3 * cols[bottom, 0]) and np.median(cols[bottom, 2]) > 200
    assert ws.read_record(root, "fuse")["settings"]["min_views"] == 3
    # without the normal check, the record's settings are those written before the option existed
    assert "max_normal_error" not in ws.read_record(root, "fuse")["settings"]
    assert s["settings"]["max_normal_error"] is None

    mtime = out.stat().st_mtime_ns
    again = fuse.main(root, progress=False)
    assert again["skipped"] is True and again["num_points"] == s["num_points"]
    assert again["views_histogram"] == s["views_histogram"]
    assert out.stat().st_mtime_ns == mtime
    assert fuse.main(root, progress=False, overwrite=True)["skipped"] is False
    changed = fuse.main(root, progress=False, min_views=4)
    assert changed["skipped"] is False
    assert changed["num_points"] == expected_fusion(root, 8, min_views=4).stats["num_points"]
    assert changed["num_points"] < s["num_points"]


def test_main_skips_views_without_depth(tmp_path, caplog):
    root = tmp_path / "ws"
    make_workspace(root)
    ws.depth_paths(root, 3)["depth"].unlink()
    with caplog.at_level(logging.WARNING, logger="cider"):
        s = fuse.main(root, progress=False)
    assert s["skipped_views"] == ["00000003.png"] and s["num_views"] == 7
    assert "view 3" in caplog.text and s["num_points"] > 0


def test_main_without_depth_maps(tmp_path):
    root = tmp_path / "ws"
    make_workspace(root, n=4)
    for i in range(4):
        ws.depth_paths(root, i)["depth"].unlink()
    with pytest.raises(CiderError, match="no depth maps in .*run 'cider depth' first"):
        fuse.main(root, progress=False)


def test_main_empty_result_writes_valid_ply(tmp_path):
    root = tmp_path / "ws"
    make_workspace(root, n=4)
    s = fuse.main(root, progress=False, min_confidence=2.0, output=tmp_path / "empty.ply")
    assert s["num_points"] == 0 and s["views_histogram"] == {}
    pts, cols, nrm = read_ply(tmp_path / "empty.ply")
    assert pts.shape == (0, 3) and cols.shape == (0, 3)


def test_presets_and_unknown_preset(tmp_path):
    assert set(fuse.confs) >= {"fast", "default", "normals", "high"}
    assert fuse.confs["default"]["min_confidence"] == 0.8 and fuse.confs["default"]["min_views"] == 3
    assert fuse.confs["default"]["max_normal_error"] is None      # the paper's rules: no normal check
    assert fuse.confs["normals"]["max_normal_error"] == 10.0      # COLMAP's
    root = tmp_path / "ws"
    make_workspace(root, n=4)
    with pytest.raises(CiderError, match="unknown fusion preset"):
        fuse.main(root, "nope", progress=False)
    # the normal check: fewer points; 0 turns the preset's check off; a new angle refuses the old result
    root = tmp_path / "ws8"
    make_workspace(root, n=8)
    base = fuse.main(root, progress=False)
    normals = fuse.main(root, "normals", progress=False)
    assert not normals["skipped"] and normals["settings"]["max_normal_error"] == 10.0
    assert normals["num_points"] < base["num_points"]
    wide = fuse.main(root, "normals", max_normal_error=30, progress=False)
    assert normals["num_points"] < wide["num_points"] < base["num_points"]
    off = fuse.main(root, "normals", max_normal_error=0, progress=False)
    assert off["settings"]["max_normal_error"] is None and off["num_points"] == base["num_points"]
    assert fuse.main(root, "normals", max_normal_error=0, progress=False)["skipped"]
    assert not fuse.main(root, max_normal_error=45, progress=False)["skipped"]
    with pytest.raises(CiderError, match="max_normal_error"):
        fuse.main(root, max_normal_error=-3, progress=False)


def make_floater_workspace(root):
    """A workspace of :func:`~fuse_scenes.floater_scene`'s five views: a square at z = 4 that
    views 3 and 4 see through to the plane z = 5."""
    cams, depths = floater_scene()
    (root / "images").mkdir(parents=True)
    for i, (cam, depth) in enumerate(zip(cams, depths)):
        write_image(root / "images" / f"{i:08d}.png", np.full((cam.height, cam.width, 3), 100, np.uint8))
        mvsnet.write_cam(root / "cams" / mvsnet.cam_filename(i), cam.extrinsic, cam.K, 3.0, 6.0)
        p = ws.depth_paths(root, i)
        write_pfm(p["depth"], depth)
        write_pfm(p["conf"], np.ones_like(depth))
        mvsnet.write_cam(p["cam"], cam.extrinsic, cam.K, 3.0, 6.0)
    mvsnet.write_pair(root / "pair.txt", [[(j, 1.0) for j in range(5) if j != i] for i in range(5)])


def test_free_space_check_in_the_presets(tmp_path):
    """The default preset drops the square that views see through; 'paper' (the MVSNet rules
    alone) and a margin of 0 keep it; a changed margin refuses the old result; a bad one is a
    one-line error."""
    assert fuse.confs["default"]["free_space_margin"] == 0.0075 and fuse.confs["default"]["free_space_views"] == 2
    assert fuse.confs["paper"]["free_space_margin"] is None
    root = tmp_path / "ws"
    make_floater_workspace(root)
    default = fuse.main(root, progress=False)
    z = read_ply(root / "fused.ply")[0][:, 2]
    assert default["free_space_dropped"] > 100 and len(z) > 300 and np.all(np.abs(z - 5.0) < 1e-3)
    paper = fuse.main(root, "paper", progress=False, output=root / "paper.ply")
    z_paper = read_ply(root / "paper.ply")[0][:, 2]
    assert paper["free_space_dropped"] is None
    assert paper["num_points"] == default["num_points"] + default["free_space_dropped"]
    assert np.sum(np.abs(z_paper - 4.0) < 1e-3) == default["free_space_dropped"]
    off = fuse.main(root, free_space_margin=0, progress=False, output=root / "off.ply")
    assert off["settings"]["free_space_margin"] is None and off["num_points"] == paper["num_points"]
    assert fuse.main(root, free_space_margin=0, progress=False, output=root / "off.ply")["skipped"]
    assert not fuse.main(root, free_space_margin=0.3, progress=False, output=root / "off.ply")["skipped"]
    for bad in ({"free_space_margin": -0.1}, {"free_space_margin": 1.0}, {"free_space_views": 0}):
        with pytest.raises(CiderError, match="free_space"):
            fuse.main(root, progress=False, **bad)


def test_main_with_object_masks(tmp_path, caplog):
    root = tmp_path / "ws"
    cams = make_workspace(root)
    full = fuse.main(root, progress=False)
    mdir = tmp_path / "masks"
    mdir.mkdir()
    for i, cam in enumerate(cams[:-1]):  # DTU-style names (000.png for 00000000.png); the last view has none
        big = cam.scaled(2.0)
        d_big, X_big = sphere_hits(big)
        write_image(mdir / f"{i:03d}.png", np.repeat(((d_big > 0) & (X_big[..., 2] > 0.1))[..., None] * 255,
                                                      3, -1).astype(np.uint8))
    with caplog.at_level(logging.WARNING, logger="cider"):
        s = fuse.main(root, progress=False, masks=mdir)
    assert "no mask for view 7" in caplog.text
    pts, _, _ = read_ply(root / "fused.ply")
    assert 0 < s["num_points"] < full["num_points"]
    # only the last view (no mask) can add points below z = 0.1; masked pixels are no evidence either
    below = pts[:, 2] < 0.05
    assert below.mean() < 0.1
    assert fuse.main(root, progress=False, masks=mdir)["skipped"] is True
    write_image(mdir / "000.png", np.zeros((96, 128, 3), np.uint8))  # a changed mask: fused again
    assert fuse.main(root, progress=False, masks=mdir)["skipped"] is False
    with pytest.raises(CiderError, match="does not exist"):
        fuse.main(root, progress=False, masks=tmp_path / "nope")


def test_main_checks_the_sources_depth_uses(tmp_path, monkeypatch):
    # view 0's sources after the first two score 1-2 % of the best: fusion leaves them out, as
    # `cider depth` does; min_source_score=0 brings them back (and the PLY is out of date)
    root = tmp_path / "ws"
    n = 8
    make_workspace(root, n)
    pairs = mvsnet.read_pair(root / "pair.txt")
    pairs[0] = [(s, sc if k < 2 else 0.1 / k) for k, (s, sc) in enumerate(pairs[0])]
    mvsnet.write_pair(root / "pair.txt", [pairs[i] for i in range(n)])
    seen = []
    orig = fuse.fuse_streamed

    def recording(shapes, load, sources, *a, **k):
        seen.append([list(s) for s in sources])
        return orig(shapes, load, sources, *a, **k)

    monkeypatch.setattr(fuse, "fuse_streamed", recording)
    fuse.main(root, progress=False)
    assert seen[-1][0] == [s for s, _ in pairs[0][:2]]
    assert all(seen[-1][i] == [s for s, _ in pairs[i]] for i in range(1, n))  # scores 8..2 of 8: all kept
    s = fuse.main(root, progress=False, min_source_score=0.0)
    assert not s["skipped"] and seen[-1][0] == [s_ for s_, _ in pairs[0]]
    with pytest.raises(CiderError, match="min_source_score"):
        fuse.main(root, progress=False, min_source_score=-1)
