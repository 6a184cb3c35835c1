"""The depth stage's views computed on a Ray cluster (``cider depth OUT --cluster ray[=ADDRESS]``).

:func:`cider_pipeline.depth.main` plans the views and keeps the record, as in a local run; a
:class:`RayCluster` passed to it as ``cluster`` computes the views to do on a pool of workers
instead of the local loop:

- each worker is a Ray actor (:class:`DepthWorker`) that loads the network once and runs
  :func:`cider_pipeline.depth.compute_view` on one view at a time, with a fixed number of torch
  threads and torch's deterministic kernels, so its maps are the bytes a local run with that
  thread count writes;
- workers read and write the workspace on storage every node sees, at the same path, with the
  same atomic writes; the driver fingerprints each view's files and updates the record as soon
  as the view comes back, so an interrupted run resumes exactly as a local one does;
- a view whose worker died (its process killed, its node lost) is given to a new worker and
  computed again (at most :data:`MAX_ATTEMPTS` times), never lost;
- a worker takes one GPU where the cluster has GPUs and ``--device`` is auto or cuda (one view
  per GPU at a time), else ``threads_per_worker`` CPUs.

Without an address a local Ray cluster is started for the run (loopback only: nothing but
127.0.0.1 is contacted, no usage statistics are sent) and stopped after it; a Ray session the
process already has is used as it is.  Ray is an optional dependency (``pip install
cider-mvs[cluster]``): it is imported only when a cluster runs.  See docs/CLUSTER.md.
"""
from __future__ import annotations

import logging
import os
import socket
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
from tqdm import tqdm

from . import __version__
from . import depth
from . import workspace as ws
from .device import pick_device
from .utils import CiderError, signals_held

logger = logging.getLogger("cider")

#: times a view is given to a worker before the run stops with an error (each try's worker died)
MAX_ATTEMPTS = 3
#: seconds to wait for a TCP answer from a cluster's address before calling it unreachable
CONNECT_TIMEOUT_S = 5.0
#: the object store of a local cluster: the run passes only view indices and file names through it
LOCAL_OBJECT_STORE_BYTES = 100 * 2 ** 20


@dataclass
class RayCluster:
    """Where and how the views run: ``address`` None (a local cluster, or this process's Ray
    session) or a Ray address (``HOST:PORT``, ``auto``, ``ray://HOST:PORT``); ``workers`` None
    (as many as the cluster's GPUs, else CPUs // ``threads_per_worker``); ``threads_per_worker``
    the torch threads of each worker (the maps are byte-identical to a local run with that many)."""

    address: str | None = None
    workers: int | None = None
    threads_per_worker: int = 1

    def __post_init__(self):
        if self.workers is not None and self.workers < 1:
            raise CiderError("--workers must be at least 1")
        if self.threads_per_worker < 1:
            raise CiderError("--threads-per-worker must be at least 1")

    def compute_views(self, todo: list, begin: Callable, finish: Callable, *, root: Path, c: dict,
                      method: str, checkpoint, use_adapted: bool, device: str, budget: int | None,
                      weights: str, progress: bool = True) -> dict:
        """Compute the views of ``todo`` (``(view, sources, key)`` as
        :func:`cider_pipeline.depth.plan_views` plans them) on the cluster.

        ``begin(view)`` is called as a view is handed to a worker, ``finish(view, key, files,
        tiled)`` as its files are written (both in this process, one at a time).  ``weights``:
        the fingerprint of the weights this process loaded; every worker must load the same.
        Returns ``{"workers", "worker_deaths", "recomputed", "compute_seconds"}`` (the workers'
        seconds in ``compute_view``, summed), ``"wall_seconds"`` (from the first view handed out
        to the last back) and ``"start_seconds"`` (Ray and the workers started).
        """
        if not todo:
            return {"workers": 0, "worker_deaths": 0, "recomputed": 0, "compute_seconds": 0.0, "wall_seconds": 0.0,
                    "start_seconds": 0.0}
        t0 = time.perf_counter()
        ray = import_ray(local=self.address is None)
        started = connect(ray, self.address, self.workers, self.threads_per_worker)
        try:
            pool = WorkerPool(ray, self, dict(root=str(Path(root).resolve()), c=c, method=method,
                                              checkpoint=None if checkpoint is None else str(Path(checkpoint).resolve()),
                                              use_adapted=use_adapted, device=device, budget=budget),
                              device, weights)
            start_seconds = time.perf_counter() - t0
            stats = _run_queue(ray, pool, todo, begin, finish, progress, desc=f"depth ({method}, cluster)")
            return {**stats, "start_seconds": start_seconds}
        finally:
            if started:
                ray.shutdown()


def parse_cluster(spec: str | None, workers: int | None = None, threads_per_worker: int | None = None) -> RayCluster | None:
    """The :class:`RayCluster` of the option ``--cluster ray[=ADDRESS]`` (None: no cluster)."""
    if spec is None:
        if workers is not None or threads_per_worker is not None:
            raise CiderError("--workers and --threads-per-worker need --cluster ray[=ADDRESS]")
        return None
    engine, sep, address = spec.partition("=")
    if engine.strip().lower() != "ray":
        raise CiderError(f"--cluster {spec!r}: the engine must be ray (--cluster ray or --cluster ray=HOST:PORT)")
    if sep and not address.strip():
        raise CiderError("--cluster ray=: give the address, e.g. --cluster ray=10.0.0.5:6379 (or --cluster ray)")
    return RayCluster(address.strip() or None, workers, 1 if threads_per_worker is None else threads_per_worker)


# --- Ray itself ----------------------------------------------------------------------------------

def import_ray(local: bool):
    """The ``ray`` module, or CiderError when it is not installed.  ``local``: a local cluster
    may be started, bound to the loopback interface."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # never report usage to Ray's servers
    if local:
        _loopback_only()
    try:
        with signals_held():  # a compiled library: an interrupt inside its import would be its error
            import ray  # optional dependency: only a cluster run needs it (pip install cider-mvs[cluster])
    except ImportError:
        raise CiderError("--cluster ray needs Ray, which is not installed: pip install 'cider-mvs[cluster]' "
                         "(or pip install ray)") from None
    return ray


def _loopback_only() -> None:
    """Make a local Ray cluster take 127.0.0.1 as its node address (by default Ray takes the
    machine's outward address and its processes talk through it)."""
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # Ray then uses the loopback address
    constants = sys.modules.get("ray._private.ray_constants")
    if constants is not None:  # Ray already imported: its constant was read at import
        constants.ENABLE_RAY_CLUSTER = False


def start_local(ray, num_cpus: int | None = None) -> None:
    """Start a local Ray cluster of ``num_cpus`` CPUs (default: the machine's) on 127.0.0.1,
    without dashboard, its workers able to import this cider."""
    _loopback_only()
    package_parent = str(Path(__file__).resolve().parents[1])
    paths = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    if package_parent not in paths:  # workers import cider_pipeline from where this process does
        os.environ["PYTHONPATH"] = os.pathsep.join([package_parent] + paths)
    ray.init(num_cpus=num_cpus or os.cpu_count() or 1, include_dashboard=False,
             object_store_memory=LOCAL_OBJECT_STORE_BYTES, logging_level=logging.WARNING,
             configure_logging=True)


def connect(ray, address: str | None, workers: int | None, threads: int) -> bool:
    """Join the cluster at ``address`` (or start a local one, or keep this process's session);
    returns whether a session was started here (and is to be stopped after the run)."""
    if address is not None:
        check_reachable(address)
    if ray.is_initialized():
        return False
    if address is None:
        start_local(ray, None if workers is None else workers * threads)
        return True
    try:
        ray.init(address=address, logging_level=logging.WARNING)
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise CiderError(f"--cluster ray={address}: cannot join the Ray cluster ({_first_line(e)})") from None
    return True


def check_reachable(address: str) -> None:
    """CiderError (at once, not after Ray's minutes of retries) when nothing answers at the
    ``HOST:PORT`` of ``address``; ``auto`` and addresses without a port are left to Ray."""
    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        return
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as e:
        raise CiderError(f"--cluster ray={address}: cannot reach the Ray cluster ({e.strerror or e}); "
                         "start it with 'ray start --head' or check the address") from None


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


# --- the workers ---------------------------------------------------------------------------------

class DepthWorker:
    """One worker: the network loaded once, then one view at a time (a Ray actor's class)."""

    def __init__(self, root: str, c: dict, method: str, checkpoint, use_adapted: bool, device: str,
                 budget: int | None, threads: int):
        torch.set_num_threads(threads)
        depth.deterministic_torch()  # as depth.main runs: the same bytes as a local run
        self.root = Path(root)
        self.c = c
        self.budget = budget
        self.dev = pick_device(device)
        self.views = ws.load_views(self.root, c["num_depths"])
        self.by_index = {v.index: v for v in self.views}
        self.est = depth.load_estimator(self.root, method, checkpoint, use_adapted, self.dev)
        self.cache: dict = {}

    def info(self) -> dict:
        return {"version": __version__, "weights": self.est.weights, "pid": os.getpid(),
                "host": socket.gethostname(), "device": str(self.dev), "threads": torch.get_num_threads()}

    def compute(self, index: int, sources: list[int]) -> tuple[list[str], bool, float]:
        """View ``index`` against ``sources``: its files, whether it ran in tiles, and the
        seconds spent in :func:`~cider_pipeline.depth.compute_view`."""
        t0 = time.perf_counter()
        files, tiled = depth.compute_view(self.root, self.est, self.views, self.by_index[index], sources,
                                          self.c, self.dev, self.budget, self.cache)
        for i in list(self.cache):  # keep the cache small: images of nearby views are reused
            if i not in [index] + list(sources):
                del self.cache[i]
        return [str(f) for f in files], tiled, time.perf_counter() - t0


class WorkerPool:
    """The run's workers: started, checked (same cider, same weights), replaced when one dies."""

    def __init__(self, ray, cluster: RayCluster, job: dict, device: str, weights: str):
        self.ray = ray
        self.weights = weights
        resources = ray.cluster_resources()
        gpus, cpus = int(resources.get("GPU", 0)), int(resources.get("CPU", 0))
        threads = cluster.threads_per_worker
        use_gpu = gpus > 0 and device in ("auto", "cuda")
        if device == "cuda" and not use_gpu:
            raise CiderError("--device cuda: the Ray cluster has no GPU (use --device cpu or auto)")
        fit = gpus if use_gpu else max(1, cpus // threads)
        n = cluster.workers or fit
        if n > fit:
            logger.warning("cluster: %d workers asked, the cluster has room for %d (%s); the others wait for room",
                           n, fit, f"{gpus} GPUs" if use_gpu else f"{cpus} CPUs, {threads} per worker")
        options = {"num_cpus": threads, "num_gpus": 1 if use_gpu else 0, "max_restarts": 0}
        self.actor_class = ray.remote(**options)(DepthWorker)
        self.args = dict(job, device="cuda" if use_gpu else ("cpu" if device == "auto" else device), threads=threads)
        self.idle = deque(self._start(n))
        self.size = n
        logger.info("cluster: %d workers (%s, %d threads each)", n, "one GPU each" if use_gpu else "CPU", threads)

    def _start(self, n: int) -> list:
        actors = [self.actor_class.remote(**self.args) for _ in range(n)]
        try:
            infos = self.ray.get([a.info.remote() for a in actors])
        except self.ray.exceptions.RayError as e:
            raise CiderError(f"cluster: a worker could not start: {_cause(e)}") from None
        for info in infos:
            if info["version"] != __version__ or info["weights"] != self.weights:
                raise CiderError(f"cluster: the worker on {info['host']} runs cider {info['version']} with weights "
                                 f"{info['weights'][:12]}, not cider {__version__} with {self.weights[:12]}: "
                                 "install the same cider on every node and keep the weights on shared storage")
        for info in infos:
            logger.debug("cluster: worker pid %d on %s (%s, %d threads)", info["pid"], info["host"],
                         info["device"], info["threads"])
        return actors

    def replace(self, dead) -> None:
        """A new worker in place of ``dead`` (its resources are free again)."""
        self.ray.kill(dead)
        self.idle.append(self.actor_class.remote(**self.args))

    def stop(self) -> None:
        for a in list(self.idle):
            self.ray.kill(a)
        self.idle.clear()


def _cause(e: BaseException) -> str:
    """The message of the exception a Ray error carries (one line)."""
    cause = getattr(e, "cause", None)
    return _first_line(cause if isinstance(cause, BaseException) else e)


def _run_queue(ray, pool: WorkerPool, todo: list, begin: Callable, finish: Callable, progress: bool,
               desc: str) -> dict:
    """Hand the views of ``todo`` to idle workers until every one has come back done."""
    queue = deque(todo)
    attempts: dict[int, int] = {}
    running: dict = {}  # the call's ObjectRef -> (worker, (view, sources, key))
    stats = {"workers": pool.size, "worker_deaths": 0, "recomputed": 0, "compute_seconds": 0.0}

    def dispatch():
        while queue and pool.idle:
            worker, item = pool.idle.popleft(), queue.popleft()
            begin(item[0])
            running[worker.compute.remote(item[0].index, item[1])] = (worker, item)

    t0 = time.perf_counter()
    try:
        with tqdm(total=len(todo), desc=desc, unit="view", disable=not progress) as bar:
            while queue or running:
                dispatch()
                ready, _ = ray.wait(list(running), num_returns=1)
                worker, item = running.pop(ready[0])
                view = item[0]
                try:
                    files, tiled, seconds = ray.get(ready[0])
                except ray.exceptions.RayActorError as e:  # the worker died: the view goes to another
                    attempts[view.index] = attempts.get(view.index, 0) + 1
                    stats["worker_deaths"] += 1
                    if attempts[view.index] >= MAX_ATTEMPTS:
                        raise CiderError(f"cluster: view {view.index} ({view.name}): its worker died "
                                         f"{MAX_ATTEMPTS} times ({_cause(e)})") from None
                    logger.warning("cluster: the worker computing view %d (%s) died; the view is computed again",
                                   view.index, view.name)
                    stats["recomputed"] += 1
                    queue.appendleft(item)
                    pool.replace(worker)
                    continue
                except ray.exceptions.RayTaskError as e:  # the view itself failed: as in a local run
                    cause = getattr(e, "cause", None)
                    if isinstance(cause, CiderError):
                        raise CiderError(str(cause)) from None
                    raise cause if isinstance(cause, BaseException) else e
                pool.idle.append(worker)
                stats["compute_seconds"] += seconds
                dispatch()  # the worker's next view first: it computes while its last is recorded here
                finish(view, item[2], [Path(f) for f in files], tiled)
                bar.update()
    finally:
        for worker, _ in running.values():
            ray.kill(worker)
        pool.stop()
    stats["wall_seconds"] = time.perf_counter() - t0
    return stats
