"""The depth stage on a local Ray cluster against one local process, on the same workspace.

    flock /tmp/cider-cpu.lock nice python benchmarks/cluster.py --out bench/cluster.json
    python benchmarks/cluster.py --data PATH/dtu_scan37 --views 6 --max-size 800 --workers 2 --threads 1 --local-threads 2
    flock /tmp/cider-cpu.lock nice python benchmarks/cluster.py --data PATH/fountain-P11 --views 4 --max-size 1600 --out bench/cluster_fountain.json

A workspace of ``--views`` consecutive views of the set (GT cameras, no SfM) is made under
``bench/cluster_SET/``; then, in this one invocation, on copies of it:

- ``local``: ``depth.main`` in this process with ``--local-threads`` torch threads;
- ``cluster``: ``depth.main(cluster=RayCluster(workers, threads))``, which starts a local Ray
  cluster of ``workers x threads`` CPUs on 127.0.0.1 and stops it after.

Reported: each run's wall time and throughput (views per minute, model loading and cluster
start-up included); the throughput once started: the local run's views over the time in its
``compute_view`` calls, the cluster's over the time from its first view handed out to its last
back; the cluster's start-up (Ray and its workers up, weights loaded), and its
overhead per view: the time the workers were not computing a view while the views ran
(``workers x wall - sum of compute_view times``, from the first view handed out to the last back),
per view, as a share of a view's mean compute time.  Timings on the project machine are 2-core
figures on a shared machine: compare within one invocation.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

from cider_pipeline import depth, depth_cluster, sfm  # noqa: E402

DATA = Path(os.environ.get("CIDER_SHARED_DATA") or REPO.parent / "shared" / "data") / "dtu_scan37"


def gt_cameras(data: Path) -> Path:
    """The GT cameras of a shared set: DTU's cameras.npz, Strecha's gt_dense_cameras/ or Middlebury's *_par.txt."""
    for p in [data / "cameras.npz", data / "gt_dense_cameras"] + sorted(data.glob("*_par.txt")):
        if p.exists():
            return p
    raise SystemExit(f"{data}: no GT cameras found")


def make_workspace(data: Path, views: int, out: Path) -> Path:
    """A workspace of the first ``views`` images of the set ``data`` with its GT cameras."""
    photos = out / "photos"
    if photos.exists():
        shutil.rmtree(photos)
    photos.mkdir(parents=True)
    for p in sorted((data / "images").iterdir())[:views]:
        shutil.copy(p, photos / p.name)
    root = out / "ws"
    sfm.main(photos, root, cameras=gt_cameras(data), progress=False)
    return root


def fresh_copy(root: Path, name: str) -> Path:
    dst = root.parent / name
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(root, dst)
    return dst


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--max-size", type=int, default=800)
    ap.add_argument("--num-depths", type=int, default=192)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="torch threads per worker")
    ap.add_argument("--local-threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "cluster.json")
    a = ap.parse_args()

    root = make_workspace(a.data, a.views, REPO / "bench" / f"cluster_{a.data.name}")
    settings = dict(max_size=a.max_size, num_depths=a.num_depths, progress=False)

    torch.set_num_threads(a.local_threads)
    local_compute = []
    compute_view = depth.compute_view

    def timed_compute_view(*args, **kwargs):  # the local run's compute_view calls, timed
        t0 = time.perf_counter()
        try:
            return compute_view(*args, **kwargs)
        finally:
            local_compute.append(time.perf_counter() - t0)

    depth.compute_view = timed_compute_view
    t = time.perf_counter()
    depth.main(fresh_copy(root, "local"), **settings)
    local_wall = time.perf_counter() - t
    depth.compute_view = compute_view

    t = time.perf_counter()
    s_cluster = depth.main(fresh_copy(root, "cluster"), **settings,
                           cluster=depth_cluster.RayCluster(workers=a.workers, threads_per_worker=a.threads))
    cluster_wall = time.perf_counter() - t

    n = s_cluster["computed"]
    k = s_cluster["cluster"]
    compute_per_view = k["compute_seconds"] / n
    idle = k["workers"] * k["wall_seconds"] - k["compute_seconds"]
    result = {
        "set": a.data.name, "views": n, "max_size": a.max_size, "num_depths": a.num_depths,
        "local": {"threads": a.local_threads, "wall_s": local_wall, "views_per_min": 60 * n / local_wall,
                  "compute_per_view_s": sum(local_compute) / len(local_compute),
                  "views_per_min_in_compute": 60 * len(local_compute) / sum(local_compute)},
        "cluster": {"workers": k["workers"], "threads_per_worker": a.threads, "wall_s": cluster_wall,
                    "views_per_min": 60 * n / cluster_wall, "start_s": k["start_seconds"],
                    "views_wall_s": k["wall_seconds"], "views_per_min_after_start": 60 * n / k["wall_seconds"],
                    "compute_per_view_s": compute_per_view, "overhead_per_view_s": idle / n,
                    "overhead_pct_of_compute": 100 * idle / k["compute_seconds"]},
    }
    result["throughput_ratio"] = result["cluster"]["views_per_min"] / result["local"]["views_per_min"]
    result["throughput_ratio_after_start"] = (result["cluster"]["views_per_min_after_start"]
                                              / result["local"]["views_per_min_in_compute"])
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
