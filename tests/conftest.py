"""Shared fixtures and helpers: the bundled example, the optional benchmark sets beside the repo,
small synthetic scenes (ring cameras, a COLMAP model of them) and workspaces made here, and the
CLI run in-process.

Every test that needs real photos of the temple reads ``examples/templeSparseRing`` (in the
repo).  The other benchmark sets (dtu_scan37, fountain-P11, dinoSparseRing, kermit, sacre_coeur)
are not shipped: they are read from ``../shared/data`` beside the repo, or from the folder named by
the environment variable ``CIDER_SHARED_DATA``, and a test that needs one skips, naming the folder
it did not find (:func:`shared_data`).
"""
import os
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cider_pipeline.geometry import Camera, look_at
from cider_pipeline.io import colmap as colmap_io
from cider_pipeline.io.images import write_image
from cider_pipeline.sfm.workspace_writer import write_workspace_from_cameras
from cli.main import cli

REPO = Path(__file__).resolve().parents[1]
EXAMPLE_ROOT = REPO / "examples" / "templeSparseRing"  # images/ and the GT cameras templeSR_par.txt
EXAMPLE = EXAMPLE_ROOT / "images"
SHARED_DATA = Path(os.environ.get("CIDER_SHARED_DATA") or REPO.parent / "shared" / "data")


def shared_data(name: str) -> Path:
    """The folder ``SHARED_DATA / name`` (e.g. ``"dtu_scan37"``, ``"kermit"``); the test is
    skipped, naming the folder, where it is missing."""
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"needs the benchmark folder {path} (not found; set CIDER_SHARED_DATA to the "
                    "folder holding it)")
    return path


# --- scenes and workspaces ----------------------------------------------------------------------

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


def noise_image(path, w=64, h=48, seed=0):
    rng = np.random.default_rng(seed)
    write_image(path, rng.integers(0, 255, (h, w, 3), dtype=np.uint8))


def ring_scene(n=6, num_points=120, seed=0, size=(320, 240)):
    """``n`` cameras on half a ring (neighbours about 15 degrees apart) around ``num_points``
    random points in a cube, and the indices of the points each camera sees."""
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / (2 * n)
        R, t = look_at([3 * np.cos(a), 3 * np.sin(a), 0.5], [0, 0, 0])
        K = np.array([[300.0, 0, size[0] / 2], [0, 300.0, size[1] / 2], [0, 0, 1]])
        cams.append(Camera(K, R, t, size[0], size[1], name=f"img{i:02d}.png"))
    points = rng.uniform(-0.4, 0.4, (num_points, 3))
    vis = []
    for c in cams:
        uv, z = c.project(points)
        ok = (z > 0) & (uv[:, 0] > 0) & (uv[:, 0] < c.width) & (uv[:, 1] > 0) & (uv[:, 1] < c.height)
        vis.append(np.flatnonzero(ok))
    return cams, points, vis


def write_pinhole_model(folder, image_dir, cams, points, vis):
    """A PINHOLE COLMAP model of ``cams`` in ``folder`` and a noise photo per camera in ``image_dir``."""
    image_dir.mkdir(parents=True, exist_ok=True)
    for i, c in enumerate(cams):
        noise_image(image_dir / c.name, c.width, c.height, seed=i)
    colmap_io.write_model(folder, cams, points, vis, [c.name for c in cams])


@pytest.fixture
def tiny_workspace(tmp_path):
    """A workspace of 6 noise images with ring cameras and points on a unit sphere."""
    return noise_workspace(tmp_path / "ws", ring_cameras(), tmp_path / "photos")


# --- the CLI ------------------------------------------------------------------------------------

def run(*args):
    """Invoke the CLI in-process: (exit code, output)."""
    r = CliRunner().invoke(cli, [str(a) for a in args])
    return r.exit_code, r.output


def one_line_error(out):
    """The single 'error:' line of a CLI output (asserting there is exactly one and no traceback)."""
    lines = [ln for ln in out.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in out, out
    return lines[0]


# --- rendered scenes as network inputs -----------------------------------------------------------

def grey_network_input(imgs, cams, dmin, dmax, size):
    """A NetworkInput of grey float images (the reference first) and their cameras, as
    ``prepare_input`` gives (3 equal channels; K at the images' resolution)."""
    import torch

    from cider_pipeline.depth import NetworkInput

    images = torch.from_numpy(np.stack(imgs))[:, None].expand(-1, 3, -1, -1)[None].contiguous()

    def T(a):
        return torch.from_numpy(np.stack(a)).float()[None]

    return NetworkInput(images=images, K=T([c.K for c in cams]), R=T([c.R for c in cams]),
                        t=T([c.t for c in cams]), depth_min=torch.tensor([dmin]),
                        depth_max=torch.tensor([dmax]), ref_camera=cams[0], size=size)


def _parent_pid(pid: int) -> int:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return 0


def ray_worker_pids(name: bytes) -> list[int]:
    """Process ids of this process's Ray workers whose process is named ``name`` (Ray names a
    worker's process after the actor's class, ``ray::DepthWorker``, or the task it runs,
    ``ray::_tile_task``); the local cluster's processes descend from this one. Linux (/proc)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes()
            except OSError:
                continue
            if cmd.startswith(name):
                p = int(d.name)
                while p > 1 and p != os.getpid():
                    p = _parent_pid(p)
                if p == os.getpid():
                    pids.append(int(d.name))
    return pids


def kill_a_worker(thread, name: bytes, ready=lambda: True, timeout: float = 120.0, poll: float = 0.05) -> int | None:
    """While ``thread`` runs: SIGKILL the first of :func:`ray_worker_pids` ``(name)`` seen once
    ``ready()`` holds; returns its pid (None if none was seen within ``timeout`` seconds)."""
    import signal
    import time

    deadline = time.time() + timeout
    while thread.is_alive() and time.time() < deadline:
        pids = ray_worker_pids(name) if ready() else []
        if pids:
            os.kill(pids[0], signal.SIGKILL)
            return pids[0]
        time.sleep(poll)
    return None
