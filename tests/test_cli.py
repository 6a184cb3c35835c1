"""The CLI's answers to bad input: one line on stderr, a non-zero exit, nothing destroyed."""
import os
import shutil
import subprocess
import sys

import pytest
import torch

from cider_pipeline.io.images import write_image
from cider_pipeline.io.ply import read_ply
from cider_pipeline.model import CIDER, PRESETS
from cider_pipeline.model.checkpoint import save_checkpoint
from cider_pipeline.train.synthetic import SceneConfig, generate_scene

from conftest import EXAMPLE, one_line_error, run


def test_missing_photo_folder(tmp_path):
    code, out = run("sfm", tmp_path / "nope", tmp_path / "out")
    assert code == 1
    assert "does not exist" in one_line_error(out)
    assert not (tmp_path / "out" / "sparse").exists()


def test_folder_without_images(tmp_path):
    (tmp_path / "p").mkdir()
    (tmp_path / "p" / "notes.txt").write_text("hello")
    code, out = run("sfm", tmp_path / "p", tmp_path / "out")
    assert code == 1
    assert "no images" in one_line_error(out).lower()


def test_fewer_than_three_images(tmp_path):
    p = tmp_path / "p"
    p.mkdir()
    for name in sorted(os.listdir(EXAMPLE))[:2]:
        shutil.copy(EXAMPLE / name, p / name)
    code, out = run("sfm", p, tmp_path / "out")
    assert code == 1
    assert "at least 3" in one_line_error(out)


def test_corrupt_images_leave_too_few(tmp_path):
    p = tmp_path / "p"
    p.mkdir()
    for name in sorted(os.listdir(EXAMPLE))[:2]:
        shutil.copy(EXAMPLE / name, p / name)
    (p / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 20)
    (p / "empty.jpg").write_bytes(b"")
    code, out = run("sfm", p, tmp_path / "out")
    assert code == 1
    assert "only 2 usable image(s) of 4" in one_line_error(out)
    assert not (tmp_path / "out" / "sparse").exists()


def test_depth_on_a_folder_that_is_not_a_workspace(tmp_path):
    (tmp_path / "ws").mkdir()
    code, out = run("depth", tmp_path / "ws")
    assert code == 1
    assert "cider sfm" in one_line_error(out)


def test_depth_on_missing_folder(tmp_path):
    code, out = run("depth", tmp_path / "nothing")
    assert code == 1
    assert "does not exist" in one_line_error(out)


def test_fuse_before_depth(tiny_workspace):
    code, out = run("fuse", tiny_workspace)
    assert code == 1
    assert "cider depth" in one_line_error(out)


@pytest.mark.parametrize("content", [b"", b"not a checkpoint at all", b"PK\x03\x04garbage"])
def test_checkpoint_that_is_not_one(tiny_workspace, tmp_path, content):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(content)
    code, out = run("depth", tiny_workspace, "--checkpoint", bad, "--max-size", 64, "--num-depths", 8)
    assert code == 1
    line = one_line_error(out)
    assert "bad.pt: not a torch checkpoint file" in line
    assert not list(tiny_workspace.glob("depth/*.pfm"))  # refused before any view is computed


def test_checkpoint_of_another_network(tiny_workspace, tmp_path):
    ck = tmp_path / "base.pt"
    save_checkpoint(ck, CIDER(PRESETS["base"]), PRESETS["base"], {})
    sd = torch.load(ck, weights_only=True)
    sd["config"] = PRESETS["cider"].to_dict()  # claims to be CIDER, holds Base's weights
    torch.save(sd, ck)
    code, out = run("depth", tiny_workspace, "--checkpoint", ck, "--max-size", 64, "--num-depths", 8)
    assert code == 1
    line = one_line_error(out)
    assert "base.pt: state dict does not fit the" in line and "shape mismatch" in line
    assert not list(tiny_workspace.glob("depth/*.pfm"))


def test_missing_checkpoint_file(tiny_workspace, tmp_path):
    code, out = run("depth", tiny_workspace, "--checkpoint", tmp_path / "none.pt")
    assert code == 1
    assert "none.pt: checkpoint file not found" in one_line_error(out)


def test_too_few_views_is_refused(tiny_workspace):
    code, out = run("depth", tiny_workspace, "--num-views", 1)
    assert code == 1
    assert "--num-views must be at least 2" in one_line_error(out)
    assert not (tiny_workspace / "depth").exists()


def test_depth_then_fuse_on_tiny_workspace_and_resume(tiny_workspace):
    args = ["depth", tiny_workspace, "--max-size", 64, "--num-depths", 8, "--num-views", 3]
    code, out = run(*args)
    assert code == 0, out
    pfms = sorted((tiny_workspace / "depth").glob("*_depth.pfm"))
    assert len(pfms) == 6
    mtimes = [p.stat().st_mtime_ns for p in pfms]
    code, out = run(*args)
    assert code == 0 and "6 up to date" in out, out
    assert [p.stat().st_mtime_ns for p in pfms] == mtimes
    # a changed setting recomputes
    code, out = run("depth", tiny_workspace, "--max-size", 64, "--num-depths", 12, "--num-views", 3)
    assert code == 0 and "6 views computed" in out, out
    fuse_args = ["fuse", tiny_workspace, "--min-confidence", 0.0, "--min-views", 2]
    code, out = run(*fuse_args)
    assert code == 0, out
    ply = tiny_workspace / "fused.ply"
    pts, _, _ = read_ply(ply)
    assert len(pts) > 0 and f"fuse: {len(pts)} points written to {ply}" in out, out
    first, mtime = ply.read_bytes(), ply.stat().st_mtime_ns
    # the same settings again: up to date, the cloud is not rewritten
    code, out = run(*fuse_args)
    assert code == 0, out
    assert ply.stat().st_mtime_ns == mtime
    # a bad normal angle is a one-line error that leaves the cloud alone
    code, out = run(*fuse_args, "--max-normal-error", -3)
    assert code == 1 and "max_normal_error must be an angle" in one_line_error(out)
    assert ply.read_bytes() == first
    # a changed fusion setting (the normals preset) fuses again
    code, out = run(*fuse_args, "--fuse-preset", "normals")
    assert code == 0, out
    assert ply.stat().st_mtime_ns != mtime


def test_console_script_reports_errors_without_traceback(tmp_path):
    exe = shutil.which("cider", path=os.path.dirname(sys.executable))
    if exe is None:
        pytest.skip("the cider console script is not installed in this environment")
    r = subprocess.run([exe, "sfm", str(tmp_path / "missing"), str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 1
    assert r.stderr.startswith("error:") and "does not exist" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_sfm_that_registers_too_few_images(tmp_path):
    p = tmp_path / "p"
    p.mkdir()
    # three photos of three different scenes (the temple, two rendered rooms): nothing to match
    shutil.copy(EXAMPLE / "templeSR0001.png", p / "a.png")
    for name, seed in (("b.png", 1), ("c.png", 2)):
        write_image(p / name, generate_scene(seed, SceneConfig(num_views=2, width=320, height=240)).images[0])
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("earlier results")
    code, out = run("sfm", p, tmp_path / "out", "--sfm-preset", "fast")
    assert code == 1
    line = one_line_error(out)
    # no model at all (what COLMAP finds for these three), or one of fewer than 3 images
    assert line.startswith(f"error: {p}: SfM found no model") or line.startswith(f"error: {p}: SfM registered only")
    assert (tmp_path / "out" / "keep.txt").read_text() == "earlier results"


def test_fuse_does_not_import_torch_without_a_cluster_or_memory_budget(tmp_path):
    # torch (~230 MB resident) is the depth stage's; fusion in one piece must not pay for it
    code = ("import sys\n"
            "from cli.entry import main\n"
            "try:\n"
            f"    main(['fuse', {str(tmp_path / 'none')!r}])\n"
            "except SystemExit:\n"
            "    pass\n"
            "print('torch' in sys.modules)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=os.path.dirname(
        os.path.dirname(os.path.abspath(__file__))))
    assert r.stdout.strip().splitlines()[-1] == "False", r.stdout + r.stderr
