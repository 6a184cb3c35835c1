"""The depth stage: input preparation (resize, pad, cameras), MVSNet folders, outputs."""
import numpy as np
import pytest
from click.testing import CliRunner

from cli.main import cli
from cider_pipeline import depth
from cider_pipeline import workspace as ws
from cider_pipeline.device import parse_memory
from cider_pipeline.geometry import Camera, fit_size, pad_size
from cider_pipeline.io import mvsnet
from cider_pipeline.io.colmap import read_colmap_array
from cider_pipeline.io.images import write_image
from cider_pipeline.io.pfm import read_pfm

from conftest import ring_cameras


def test_fit_and_pad_sizes():
    assert fit_size(640, 480, 1600) == (640, 480)        # never enlarged
    assert fit_size(3072, 2048, 1600) == (1600, 1067)
    assert pad_size(1600, 1067) == (1600, 1088)
    assert pad_size(33, 32) == (64, 32)


def make_views(tmp_path, sizes):
    """Views of one scene whose images have the given sizes (same camera, rescaled)."""
    base = ring_cameras(len(sizes), width=640, height=480, f=600.0)
    views = []
    for i, ((w, h), cam) in enumerate(zip(sizes, base)):
        cam = cam.resized_to(w, h)
        cam.depth_range = (1.0, 3.0)
        p = tmp_path / f"{i}.png"
        img = np.zeros((h, w, 3), np.uint8)
        img[:, :, 0] = (np.arange(w) * 255 // w)[None]
        write_image(p, img)
        views.append(ws.View(i, p.name, p, cam, []))
    return views


def test_prepare_input_resizes_pads_and_keeps_cameras_exact(tmp_path):
    views = make_views(tmp_path, [(640, 480), (800, 600), (320, 240)])
    inp = depth.prepare_input(views, 0, [1, 2], max_size=500)
    # reference 640x480 -> 500x375, padded to 512x384; sources fitted into that canvas
    assert inp.size == (500, 375)
    assert tuple(inp.images.shape) == (1, 3, 3, 384, 512)
    X = np.array([[0.05, -0.1, 0.2]])  # a world point seen by all views
    for k, v in enumerate(views):
        K = inp.K[0, k].double().numpy()
        cam = Camera(K, inp.R[0, k].double().numpy(), inp.t[0, k].double().numpy(), 512, 384)
        uv, _ = cam.project(X)
        uv0, _ = v.camera.project(X)
        # the same point lands at the same place of the resized image (scale of that view)
        s = cam.K[0, 0] / v.camera.K[0, 0]
        np.testing.assert_allclose(uv, uv0 * s, atol=1e-4)
    # padding is black, the image content is where the camera says
    assert float(inp.images[0, 0, :, 375:].abs().sum()) == 0
    assert float(inp.images[0, 0, 0, :375, :500].sum()) > 0


def test_depth_camera_offset():
    cam = Camera(np.array([[400.0, 0, 320], [0, 400, 240], [0, 0, 1]]), np.eye(3), np.zeros(3), 640, 480)
    d0 = depth.depth_camera(cam)
    d1 = depth.depth_camera(cam, offset=0.375)
    assert (d0.width, d0.height) == (160, 120)
    np.testing.assert_allclose(d0.K[0], [100, 0, 80])
    np.testing.assert_allclose(d1.K[:2, 2], [80.375, 60.375])
    # with the offset, depth pixel k looks along the ray of image coordinate 4k + 0.5
    X = cam.backproject(np.array([[4 * 7 + 0.5, 4 * 9 + 0.5]]), np.array([2.0]))
    uv, _ = d1.project(X)
    np.testing.assert_allclose(uv[0], [7.5, 9.5], atol=1e-9)


def write_mvsnet_folder(root, n=4, w=96, h=64):
    """A preprocessed-DTU-style folder: images/0000000N.jpg, cams with a 2-value depth line."""
    rng = np.random.default_rng(1)
    cams = ring_cameras(n, width=w, height=h, f=80.0)
    (root / "images").mkdir(parents=True)
    (root / "cams").mkdir()
    for i, c in enumerate(cams):
        write_image(root / "images" / f"{i:08d}.jpg", rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
        text = mvsnet.format_cam(c.extrinsic, c.K, 1.0, 3.0).splitlines()
        text[-1] = "1.0 0.2"  # DTU style: DEPTH_MIN DEPTH_INTERVAL only
        (root / "cams" / f"{i:08d}_cam.txt").write_text("\n".join(text) + "\n")
    mvsnet.write_pair(root / "pair.txt", [[((i + k) % n, 1.0) for k in (1, 2)] for i in range(n)])
    return cams


def test_depth_runs_on_an_mvsnet_folder(tmp_path):
    root = tmp_path / "scan1"
    write_mvsnet_folder(root)
    views = ws.load_views(root, num_depths=11)
    assert [v.name for v in views] == [f"{i:08d}.jpg" for i in range(4)]
    assert views[0].camera.depth_range == pytest.approx((1.0, 3.0))  # 1.0 + 0.2 * (11 - 1)
    r = CliRunner().invoke(cli, ["depth", str(root), "--num-depths", "11", "--num-views", "3",
                                 "--max-size", "96", "--resolution", "quarter"])
    assert r.exit_code == 0, r.output
    for v in views:
        p = ws.depth_paths(root, v.index)
        d, c = read_pfm(p["depth"]), read_pfm(p["conf"])
        assert d.shape == c.shape == (16, 24)
        assert np.all((d == 0) | ((d >= 1.0 - 1e-4) & (d <= 3.0 + 1e-4)))
        assert np.all((c >= 0) & (c <= 1))
        E, K, _ = mvsnet.read_cam(p["cam"])
        np.testing.assert_allclose(K[0, 0], v.camera.K[0, 0] / 4)
        # COLMAP-format maps beside them, same values
        cm = read_colmap_array(root / "stereo" / "depth_maps" / f"{v.name}.geometric.bin")
        np.testing.assert_array_equal(cm, d)
        assert p["depth_png"].exists() and p["conf_png"].exists()
    assert (root / "stereo" / "fusion.cfg").read_text().split() == [v.name for v in views]


def test_memory_budget_tiles_and_matches_untiled(tmp_path):
    """A budget below the view's need makes `cider depth` tile it; the maps equal the untiled
    ones to 1e-4 (relative and absolute; depths are 1..3), and a budget too small for any tile
    is an error that names --max-memory and --max-size."""
    out = {}
    for name, budget in (("untiled", "100G"), ("tiled", "60M")):
        root = tmp_path / name
        write_mvsnet_folder(root, w=512, h=384)
        s = depth.main(root, num_depths=11, num_views=3, max_size=512, views_subset=[0, 1],
                       resolution="quarter", progress=False, max_memory=budget)
        assert s["tiled"] == ([] if name == "untiled" else [0, 1])
        out[name] = [(read_pfm(ws.depth_paths(root, i)["depth"]), read_pfm(ws.depth_paths(root, i)["conf"]))
                     for i in (0, 1)]
    for (d0, c0), (d1, c1) in zip(out["untiled"], out["tiled"]):
        assert d0.shape == (96, 128) and d0.std() > 0.05
        np.testing.assert_allclose(d1, d0, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(c1, c0, rtol=1e-4, atol=1e-4)
    root = tmp_path / "tiny"
    write_mvsnet_folder(root, w=512, h=384)
    with pytest.raises(depth.CiderError, match="--max-memory") as e:
        depth.main(root, num_depths=11, num_views=3, max_size=512, progress=False, max_memory="2M")
    assert "--max-size" in str(e.value)
    assert parse_memory("1.5G") == int(1.5 * 2 ** 30) and parse_memory("500MiB") == 500 * 2 ** 20


def test_depth_restores_the_callers_determinism_setting(tiny_workspace):
    import torch

    from cider_pipeline import depth

    assert not torch.are_deterministic_algorithms_enabled()
    depth.main(tiny_workspace, method="planesweep", max_size=64, num_depths=8, num_views=2, progress=False)
    assert not torch.are_deterministic_algorithms_enabled()  # training later in the process stays fast


def test_depth_writes_colour_maps_that_fuse_uses(tiny_workspace, caplog):
    """`cider depth` writes each view's image at the depth resolution; `cider fuse` colours the
    points from it (the same PLY, byte for byte, as decoding the PNG photos) and falls back to the
    photo when the map is missing, older than the photo or of another size; a rerun of depth on
    up-to-date maps only adds missing colour maps."""
    import os

    from cider_pipeline import depth as depth_stage
    from cider_pipeline import fuse, raster
    from cider_pipeline.depth import read_depth_camera
    from cider_pipeline.io.images import read_image

    root = tiny_workspace
    depth_stage.main(root, num_depths=8, max_size=64, progress=False)
    views = ws.load_views(root)
    for v in views:
        cam = read_depth_camera(root, v)
        cmap = read_image(ws.depth_paths(root, v.index)["color"])
        np.testing.assert_array_equal(cmap, raster.colors_of_view(v.image_path, v.camera, cam))
    summary = fuse.main(root, min_views=1, min_confidence=0.0, progress=False)
    assert summary["num_points"] > 100
    with_maps = (root / "fused.ply").read_bytes()
    for v in views:
        ws.depth_paths(root, v.index)["color"].unlink()
    fuse.main(root, min_views=1, min_confidence=0.0, progress=False, overwrite=True)
    assert (root / "fused.ply").read_bytes() == with_maps

    summary = depth_stage.main(root, num_depths=8, max_size=64, progress=False)
    assert summary["computed"] == 0 and all(ws.depth_paths(root, v.index)["color"].exists() for v in views)

    v = views[0]
    cam = read_depth_camera(root, v)
    cpath = ws.depth_paths(root, v.index)["color"]
    photo = raster.colors_of_view(v.image_path, v.camera, cam)
    write_image(cpath, np.zeros_like(photo))
    assert not raster.colors_of_view(v.image_path, v.camera, cam, cpath).any()        # the map is used
    st = os.stat(v.image_path)
    os.utime(cpath, ns=(st.st_atime_ns, st.st_mtime_ns - 10**9))                        # older than the photo
    np.testing.assert_array_equal(raster.colors_of_view(v.image_path, v.camera, cam, cpath), photo)
    write_image(cpath, np.zeros((cam.height + 1, cam.width, 3), np.uint8))                # another size
    np.testing.assert_array_equal(raster.colors_of_view(v.image_path, v.camera, cam, cpath), photo)
    assert "is not the depth map's" in caplog.text


def test_depth_leaves_out_sources_far_below_the_best(tiny_workspace, monkeypatch):
    # pair.txt's third source of view 0 scores 1 % of its best: N = 4 uses two sources, and
    # --min-source-score 0 brings the third back (and makes the view's result out of date)
    from cider_pipeline import planesweep

    pairs = mvsnet.read_pair(tiny_workspace / "pair.txt")
    pairs[0] = [(1, 50.0), (5, 40.0), (2, 0.5), (3, 0.01)]
    mvsnet.write_pair(tiny_workspace / "pair.txt", [pairs[i] for i in range(len(pairs))])
    seen = {}
    orig = depth.prepare_input

    def recording(views, ref, sources, *a, **k):
        seen[ref] = list(sources)
        return orig(views, ref, sources, *a, **k)

    monkeypatch.setattr(depth, "prepare_input", recording)
    kw = dict(method="planesweep", max_size=64, num_depths=8, num_views=4, views_subset=[0], progress=False)
    depth.main(tiny_workspace, **kw)
    assert seen[0] == [1, 5]
    seen.clear()
    r = depth.main(tiny_workspace, min_source_score=0.0, **kw)
    assert seen[0] == [1, 5, 2] and r["computed"] == 1
    with pytest.raises(Exception, match="--min-source-score"):
        depth.main(tiny_workspace, min_source_score=1.5, **kw)


@pytest.mark.parametrize("kind", ["depth", "conf", "color"])
@pytest.mark.parametrize("damage", ["truncated", "zeroed", "deleted", "another view's"])
def test_a_damaged_finished_map_is_found_and_recomputed_to_the_same_bytes(tiny_workspace, kind, damage, caplog):
    from conftest import run

    root = tiny_workspace
    args = ("depth", root, "--method", "planesweep", "--max-size", 64, "--num-depths", 8)
    assert run(*args)[0] == 0
    target, other = ws.depth_paths(root, 1)[kind], ws.depth_paths(root, 2)[kind]
    original = target.read_bytes()
    assert other.read_bytes() != original
    if damage == "truncated":
        target.write_bytes(original[: len(original) // 2])
    elif damage == "zeroed":
        target.write_bytes(bytes(len(original)))
    elif damage == "deleted":
        target.unlink()
    else:
        target.write_bytes(other.read_bytes())
    code, out = run("check", root)
    assert code == 1 and f"depth/{target.name}" in out
    code, out = run(*args)
    # named in a warning; a colour map (a resampled photo) is made again alone, the maps with the view
    assert code == 0 and ("0" if kind == "color" else "1") + " views computed" in out
    assert damage == "deleted" or f"depth/{target.name}" in out
    assert target.read_bytes() == original
    assert run("check", root) == (0, run("check", root)[1]) and "is intact" in run("check", root)[1]


@pytest.mark.parametrize("resolution, scale", [("half", 0.5), ("full", 1.0)])
def test_refined_resolution_writes_every_map_at_that_size(tiny_workspace, resolution, scale):
    """`--resolution half|full`: depth, confidence, colour and COLMAP maps all on the finer grid,
    with the camera of that grid (the network input's scaled); fusion reads them; going back to
    `quarter` recomputes every view (the resolution is part of a view's settings)."""
    from cider_pipeline import depth as depth_stage
    from cider_pipeline import fuse
    from cider_pipeline.depth import read_depth_camera
    from cider_pipeline.io.colmap import read_colmap_array
    from cider_pipeline.io.images import read_image
    from cider_pipeline.io.pfm import read_pfm

    root = tiny_workspace
    s = depth_stage.main(root, num_depths=8, max_size=64, resolution=resolution, progress=False)
    assert s["resolution"] == resolution and s["computed"] == 6
    for v in ws.load_views(root):
        p = ws.depth_paths(root, v.index)
        h, w = int(48 * scale), int(64 * scale)
        assert read_pfm(p["depth"]).shape[:2] == read_pfm(p["conf"]).shape[:2] == (h, w)
        assert read_image(p["color"]).shape[:2] == (h, w)
        assert read_colmap_array(root / ws.STEREO / "depth_maps" / f"{v.name}.geometric.bin").shape[:2] == (h, w)
        cam = read_depth_camera(root, v)
        np.testing.assert_allclose(cam.K[:2], v.camera.K[:2] * scale, rtol=1e-5)
    assert fuse.main(root, min_views=1, min_confidence=0.0, progress=False)["num_points"] > 0
    s = depth_stage.main(root, num_depths=8, max_size=64, resolution="quarter", progress=False)
    assert s["computed"] == 6
    assert read_pfm(ws.depth_paths(root, 0)["depth"]).shape[:2] == (12, 16)


def test_unknown_resolution_is_refused_by_the_cli_and_the_library(tiny_workspace):
    from conftest import run

    code, out = run("depth", tiny_workspace, "--resolution", "eighth")
    assert code == 2 and "eighth" in out and "Traceback" not in out
    with pytest.raises(depth.CiderError, match="unknown resolution"):
        depth.main(tiny_workspace, resolution="eighth", progress=False)
