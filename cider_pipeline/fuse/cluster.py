"""The tiles of fusion as tasks of a Ray cluster (``cider fuse OUT --cluster ray[=ADDRESS]``).

:func:`cider_pipeline.fuse.main` surveys the views, plans the tiles and merges their parts, as in
a local tiled run (``--tiles``); here each tile not done yet is a Ray task running
:func:`~cider_pipeline.fuse.parts.run_tile`: it reads the workspace's maps from storage every
node sees (at the same path) and writes the tile's part there, atomically.  A task whose worker
died is run again by Ray (at most :data:`~cider_pipeline.depth_cluster.MAX_ATTEMPTS` times in
all); a part already written is kept, so an interrupted run resumes with the tiles not done.
The tiles' points do not depend on where or in which order they run: the PLY is the bytes of a
local run.  Ray's import, address check and local loopback cluster are
:mod:`cider_pipeline.depth_cluster`'s.
"""
from __future__ import annotations

import logging
import time
from typing import Callable

from tqdm import tqdm

from .. import __version__
from ..depth_cluster import MAX_ATTEMPTS, RayCluster, _cause, connect, import_ray
from ..utils import CiderError
from . import parts

logger = logging.getLogger("cider")


def _tile_task(job: parts.TileJob, index: int, version: str) -> dict:
    """One tile on a worker (the same cider as the driver's, or an error)."""
    if version != __version__:
        raise CiderError(f"cluster: a worker runs cider {__version__}, the driver {version}: install the same "
                         "cider on every node")
    return parts.run_tile(job, index)


def run_tiles(cluster: RayCluster, make_job: Callable[[int], tuple], finish: Callable[[dict], None],
              progress: bool = True) -> tuple:
    """Run the tiles on the cluster: ``make_job(workers)`` gives ``(job, todo)`` (the
    :class:`~cider_pipeline.fuse.parts.TileJob` and the tiles to run) for the number of tasks
    run at once; ``finish(meta)`` is called in this process as each tile comes back.  Returns
    ``(job, todo, stats)``, stats: ``workers``, ``wall_seconds``, ``start_seconds``."""
    t0 = time.perf_counter()
    ray = import_ray(local=cluster.address is None)
    started = connect(ray, cluster.address, cluster.workers, cluster.threads_per_worker)
    try:
        threads = cluster.threads_per_worker
        cpus = int(ray.cluster_resources().get("CPU", 1))
        workers = cluster.workers or max(1, cpus // threads)
        job, todo = make_job(workers)
        start_seconds = time.perf_counter() - t0
        if not todo:
            return job, todo, {"workers": workers, "wall_seconds": 0.0, "start_seconds": round(start_seconds, 3)}
        task = ray.remote(num_cpus=threads, max_retries=MAX_ATTEMPTS - 1)(_tile_task)
        job_ref = ray.put(job)
        queue, running = list(todo), {}
        t1 = time.perf_counter()
        logger.info("cluster: %d tiles on %d workers", len(todo), workers)
        try:
            with tqdm(total=len(todo), desc="fuse (tiles, cluster)", unit="tile", disable=not progress) as bar:
                while queue or running:
                    while queue and len(running) < workers:
                        i = queue.pop(0)
                        running[task.remote(job_ref, i, __version__)] = i
                    ready, _ = ray.wait(list(running), num_returns=1)
                    i = running.pop(ready[0])
                    try:
                        meta = ray.get(ready[0])
                    except ray.exceptions.RayTaskError as e:  # the tile itself failed: as in a local run
                        cause = getattr(e, "cause", None)
                        if isinstance(cause, CiderError):
                            raise CiderError(str(cause)) from None
                        raise cause if isinstance(cause, BaseException) else e
                    except ray.exceptions.RayError as e:  # its worker died every time
                        raise CiderError(f"cluster: tile {i}: its worker died {MAX_ATTEMPTS} times ({_cause(e)})") \
                            from None
                    finish(meta)
                    bar.update()
        finally:
            for ref in running:
                ray.cancel(ref, force=True)
        return job, todo, {"workers": workers, "wall_seconds": round(time.perf_counter() - t1, 3),
                           "start_seconds": round(start_seconds, 3)}
    finally:
        if started:
            ray.shutdown()
