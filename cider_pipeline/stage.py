"""The ritual every stage performs around its work, written once.

Each stage (sfm, depth, fuse, adapt, ...) does the same things around what it computes:

1. pick its named preset and apply the caller's overrides (:func:`resolve_preset`);
2. hold the workspace lock and remove what a killed run left (:func:`running`);
3. fingerprint its inputs and settings, and ask its record ``OUT/records/STAGE.json`` whether
   the result on disk was made from exactly those (:meth:`Stage.up_to_date`, or per item, e.g.
   per view, :meth:`Stage.item_up_to_date`);
4. do the work, writing every file atomically (:mod:`cider_pipeline.utils`);
5. write the record (:meth:`Stage.write_record`) with the size and content hash of every file
   written (:meth:`Stage.fingerprints`), so that a rerun skips what is done, a changed setting
   or input redoes exactly what it affects, and a finished file damaged on disk since (truncated,
   zeroed, deleted, replaced by another) is found (:meth:`Stage.damaged`) and made again.

While a stage holds the lock, :class:`Meter` measures its run: the wall time and the peak
resident memory of the process.  Every record the stage writes keeps them in its ``run`` field
(:data:`RUN_FIELDS`: what differs from one run to the next, never part of an "up to date"
decision; :func:`without_run` leaves it out to compare two runs' records).  A record that
would say nothing new apart from them is not written again, so ``run`` describes the run that
made the result, not a later one that found it up to date.

``cider check OUT`` (:func:`damaged_outputs`) verifies every record's files without changing
anything.

A stage module uses these and stays the story of its own work.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import resource
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping

from . import __version__
from . import workspace as ws
from .lock import workspace_lock
from .utils import CiderError, content_fingerprint

logger = logging.getLogger("cider")


def resolve_preset(stage: str, confs: Mapping[str, dict], conf: str, overrides: Mapping | None = None) -> dict:
    """A copy of the preset ``confs[conf]`` with every override that is not None applied.

    Raises CiderError (one line, naming the stage and the presets) for an unknown preset, and
    for an override of a setting the preset does not have (a caller's typo, not a user's).
    """
    if conf not in confs:
        raise CiderError(f"unknown {stage} preset {conf!r} (choose from {', '.join(confs)})")
    settings = dict(confs[conf])
    for key, value in (overrides or {}).items():
        if key not in settings:
            raise CiderError(f"{stage}: unknown setting {key!r}")
        if value is not None:
            settings[key] = value
    return settings


@contextlib.contextmanager
def running(root, *, create: bool = True, command: str | None = None):
    """Hold the workspace lock of ``root`` for the block, leftovers of a killed run removed
    (:func:`cider_pipeline.lock.workspace_lock`).

    Re-entrant within one process: inside a ``running`` block of the same workspace (a
    pipeline that runs several stages), a stage's own ``running`` enters at once.  ``create``:
    make the folder if missing; with False a missing folder is not locked, and the stage
    reports it in its own words.

    Each block, the re-entrant ones too, measures its own run (:class:`Meter`), which the
    records written inside it keep (:meth:`Stage.write_record`).
    """
    key = _key(root)
    if key is not None and key in _HELD:
        with _metered(key):
            yield _HELD[key]
        return
    with workspace_lock(root, create=create, command=command) as lock:
        if lock is None:  # nothing to lock (create=False and no folder)
            yield None
            return
        _HELD[key] = lock
        try:
            with _metered(key):
                yield lock
        finally:
            _HELD.pop(key, None)


def _key(root) -> tuple[int, str] | None:
    try:
        return (os.getpid(), str(Path(root).resolve()))
    except OSError:
        return None


#: the workspaces whose lock this process holds through :func:`running`: (pid, folder) -> lock file
_HELD: dict[tuple[int, str], Path] = {}


# --- the run's time and peak memory ----------------------------------------------------------

#: the record fields that describe one run rather than its result (:class:`Meter`'s reading):
#: they differ from run to run and enter no "up to date" decision
RUN_FIELDS = ("run",)


def without_run(record: Mapping) -> dict:
    """``record`` without its :data:`RUN_FIELDS`: what two runs of the same work agree on."""
    return {k: v for k, v in record.items() if k not in RUN_FIELDS}


class Meter:
    """The wall time and the peak resident memory (RSS) of the process since the meter started.

    A thread samples the RSS (``/proc/self/statm``) every ``interval`` seconds.  The kernel's
    own high-water mark (``ru_maxrss``) is exact but covers the whole process: when it rose
    while the meter ran, the process reached its peak within the meter's time, and that exact
    figure is the peak; otherwise (an earlier stage of the same process went higher) the peak
    is the largest sample.  The thread is born with SIGINT and SIGTERM blocked, so an interrupt
    always lands in a thread that handles it.
    """

    def __init__(self, interval: float = 0.02):
        self.interval = interval
        self.t0 = time.perf_counter()
        self.start_rss = _rss()
        self._max_before = _max_rss()
        self._peak = self.start_rss
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, name="cider-meter", daemon=True)
        _born_without_interrupts(self._thread)

    def _sample(self) -> None:
        while not self._stop.wait(self.interval):
            self._peak = max(self._peak, _rss())

    def reading(self) -> dict:
        """``{"time_s", "peak_rss_mib", "start_rss_mib"}`` so far."""
        peak = self._peak = max(self._peak, _rss())
        high = _max_rss()
        if high is not None and self._max_before is not None and high > self._max_before:
            peak = max(peak, high)
        mib = 1 << 20
        return {"time_s": round(time.perf_counter() - self.t0, 3), "peak_rss_mib": round(peak / mib, 1),
                "start_rss_mib": round(self.start_rss / mib, 1)}

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def measured(root) -> dict | None:
    """The reading of the innermost :func:`running` block of ``root`` in this process (None
    outside one)."""
    meters = _METERS.get(_key(root))
    return meters[-1].reading() if meters else None


#: the meters of the running blocks: (pid, folder) -> innermost last
_METERS: dict[tuple[int, str], list[Meter]] = {}


@contextlib.contextmanager
def _metered(key):
    meter = Meter()
    _METERS.setdefault(key, []).append(meter)
    try:
        yield meter
    finally:
        meter.stop()
        _METERS[key].pop()
        if not _METERS[key]:
            del _METERS[key]


def _born_without_interrupts(thread: threading.Thread) -> None:
    """Start ``thread`` with SIGINT and SIGTERM blocked in it (a thread inherits the mask of
    the thread that starts it): the process's interrupts go to the threads that handle them."""
    if not hasattr(signal, "pthread_sigmask"):
        thread.start()
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        thread.start()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def _rss() -> int:
    """The process's resident memory now, in bytes (0 where ``/proc`` is missing)."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * _PAGE
    except (OSError, ValueError, IndexError):
        return 0


def _max_rss() -> int | None:
    """The process's resident high-water mark in bytes (``ru_maxrss``: KiB on Linux), or None."""
    try:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    except (OSError, ValueError):
        return None


@dataclass
class Stage:
    """A stage's run on one workspace: its settings, its record, and the "up to date?" checks.

    ``settings`` and ``inputs`` (fingerprints of the input files) are what the result depends
    on; ``overwrite`` makes every check answer "not up to date".
    """

    root: Path
    name: str
    settings: dict = field(default_factory=dict)
    inputs: dict = field(default_factory=dict)
    overwrite: bool = False
    _record: dict | None = field(default=None, init=False, repr=False)

    def __post_init__(self):
        self.root = Path(self.root)

    @property
    def record(self) -> dict:
        """The record the last run wrote (``{}`` when there is none or it is unreadable)."""
        if self._record is None:
            self._record = ws.read_record(self.root, self.name) or {}
        return self._record

    def up_to_date(self, *, outputs: Iterable[Path] = (), check: Callable[[dict], bool] | None = None,
                   **expect) -> dict | None:
        """The last record, when the result it describes can be kept; else None.

        Kept when not ``overwrite``, every field of ``expect`` equals the record's (by default
        ``settings`` and ``inputs``), every path of ``outputs`` exists and ``check(record)``
        (if given) holds.
        """
        if self.overwrite or not self.record:
            return None
        expect = expect or {"settings": self.settings, "inputs": self.inputs}
        if set(expect) & set(RUN_FIELDS):
            raise ValueError(f"{self.name}: a run's time or memory ({', '.join(RUN_FIELDS)}) decides nothing")
        if any(self.record.get(k) != v for k, v in expect.items()):
            return None
        if not all(Path(p).exists() for p in outputs):
            return None
        if check is not None and not check(self.record):
            return None
        logger.info("%s: %s is up to date (--overwrite to redo it)", self.name, self.root)
        return self.record

    def write_record(self, **content) -> None:
        """Write ``OUT/records/NAME.json``: the stage, cider's version, ``content`` and, inside a
        :func:`running` block, the run's time and peak memory so far (``run``, :class:`Meter`).

        Not written when the record on disk says the same apart from ``run`` (a rerun that found
        everything up to date keeps the figures of the run that did the work)."""
        record = {"stage": self.name, "version": __version__, **content}
        if self.record and without_run(self.record) == without_run(_as_json(record)):
            return
        run = measured(self.root)
        if run is not None:
            record["run"] = run
        ws.write_record(self.root, self.name, record)
        self._record = _as_json(record)

    # --- stages whose result is one item at a time (depth: a view) ---------------------------

    def items(self, field_name: str = "items") -> dict[str, str]:
        """``{item: key}`` of the items the last record calls done."""
        done = self.record.get(field_name)
        return dict(done) if isinstance(done, dict) else {}

    def item_up_to_date(self, done: Mapping[str, str], item, key: str, outputs: Iterable[Path] = ()) -> bool:
        """Whether ``item`` is done with ``key`` (in ``done``, see :meth:`items`) and its
        ``outputs`` exist; always False with ``overwrite``."""
        return (not self.overwrite and done.get(str(item)) == key
                and all(Path(p).exists() for p in outputs))

    # --- what the stage wrote ------------------------------------------------------------------

    def fingerprints(self, paths: Iterable[Path]) -> dict[str, list]:
        """``{path relative to the workspace: [size, hash]}`` of files the stage wrote."""
        return {relative(self.root, p): content_fingerprint(p) for p in paths}

    def damaged(self, recorded: Mapping[str, list] | None) -> list[str]:
        """The files of ``recorded`` (:meth:`fingerprints`) that are missing or differ, each as
        ``"PATH (why)"``, with a warning naming it.  An empty or missing ``recorded`` (a record of
        an older cider, which kept no fingerprints) is trusted."""
        bad = [f"{p} ({why})" for p, why in check_files(self.root, recorded or {})]
        for b in bad:
            logger.warning("%s: %s is damaged; it is made again", self.name, b)
        return bad


def _as_json(record: dict) -> dict:
    """``record`` as it reads back from its JSON file (tuples as lists, keys as strings)."""
    return json.loads(json.dumps(record))


def relative(root: Path, path) -> str:
    """``path`` relative to the workspace ``root`` (as records keep it), or absolute if outside."""
    path = Path(path)
    try:
        return path.resolve().relative_to(Path(root).resolve()).as_posix()
    except ValueError:
        return str(path.resolve())


def check_files(root: Path, recorded: Mapping[str, list]) -> list[tuple[str, str]]:
    """``(path, why)`` of each file of ``recorded`` ``{path: [size, hash]}`` that is missing,
    of another size ("truncated" / "grown") or of other content ("changed")."""
    bad = []
    for rel, (size, digest) in recorded.items():
        p = Path(rel) if Path(rel).is_absolute() else Path(root) / rel
        if not p.is_file():
            bad.append((rel, "missing"))
            continue
        now = p.stat().st_size
        if now != size:
            bad.append((rel, "truncated" if now < size else "grown"))
        elif content_fingerprint(p)[1] != digest:
            bad.append((rel, "changed"))
    return bad


def _recorded_files(node) -> dict[str, list]:
    """Every ``{path: [size, hash]}`` leaf of a record's ``outputs`` (flat, or nested per item)."""
    out: dict[str, list] = {}
    if isinstance(node, dict):
        for k, v in node.items():
            if (isinstance(v, list) and len(v) == 2 and isinstance(v[0], int) and isinstance(v[1], str)):
                out[k] = v
            else:
                out.update(_recorded_files(v))
    return out


def require_intact(root, producer: str, paths: Iterable[Path]) -> None:
    """Raise CiderError when one of ``paths``, files the stage ``producer`` wrote and recorded,
    is damaged: the message names the file and the command that makes it again.  Files the
    record does not list (an older cider's) are not checked."""
    root = Path(root)
    record = ws.read_record(root, producer) or {}
    files = _recorded_files(record.get("outputs", {}))
    wanted = {relative(root, p) for p in paths}
    bad = check_files(root, {k: v for k, v in files.items() if k in wanted})
    if bad:
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        raise CiderError(f"{root / bad[0][0]}: damaged ({bad[0][1]}){more}; "
                         f"rerun 'cider {producer} {root}' to make it again")


def damaged_outputs(root) -> dict:
    """What ``cider check`` reports: for every stage record of the workspace ``root``, the files
    it recorded and those now damaged.  Changes nothing.

    Returns ``{"stages": {stage: {"files": n, "damaged": ["PATH (why)", ...]}}, "unreadable":
    [records that cannot be read], "damaged": total}``.
    """
    root = Path(root)
    if not root.is_dir():
        raise CiderError(f"{root}: workspace folder does not exist")
    records = sorted((root / ws.RECORDS).glob("*.json")) if (root / ws.RECORDS).is_dir() else []
    if not records:
        raise CiderError(f"{root}: no stage records (not a cider workspace, or no stage has finished)")
    report: dict = {"stages": {}, "unreadable": [], "damaged": 0}
    for path in records:
        record = ws.read_record(root, path.stem)
        if record is None:
            report["unreadable"].append(relative(root, path))
            continue
        files = _recorded_files(record.get("outputs", {}))
        bad = [f"{p} ({why})" for p, why in check_files(root, files)]
        report["stages"][path.stem] = {"files": len(files), "damaged": bad}
        report["damaged"] += len(bad)
    report["damaged"] += len(report["unreadable"])
    return report
