"""The depth stage on a Ray cluster (cider_pipeline/depth_cluster.py): a real local cluster of two
worker processes on 127.0.0.1 computes ten views of examples/templeSparseRing (GT cameras) to the
bytes of a local run with the same thread count, still does when a worker is killed mid-run, and
an address nothing answers at is a one-line error.  One Ray session serves the module.
"""
import importlib.util
import shutil
import socket
import sys
import threading
from pathlib import Path

import pytest
import torch

from cider_pipeline import depth, depth_cluster, sfm
from cider_pipeline import workspace as ws
from cider_pipeline.utils import CiderError, read_json

from conftest import EXAMPLE, kill_a_worker, one_line_error, ray_worker_pids, run

NAMES = [f"templeSR{i:04d}.png" for i in range(1, 11)]
NO_RAY = "ray is not installed (pip install 'cider-mvs[cluster]')"
needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason=NO_RAY)
SETTINGS = dict(max_size=256, num_depths=24, num_views=3)


@pytest.fixture(scope="module")
def ray_session():
    """A local Ray cluster of 2 CPUs on 127.0.0.1 (what ``--cluster ray`` starts), stopped after."""
    try:
        import ray
    except ImportError:
        pytest.skip(NO_RAY)
    depth_cluster.start_local(depth_cluster.import_ray(local=True), num_cpus=2)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def temple(tmp_path_factory):
    """(a workspace of ten temple views with GT cameras and no depth yet, the same workspace
    after a local depth run with one torch thread)."""
    tmp = tmp_path_factory.mktemp("cluster")
    photos = tmp / "photos"
    photos.mkdir()
    for n in NAMES:
        shutil.copy(EXAMPLE / n, photos / n)
    fresh = tmp / "fresh"
    sfm.main(photos, fresh, cameras=EXAMPLE.parent / "templeSR_par.txt", progress=False)
    local = tmp / "local"
    shutil.copytree(fresh, local)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        depth.main(local, progress=False, **SETTINGS)
    finally:
        torch.set_num_threads(threads)
    return fresh, local


def depth_files(root: Path) -> dict:
    """{path: bytes} of every finished file of the depth stage (temporary leftovers aside)."""
    out = {}
    for folder in (root / ws.DEPTH, root / ws.STEREO / "depth_maps", root / ws.STEREO / "normal_maps"):
        for p in sorted(folder.iterdir()):
            if not p.name.startswith("."):
                out[p.relative_to(root).as_posix()] = p.read_bytes()
    return out


def assert_same_depth(root: Path, reference: Path):
    got, want = depth_files(root), depth_files(reference)
    assert sorted(got) == sorted(want)
    assert [k for k in want if got[k] != want[k]] == []
    a, b = read_json(root / "records" / "depth.json"), read_json(reference / "records" / "depth.json")
    assert a["views"] == b["views"] and a["outputs"] == b["outputs"]


@pytest.mark.slow
def test_cluster_run_is_byte_identical_to_a_local_run_and_resumes(ray_session, temple, tmp_path):
    fresh, local = temple
    root = tmp_path / "ws"
    shutil.copytree(fresh, root)
    s = depth.main(root, progress=False, cluster=depth_cluster.RayCluster(workers=2), **SETTINGS)
    assert s["computed"] == len(NAMES) and s["cluster"]["workers"] == 2
    assert s["cluster"]["worker_deaths"] == 0
    assert_same_depth(root, local)
    again = depth.main(root, progress=False, cluster=depth_cluster.RayCluster(workers=2), **SETTINGS)
    assert again["computed"] == 0 and again["skipped"] == len(NAMES)


def worker_pids() -> list[int]:
    """Process ids of the depth workers of this process's Ray session."""
    return ray_worker_pids(b"ray::DepthWorker")


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="finds the worker's process in /proc")
def test_a_worker_killed_mid_run_and_the_run_still_completes_identically(ray_session, temple, tmp_path):
    fresh, local = temple
    root = tmp_path / "ws"
    shutil.copytree(fresh, root)
    result = {}

    def compute():
        try:
            result["summary"] = depth.main(root, progress=False, cluster=depth_cluster.RayCluster(workers=2),
                                           **SETTINGS)
        except BaseException as e:  # noqa: BLE001 - reported by the test below
            result["error"] = e

    thread = threading.Thread(target=compute)
    thread.start()
    killed = kill_a_worker(thread, b"ray::DepthWorker",  # once a view is done: the workers are at work
                           ready=lambda: len((ws.read_record(root, "depth") or {}).get("views") or {}) >= 1)
    thread.join(timeout=300)
    assert killed is not None, "no worker was seen at work"
    assert "error" not in result, result.get("error")
    s = result["summary"]
    assert s["computed"] == len(NAMES)
    assert s["cluster"]["worker_deaths"] >= 1 and s["cluster"]["recomputed"] >= 1
    assert killed not in worker_pids()
    assert_same_depth(root, local)


@needs_ray
def test_an_unreachable_address_is_a_one_line_error(tiny_workspace):
    with socket.socket() as s:  # a loopback port nothing listens at
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code, out = run("depth", tiny_workspace, "--cluster", f"ray=127.0.0.1:{port}", "--max-size", 64,
                    "--num-depths", 8)
    assert code != 0
    assert "cannot reach the Ray cluster" in one_line_error(out) and f"127.0.0.1:{port}" in out
    assert not ws.depth_paths(tiny_workspace, 0)["depth"].exists()


def test_without_ray_installed_the_error_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(CiderError, match=r"pip install 'cider-mvs\[cluster\]'"):
        depth_cluster.import_ray(local=False)


def test_cluster_option_is_read_or_refused():
    assert depth_cluster.parse_cluster(None) is None
    assert depth_cluster.parse_cluster("ray") == depth_cluster.RayCluster(None, None, 1)
    assert depth_cluster.parse_cluster("ray=10.0.0.5:6379", 4, 2) == depth_cluster.RayCluster("10.0.0.5:6379", 4, 2)
    for bad in ("dask", "ray="):
        with pytest.raises(CiderError, match="--cluster"):
            depth_cluster.parse_cluster(bad)
    with pytest.raises(CiderError, match="--workers"):
        depth_cluster.parse_cluster(None, workers=2)
    with pytest.raises(CiderError, match="--threads-per-worker must be at least 1"):
        depth_cluster.parse_cluster("ray", threads_per_worker=0)
