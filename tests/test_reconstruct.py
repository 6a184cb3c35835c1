"""End to end: `cider reconstruct` on six photos of the bundled example, resumed, fused again in tiles (slow:
~1 min)."""
import shutil

import numpy as np
import pytest

from cider_pipeline.io.ply import read_ply
from cider_pipeline.workspace import load_views

from conftest import EXAMPLE, run

NAMES = [f"templeSR{i:04d}.png" for i in range(6, 12)]


@pytest.mark.slow
def test_reconstruct_six_views_then_resume(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    for n in NAMES:
        shutil.copy(EXAMPLE / n, photos / n)
    (photos / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))  # skipped with a warning
    (photos / "readme.txt").write_text("not a photo")
    out = tmp_path / "out"
    args = ["reconstruct", photos, out, "--sfm-preset", "fast", "--depth-preset", "fast",
            "--max-size", 320, "--num-depths", 64]
    code, text = run(*args)
    assert code == 0, text
    assert "corrupt.png" in text  # the warning names the skipped file
    assert "6 of 7 images registered" in text and "depth: 6 views computed, 0 up to date" in text, text
    assert "summary:" in text
    pts, cols, normals = read_ply(out / "fused.ply")
    assert len(pts) > 500, text
    assert cols.dtype == np.uint8 and normals.shape == pts.shape
    # the temple lies inside its bounding box up to the SfM similarity: check the cloud is
    # compact (no points at wild depths), relative to the camera ring's size
    views = load_views(out)
    centres = np.array([v.camera.center for v in views])
    ring = np.linalg.norm(centres - centres.mean(0), axis=1).mean()
    spread = np.linalg.norm(pts - np.median(pts, 0), axis=1)
    assert np.percentile(spread, 95) < 0.5 * ring
    before = (out / "fused.ply").read_bytes()
    code, text = run(*args)
    assert code == 0, text
    assert "sfm: up to date" in text and "depth: 0 views computed, 6 up to date" in text, text
    assert (out / "fused.ply").read_bytes() == before
    # fusion in tiles of space: only fusion runs again, and gives the same bytes
    (out / "fused.ply").unlink()
    code, text = run(*args, "--tiles", "2x2")
    assert code == 0, text
    assert "depth: 0 views computed, 6 up to date" in text and "in 4 tiles (2x2x1)" in text, text
    assert (out / "fused.ply").read_bytes() == before
