"""Shared fixtures: paths to the real data beside the repo, and a tiny workspace made here."""
from pathlib import Path

import numpy as np
import pytest

from cider_pipeline.geometry import Camera, look_at
from cider_pipeline.io.images import write_image

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
EXAMPLE = REPO / "examples" / "templeSparseRing" / "images"


def ring_cameras(n=6, radius=2.0, width=64, height=48, f=60.0, height_z=0.5):
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n * 0.5  # half a ring: neighbours overlap well
        c = np.array([radius * np.cos(a), radius * np.sin(a), height_z])
        R, t = look_at(c, np.zeros(3))
        K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
        cams.append(Camera(K, R, t, width, height, name=f"view{i:02d}.png"))
    return cams


def noise_workspace(ws, cams, photos, seed=0):
    """A workspace at ``ws`` of noise images (written to ``photos``) seen by ``cams``, with
    points on the unit sphere's front as the SfM points."""
    from cider_pipeline.sfm import write_workspace_from_cameras

    rng = np.random.default_rng(seed)
    photos.mkdir(parents=True)
    paths = []
    for c in cams:
        p = photos / c.name
        write_image(p, rng.integers(0, 255, (c.height, c.width, 3), dtype=np.uint8))
        paths.append(p)
    d = rng.normal(size=(400, 3))
    pts = d / np.linalg.norm(d, axis=1, keepdims=True)
    vis = []
    for c in cams:
        uv, z = c.project(pts)
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < c.width) & (uv[:, 1] >= 0) & (uv[:, 1] < c.height)
        ok &= (pts @ (c.center / np.linalg.norm(c.center))) > 0  # the front of the sphere
        vis.append(np.nonzero(ok)[0])
    write_workspace_from_cameras(ws, paths, cams, pts, vis)
    return ws


@pytest.fixture
def tiny_workspace(tmp_path):
    """A workspace of 6 noise images with ring cameras and points on a unit sphere."""
    return noise_workspace(tmp_path / "ws", ring_cameras(), tmp_path / "photos")


def run(*args):
    """Invoke the CLI in-process: (exit code, output)."""
    from click.testing import CliRunner

    from cli.main import cli

    r = CliRunner().invoke(cli, [str(a) for a in args])
    return r.exit_code, r.output


def one_line_error(out):
    """The single 'error:' line of a CLI output (asserting there is exactly one and no traceback)."""
    lines = [ln for ln in out.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in out, out
    return lines[0]
