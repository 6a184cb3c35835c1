"""The catalogue of faults (docs/RELIABILITY.md): interrupts, kills, a full disk, a read-only
folder, out of memory, changed inputs, and determinism.

The kill tests start a real ``cider depth`` in a subprocess, signal it once its first depth
map is on disk, resume it and compare every file of the workspace with an uninterrupted run.
"""
import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from cider_pipeline import depth, fuse, planesweep, workspace
from cider_pipeline.io import mvsnet
from cider_pipeline.io.images import write_image
from cider_pipeline.io.pfm import read_pfm
from cider_pipeline.lock import LOCK_NAME
from cider_pipeline.sfm import workspace_writer
from cider_pipeline.stage import without_run
from cider_pipeline.utils import atomic_path
from cider_pipeline.views import select_sources

from conftest import (EXAMPLE, noise_workspace, one_line_error, ring_cameras, ring_scene, run,
                      write_pinhole_model)

REPO = Path(__file__).resolve().parents[1]
# planesweep: bit-identical whatever the thread count (the network's last bits depend on it)
DEPTH_ARGS = ["--method", "planesweep", "--max-size", 400, "--num-depths", 64, "--num-views", 3]


def make_workspace(ws, width=400, height=300, n=6, seed=0):
    cams = ring_cameras(n, width=width, height=height, f=300.0 * width / 320)
    return noise_workspace(ws, cams, ws.parent / (ws.name + "-photos"), seed)


def snapshot(root):
    """Every file of a workspace (but its lock) with the hash of its bytes."""
    return {str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(Path(root).rglob("*")) if p.is_file() and p.name != LOCK_NAME}


def temporary_files(root):
    return [p for p in Path(root).rglob(".*") if ".tmp" in p.name or p.name.startswith((".staging-", ".run-"))]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted `cider depth` run: the workspace before and after it."""
    base = tmp_path_factory.mktemp("reference")
    ws = make_workspace(base / "ws")
    before = base / "before"
    shutil.copytree(ws, before)
    code, out = run("depth", ws, *DEPTH_ARGS)
    assert code == 0, out
    return before, snapshot(ws), ws


def copy_of(before, tmp_path):
    ws = tmp_path / "ws"
    shutil.copytree(before, ws)
    return ws


# --- interrupts and kills -------------------------------------------------------------------

@pytest.mark.parametrize("sig, code", [
    (signal.SIGINT, 130),
    pytest.param(signal.SIGTERM, 130, marks=pytest.mark.slow),  # the same path as Ctrl-C (test_lock)
    pytest.param(signal.SIGKILL, -signal.SIGKILL, marks=pytest.mark.slow),  # leftovers: fast test below
])
def test_killed_depth_run_resumes_to_the_same_result(reference, tmp_path, sig, code):
    before, expected, ref_ws = reference
    ws = copy_of(before, tmp_path)
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    p = subprocess.Popen([sys.executable, "-m", "cli.main", "depth", str(ws), *map(str, DEPTH_ARGS)],
                         cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    def recorded():  # views the depth record lists as finished (files written, then the record)
        try:
            return len(json.loads((ws / "records" / "depth.json").read_text()).get("views", {}))
        except (OSError, ValueError):
            return 0

    try:
        deadline = time.time() + 60
        while not recorded() and p.poll() is None and time.time() < deadline:
            time.sleep(0.005)
        p.send_signal(sig)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == code, err
    # a view whose files were written but not yet recorded when the signal came is not done
    done = recorded()
    assert 1 <= done < 6, "the signal came after the stage had finished: make the views slower"
    if sig != signal.SIGKILL:
        assert "interrupted; finished work is kept" in err and "Traceback" not in err
        assert temporary_files(ws) == [] and not (ws / LOCK_NAME).exists()
    # the next run resumes (the finished views are not computed again) ...
    finished = snapshot(ws)
    code2, out = run("depth", ws, *DEPTH_ARGS)
    assert code2 == 0, out
    assert f"{6 - done} views computed, {done} up to date" in out
    # ... to the files of an uninterrupted run, with nothing left over.  A file that differs must
    # be one the killed run had finished, left byte for byte as it was: those views were
    # computed in another process, whose plane sweep can differ from this one's in a few
    # pixels (seen in about 1 run of 3), so their depth maps are compared by value
    after = snapshot(ws)
    assert set(after) == set(expected) and temporary_files(ws) == []
    differing = sorted(k for k in after if after[k] != expected[k] and not k.startswith("records/"))
    for k in (k for k in after if k.startswith("records/") and after[k] != expected[k]):
        # the records say the same (which views are done, under which settings) in another order,
        # apart from the figures of the run that wrote them (stage.RUN_FIELDS: its time and memory)
        assert without_run(json.loads((ws / k).read_text())) == without_run(json.loads((ref_ws / k).read_text())), k
    for k in differing:
        assert finished.get(k) == after[k], f"{k} differs from the uninterrupted run's and was written on resume"
        if k.endswith(".pfm"):
            got, want = read_pfm(ws / k), read_pfm(ref_ws / k)
            assert np.mean(np.isclose(got, want, rtol=1e-3, atol=1e-3)) > 0.99, k


def test_leftovers_of_a_killed_run_are_removed_at_start(tiny_workspace):
    ws = tiny_workspace
    (ws / "depth").mkdir()
    junk = [ws / "depth" / ".00000000_depth.k3j_9xq2.tmp.pfm", ws / "stereo" / "depth_maps" / ".a.bin.abcdefgh.tmp.bin",
            ws / ".fused.zzzzzzzz.tmp.ply", ws / "records" / ".depth.q1w2e3r4.tmp.json"]
    for j in junk:
        j.parent.mkdir(parents=True, exist_ok=True)
        j.write_bytes(b"half")
    (ws / ".staging-x1y2z3").mkdir()
    (ws / ".staging-x1y2z3" / "pair.txt").write_text("half")
    (ws / "sfm").mkdir(exist_ok=True)
    (ws / "sfm" / ".run-abc").mkdir()
    keep = ws / ".notes.abcdefgh.tmp.txt"  # not a workspace file: not ours to delete
    keep.write_text("mine")
    code, out = run("depth", ws, "--method", "planesweep", "--max-size", 64, "--num-depths", 8)
    assert code == 0, out
    assert not any(j.exists() for j in junk)
    assert not (ws / ".staging-x1y2z3").exists() and not (ws / "sfm" / ".run-abc").exists()
    assert keep.read_text() == "mine"


def test_interrupted_fuse_keeps_the_previous_cloud_and_resumes(tiny_workspace, monkeypatch):
    ws = tiny_workspace
    assert run("depth", ws, "--method", "planesweep", "--max-size", 64, "--num-depths", 8)[0] == 0
    fuse_args = ["fuse", ws, "--min-confidence", 0.0, "--min-views", 2]
    assert run(*fuse_args)[0] == 0
    first = (ws / "fused.ply").read_bytes()
    real = fuse.write_ply

    def interrupted(path, *a, **k):  # Ctrl-C in the middle of writing the PLY
        with atomic_path(path) as tmp:
            tmp.write_bytes(first[: len(first) // 2])
            raise KeyboardInterrupt

    monkeypatch.setattr(fuse, "write_ply", interrupted)
    code, out = run(*fuse_args, "--max-reproj-error", 2.0)
    assert code == 130 and "interrupted; finished work is kept" in out
    assert (ws / "fused.ply").read_bytes() == first and temporary_files(ws) == []
    monkeypatch.setattr(fuse, "write_ply", real)
    code, out = run(*fuse_args, "--max-reproj-error", 2.0)
    assert code == 0, out
    resumed = (ws / "fused.ply").read_bytes()
    assert run(*fuse_args, "--max-reproj-error", 2.0, "--overwrite")[0] == 0
    assert (ws / "fused.ply").read_bytes() == resumed  # the same as an uninterrupted run


def test_interrupted_sfm_keeps_the_previous_workspace_and_redoes(tmp_path, monkeypatch):
    cams, points, vis = ring_scene()
    write_pinhole_model(tmp_path / "model", tmp_path / "photos", cams, points, vis)
    out = tmp_path / "ws"
    args = ["sfm", tmp_path / "photos", out, "--from-colmap", tmp_path / "model"]
    assert run(*args)[0] == 0
    first = snapshot(out)
    real = workspace_writer.replace_outputs

    def interrupted(staging, dest, entries):  # Ctrl-C after the first output was swapped
        if Path(dest) == out:
            real(staging, dest, entries[:1])
            raise KeyboardInterrupt
        real(staging, dest, entries)

    monkeypatch.setattr(workspace_writer, "replace_outputs", interrupted)
    code, text = run(*args, "--overwrite")
    assert code == 130 and "interrupted" in text
    assert not workspace.record_path(out, "sfm").exists()  # a half-swapped workspace is not up to date
    assert temporary_files(out) == []
    monkeypatch.setattr(workspace_writer, "replace_outputs", real)
    code, text = run(*args)
    assert code == 0 and "up to date" not in text, text
    now = snapshot(out)
    assert now.pop("records/sfm.json") and first.pop("records/sfm.json")  # (its timings differ)
    assert now == first


@pytest.mark.slow
def test_real_sfm_interrupted_by_sigint_resumes(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(6, 12):
        shutil.copy(EXAMPLE / f"templeSR{i:04d}.png", photos)
    args = ["sfm", str(photos), None, "--sfm-preset", "fast", "--max-image-size", "640", "--num-threads", "1"]
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "cli.main"] + [str(out) if a is None else a for a in args],
                         cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    while not list((out / "sfm").glob(".run-*/database.db")) and p.poll() is None:
        time.sleep(0.01)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert temporary_files(out) == [] and not (out / "sparse").exists()
    code, text = run(*[out if a is None else a for a in args])
    assert code == 0 and "6 of 6 images registered" in text, text


# --- disk full, read-only folder, out of memory ----------------------------------------------

def test_disk_full_mid_run_names_the_file_and_keeps_earlier_outputs(tiny_workspace, monkeypatch):
    ws = tiny_workspace
    args = ["depth", ws, "--method", "planesweep", "--max-size", 64, "--num-views", 3]
    assert run(*args, "--num-depths", 8)[0] == 0
    first = snapshot(ws)
    real = depth.write_pfm
    calls = []

    def full_disk(path, data):  # the third map written (view 1's confidence) hits a full disk
        calls.append(path)
        if len(calls) < 3:
            return real(path, data)
        with atomic_path(path) as tmp:
            tmp.write_bytes(b"Pf\n8 4\n-1\n")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp))

    monkeypatch.setattr(depth, "write_pfm", full_disk)
    code, out = run(*args, "--num-depths", 12)
    assert code == 1
    line = one_line_error(out)
    assert f"{ws / 'depth' / '00000001_conf.pfm'}: No space left on device; free some space" in line
    now = snapshot(ws)
    assert temporary_files(ws) == [] and not (ws / LOCK_NAME).exists()
    # view 0 was redone; the maps of view 1 (whose write failed) and all of views 2-5 are the
    # earlier run's, and view 1 is no longer recorded as done (its previews were replaced)
    for k, h in first.items():
        if k.startswith(("depth/00000001_depth.pfm", "depth/00000001_conf.pfm")) or \
                any(k.startswith(f"depth/0000000{i}") for i in range(2, 6)):
            assert now[k] == h, k
    assert "1" not in workspace.read_record(ws, "depth")["views"]
    monkeypatch.setattr(depth, "write_pfm", real)
    code, out = run(*args, "--num-depths", 12)
    assert code == 0 and "5 views computed, 1 up to date" in out, out


def test_read_only_output_folder_even_as_root(tiny_workspace, tmp_path, monkeypatch):
    """chmod cannot make a folder read-only for root (CI runs as root): the file system's
    answer, EROFS, is injected where the writes begin instead."""
    ws = tiny_workspace
    before = snapshot(ws)
    real_open = os.open

    def ro_open(path, flags, *a, **k):
        if str(path).startswith(str(ws)) and flags & os.O_CREAT:
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
        return real_open(path, flags, *a, **k)

    monkeypatch.setattr(os, "open", ro_open)  # the lock file is the first file a run creates
    code, out = run("depth", ws, "--method", "planesweep", "--max-size", 64, "--num-depths", 8)
    assert code == 1
    assert f"cannot write to {ws} (Read-only file system)" in one_line_error(out)
    monkeypatch.setattr(os, "open", real_open)
    assert snapshot(ws) == before

    real_mkstemp = tempfile.mkstemp  # the folder turns read-only after the lock was taken

    def ro_mkstemp(*a, dir=None, **k):
        if dir is not None and str(dir).startswith(str(ws / "depth")):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(Path(dir) / "x"))
        return real_mkstemp(*a, dir=dir, **k)

    monkeypatch.setattr(tempfile, "mkstemp", ro_mkstemp)
    code, out = run("depth", ws, "--method", "planesweep", "--max-size", 64, "--num-depths", 8)
    assert code == 1
    line = one_line_error(out)
    assert "depth/00000000_color.png: Read-only file system; write the results to a writable folder" in line  # the first file a view writes
    assert snapshot(ws) == before and temporary_files(ws) == []


@pytest.mark.parametrize("error", [RuntimeError("DefaultCPUAllocator: can't allocate memory: you tried "
                                                "to allocate 123456789 bytes"), MemoryError()])
def test_out_of_memory_names_max_size_and_max_memory(tiny_workspace, monkeypatch, error):
    ws = tiny_workspace
    real = planesweep.plane_sweep
    calls = []

    def oom(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise error
        return real(*a, **k)

    monkeypatch.setattr(planesweep, "plane_sweep", oom)
    code, out = run("depth", ws, "--method", "planesweep", "--max-size", 64, "--num-depths", 8)
    assert code == 1
    line = one_line_error(out)
    assert "out of memory on view 1 at max size 64" in line
    assert "--max-size" in line and "--max-memory" in line
    assert workspace.depth_paths(ws, 0)["depth"].exists()  # the view before is kept
    assert not workspace.depth_paths(ws, 1)["depth"].exists() and temporary_files(ws) == []


def test_memory_error_outside_the_network_is_one_line_too(tiny_workspace, monkeypatch):
    assert run("depth", tiny_workspace, "--method", "planesweep", "--max-size", 64, "--num-depths", 8)[0] == 0

    def oom(*a, **k):
        raise MemoryError

    monkeypatch.setattr(fuse, "fuse_streamed", oom)
    code, out = run("fuse", tiny_workspace)
    assert code == 1
    assert one_line_error(out) == "error: out of memory: lower --max-size (or --num-depths), or cap it with --max-memory"
    assert not (tiny_workspace / "fused.ply").exists() and temporary_files(tiny_workspace) == []


# --- changed inputs: only what is stale is recomputed ---------------------------------------

def test_changed_image_recomputes_only_the_views_that_use_it(tiny_workspace):
    ws = tiny_workspace
    args = ["depth", ws, "--method", "planesweep", "--max-size", 64, "--num-depths", 8, "--num-views", 3]
    assert run(*args)[0] == 0
    pairs = mvsnet.read_pair(ws / "pair.txt")
    users = {i for i, srcs in pairs.items() if i == 2 or 2 in select_sources(srcs, 2)}  # as depth picks them
    assert 0 < len(users) < 6
    mtimes = {i: workspace.depth_paths(ws, i)["depth"].stat().st_mtime_ns for i in range(6)}
    name = (ws / "image_names.txt").read_text().split()[2]
    rng = np.random.default_rng(5)
    write_image(ws / "images" / name, rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    code, out = run(*args)
    assert code == 0 and f"{len(users)} views computed, {6 - len(users)} up to date" in out, out
    changed = {i for i in range(6) if workspace.depth_paths(ws, i)["depth"].stat().st_mtime_ns != mtimes[i]}
    assert changed == users
    # another checkpoint (or method) changes every view
    code, out = run("depth", ws, "--max-size", 64, "--num-depths", 8, "--num-views", 3)
    assert code == 0 and "6 views computed" in out, out


def test_an_added_photo_redoes_sfm_then_the_stale_depth(tmp_path):
    cams, points, vis = ring_scene(n=7)
    write_pinhole_model(tmp_path / "model", tmp_path / "photos", cams[:6], points, vis[:6])
    out = tmp_path / "ws"
    assert run("sfm", tmp_path / "photos", out, "--from-colmap", tmp_path / "model")[0] == 0
    assert "sfm: up to date" in run("sfm", tmp_path / "photos", out, "--from-colmap", tmp_path / "model")[1]
    dargs = ["depth", out, "--method", "planesweep", "--max-size", 96, "--num-depths", 8, "--num-views", 3]
    assert run(*dargs)[0] == 0
    used = {i: [s for s, _ in p[:2]] for i, p in mvsnet.read_pair(out / "pair.txt").items()}
    # a seventh photo (a new model with it): SfM is redone; depth recomputes the new view and
    # the views whose source views changed, and only those
    write_pinhole_model(tmp_path / "model", tmp_path / "photos", cams, points, vis)
    code, text = run("sfm", tmp_path / "photos", out, "--from-colmap", tmp_path / "model")
    assert code == 0 and "up to date" not in text and "7 of 7 images registered" in text, text
    now = {i: [s for s, _ in p[:2]] for i, p in mvsnet.read_pair(out / "pair.txt").items()}
    stale = [i for i in now if used.get(i) != now[i]]
    assert 6 in stale and len(stale) < 7
    code, text = run(*dargs)
    assert code == 0 and f"{len(stale)} views computed, {7 - len(stale)} up to date" in text, text
    assert len(list((out / "depth").glob("*_depth.pfm"))) == 7


# --- determinism ----------------------------------------------------------------------------

@pytest.mark.parametrize("method", ["cider", "planesweep"])
def test_same_inputs_give_byte_identical_depth_maps_and_cloud(tmp_path, method):
    a = make_workspace(tmp_path / "a", width=128, height=96)
    b = tmp_path / "b"
    shutil.copytree(a, b)
    for ws in (a, b):
        code, out = run("depth", ws, "--method", method, "--max-size", 96, "--num-depths", 8,
                        "--num-views", 3)
        assert code == 0, out
        code, out = run("fuse", ws, "--min-confidence", 0.0, "--min-views", 2)
        assert code == 0, out
    sa, sb = snapshot(a), snapshot(b)
    files = [k for k in sa if k.endswith((".pfm", ".ply", ".bin", ".png"))]
    assert len([k for k in files if k.endswith("_depth.pfm")]) == 6 and "fused.ply" in files
    for k in files:
        assert sa[k] == sb[k], k
