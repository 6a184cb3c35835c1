"""`cider fuse --tiles` and `--cluster ray` (cider_pipeline.fuse.main with tiles / a cluster):
the PLY bytes and the record's statistics of a run in one piece, tiles kept on disk until the
merge so that an interrupted run resumes with the tiles not done, bad options one-line errors,
and a real local Ray cluster of two workers giving the local run's bytes."""
import importlib.util
import logging

import pytest

from cider_pipeline import depth_cluster, fuse
from cider_pipeline import workspace as ws
from cider_pipeline.fuse import parts
from cider_pipeline.fuse import tiles as tiling
from cider_pipeline.utils import CiderError

from conftest import kill_a_worker, one_line_error, run
from test_fuse_main import make_workspace

needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed")


@pytest.fixture
def sphere_ws(tmp_path):
    root = tmp_path / "ws"
    make_workspace(root)
    fuse.main(root, progress=False)
    return root, (root / ws.FUSED).read_bytes(), ws.read_record(root, "fuse")


@pytest.mark.parametrize("tiles, margin", [(4, None), ("3x3", None), ("2x2x2", None), ("3x3", 0.0)])
def test_tiled_stage_writes_the_one_piece_ply_and_record(sphere_ws, tiles, margin, monkeypatch):
    root, one_bytes, one_record = sphere_ws
    out = root / "tiled.ply"
    if margin is not None:  # no margin: pixels left undecided, settled from the parts' files
        monkeypatch.setattr(tiling, "MARGIN_LINKS", margin)
    s = fuse.main(root, progress=False, tiles=tiles, output=out, overwrite=True)
    assert (s["tiles"]["undecided"] > 100) == (margin == 0.0)
    assert out.read_bytes() == one_bytes
    record = ws.read_record(root, "fuse")
    assert record["per_view"] == one_record["per_view"]
    assert record["summary"]["views_histogram"] == one_record["summary"]["views_histogram"]
    assert record["summary"]["free_space_dropped"] == one_record["summary"]["free_space_dropped"] is not None
    assert s["tiles"]["count"] == {4: 4, "3x3": 9, "2x2x2": 8}[tiles] and s["tiles"]["resumed"] == 0
    assert not (root / parts.PARTS_DIR).exists()  # the parts are removed once the PLY is written
    # the PLY is the one-piece run's: a one-piece request finds it up to date
    assert fuse.main(root, progress=False, output=out)["skipped"]


def test_an_interrupted_tiled_run_resumes_with_the_tiles_not_done(sphere_ws, monkeypatch):
    root, one_bytes, _ = sphere_ws
    monkeypatch.setattr(tiling, "MARGIN_LINKS", 0.0)  # the parts hold undecided pixels too
    real, calls = parts.run_tile, []

    def dies_at_the_third(job, index):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(index)
        return real(job, index)

    monkeypatch.setattr(parts, "run_tile", dies_at_the_third)
    with pytest.raises(KeyboardInterrupt):
        fuse.main(root, progress=False, tiles="3x3", overwrite=True)
    assert len(list((root / parts.PARTS_DIR).glob("*.json"))) == 2
    monkeypatch.setattr(parts, "run_tile", real)
    s = fuse.main(root, progress=False, tiles="3x3", overwrite=True)
    assert s["tiles"]["resumed"] == 2
    assert (root / ws.FUSED).read_bytes() == one_bytes


def test_a_damaged_part_is_fused_again(sphere_ws, monkeypatch):
    root, one_bytes, _ = sphere_ws
    real = parts.run_tile
    monkeypatch.setattr(parts, "run_tile", lambda job, i: real(job, i) if i < 2 else (_ for _ in ()).throw(
        KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):
        fuse.main(root, progress=False, tiles=4, overwrite=True)
    npy = sorted((root / parts.PARTS_DIR).glob("*.npy"))[0]
    npy.write_bytes(npy.read_bytes()[:-27])  # one point short
    monkeypatch.setattr(parts, "run_tile", real)
    s = fuse.main(root, progress=False, tiles=4, overwrite=True)
    assert s["tiles"]["resumed"] == 1
    assert (root / ws.FUSED).read_bytes() == one_bytes


def test_bad_tiles_are_one_line_errors(sphere_ws):
    root = sphere_ws[0]
    for bad in ("0", "2xa", "1x2x3x4", "-3"):
        code, out = run("fuse", root, "--tiles", bad, "--overwrite")
        assert code != 0 and "--tiles" in one_line_error(out)
    with pytest.raises(CiderError):
        fuse.parse_tiles("x")
    assert fuse.parse_tiles("3x3") == (3, 3, 1) and fuse.parse_tiles("9") == 9 and fuse.parse_tiles((2, 1, 2)) == (2, 1, 2)
    code, out = run("fuse", root, "--workers", 2)
    assert code != 0 and "--cluster" in one_line_error(out)


def test_cli_tiles(sphere_ws):
    root, one_bytes, _ = sphere_ws
    code, out = run("fuse", root, "--tiles", "2x2", "--overwrite")
    assert code == 0, out
    assert "in 4 tiles (2x2x1)" in out
    assert (root / ws.FUSED).read_bytes() == one_bytes


@pytest.mark.slow  # about 17 s, most of it Ray starting
@needs_ray
def test_cluster_of_two_workers_gives_the_local_bytes(sphere_ws):
    """A real local Ray cluster (two worker processes on 127.0.0.1, what --cluster ray starts)."""
    root, one_bytes, one_record = sphere_ws
    s = fuse.main(root, progress=False, cluster=depth_cluster.RayCluster(None, 2, 1), overwrite=True)
    assert s["cluster"]["workers"] == 2 and s["tiles"]["count"] == 4  # 2 tiles per worker
    assert (root / ws.FUSED).read_bytes() == one_bytes
    assert ws.read_record(root, "fuse")["per_view"] == one_record["per_view"]


@needs_ray
def test_an_address_nothing_answers_at_is_a_one_line_error(sphere_ws):
    code, out = run("fuse", sphere_ws[0], "--cluster", "ray=127.0.0.1:9", "--overwrite")
    assert code != 0 and "cannot reach the Ray cluster" in one_line_error(out)


def test_a_part_with_a_changed_byte_is_fused_again(sphere_ws, monkeypatch):
    root, one_bytes, _ = sphere_ws
    real = parts.run_tile
    monkeypatch.setattr(parts, "run_tile", lambda job, i: real(job, i) if i < 1 else (_ for _ in ()).throw(
        KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):
        fuse.main(root, progress=False, tiles=4, overwrite=True)
    npy = next((root / parts.PARTS_DIR).glob("*.npy"))
    data = bytearray(npy.read_bytes())
    data[-5] ^= 0xFF  # the last point's bytes, the size unchanged
    npy.write_bytes(bytes(data))
    monkeypatch.setattr(parts, "run_tile", real)
    assert fuse.main(root, progress=False, tiles=4, overwrite=True)["tiles"]["resumed"] == 0
    assert (root / ws.FUSED).read_bytes() == one_bytes


def test_max_memory_picks_the_tiles(sphere_ws):
    root, one_bytes, _ = sphere_ws
    s = fuse.main(root, progress=False, max_memory=2 ** 30, overwrite=True)  # room for one tile
    assert s["tiles"]["count"] == 1 and (root / ws.FUSED).read_bytes() == one_bytes
    s = fuse.main(root, progress=False, max_memory=1_700_000, overwrite=True)  # tables of 8 views: 1.35 MB
    assert s["tiles"]["count"] > 1 and (root / ws.FUSED).read_bytes() == one_bytes
    code, out = run("fuse", root, "--max-memory", "100K", "--overwrite")
    assert code != 0 and "--max-memory" in one_line_error(out)
    code, out = run("fuse", root, "--max-memory", "1G", "--tiles", 4, "--overwrite")
    assert code != 0 and "not both" in one_line_error(out)


def test_tiles_that_must_fuse_the_whole_scene_say_so(sphere_ws, monkeypatch, caplog):
    """A margin past the scene's box: every tile fuses the whole scene (nothing undecided), the
    same bytes, and a warning that one piece is faster."""
    root, one_bytes, _ = sphere_ws
    monkeypatch.setattr(tiling, "MARGIN_LINKS", 1000.0)
    with caplog.at_level(logging.WARNING, logger="cider"):
        s = fuse.main(root, progress=False, tiles=4, overwrite=True)
    assert (root / ws.FUSED).read_bytes() == one_bytes
    assert s["tiles"]["undecided"] == 0
    assert "4 of 4 tiles had to fuse the whole scene" in caplog.text


@pytest.mark.slow  # Ray starting, and tiles of 640x480 maps
@needs_ray
@pytest.mark.skipif(not __import__("sys").platform.startswith("linux"), reason="finds the worker in /proc")
def test_a_worker_killed_mid_tile_and_the_run_still_gives_the_local_bytes(tmp_path):
    import threading

    root = tmp_path / "ws"
    make_workspace(root, n=12, W=640, H=480)
    fuse.main(root, progress=False)
    one_bytes = (root / ws.FUSED).read_bytes()
    result = {}

    def fuse_on_cluster():
        try:
            result["summary"] = fuse.main(root, progress=False, tiles=16, overwrite=True,
                                          cluster=depth_cluster.RayCluster(None, 2, 1))
        except BaseException as e:  # noqa: BLE001 - reported below
            result["error"] = e

    thread = threading.Thread(target=fuse_on_cluster)
    thread.start()
    killed = kill_a_worker(thread, b"ray::_tile_task", timeout=240, poll=0.01)  # a worker in the middle of a tile
    thread.join(timeout=600)
    assert killed is not None, "no worker was seen running a tile"
    assert "error" not in result, result.get("error")
    assert result["summary"]["tiles"]["count"] >= 16  # 16, or the few more a grid needs
    assert (root / ws.FUSED).read_bytes() == one_bytes
