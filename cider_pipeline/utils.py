"""Small helpers shared by the stages: atomic writes, errors, progress."""
from __future__ import annotations

import contextlib
import ctypes
import hashlib
import json
import os
import signal
import sys
import tempfile
import threading
from pathlib import Path


class CiderError(Exception):
    """An error caused by the user's input or environment, reported in one line (no traceback)."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path, suffix: str | None = None):
    """Yield a temporary path beside ``path``; on success rename it onto ``path``.

    A crash or an exception leaves ``path`` as it was (no half-written file is ever taken
    for a finished one).  ``suffix`` defaults to the target's own suffix so that writers
    that pick a format from the extension (OpenCV, open3d) still work.  An OSError while
    writing (a full disk, a read-only folder) names ``path``, not the temporary file, whose
    name ``.STEM.XXXXXXXX.tmpSUFFIX`` a later run recognises as a leftover of a killed one
    (:func:`cider_pipeline.workspace.remove_leftovers`).
    """
    path = Path(path)
    suffix = path.suffix if suffix is None else suffix
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp" + suffix, dir=path.parent)
        os.close(fd)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; results get the usual permissions
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException as e:
        if tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        if isinstance(e, OSError) and e.errno is not None and (tmp is None or e.filename in (None, tmp)):
            raise OSError(e.errno, e.strerror, str(path)) from e
        raise


def atomic_write_text(path, text: str) -> None:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)


def atomic_write_bytes(path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(data)


def write_json(path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def read_json(path):
    return json.loads(Path(path).read_text())


def file_fingerprint(path) -> str:
    """A cheap fingerprint of a file: its size and a hash of its first and last 64 KiB.

    Not its modification time (a copy or a touch does not make a file stale), and not its
    middle: an edit inside a file larger than 128 KiB that keeps its size goes unnoticed.
    """
    path = Path(path)
    st = path.stat()
    h = hashlib.sha1(f"{st.st_size}".encode())
    with open(path, "rb") as f:
        h.update(f.read(65536))
        if st.st_size > 131072:
            f.seek(-65536, os.SEEK_END)
            h.update(f.read())
    return h.hexdigest()[:16]


def content_fingerprint(path) -> list:
    """``[size, hash]`` of a whole file (SHA-256 of every byte, 32 hex digits): what a stage
    records of each file it wrote, so that a truncated, zeroed or swapped file is found later
    (:meth:`cider_pipeline.stage.Stage.damaged`).  Reads the file once, in 1 MiB blocks."""
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
            size += len(block)
    return [size, h.hexdigest()[:32]]


def settings_hash(settings: dict) -> str:
    return hashlib.sha1(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


def match_by_name(names, targets, keys, on_ambiguous=None) -> dict[str, str]:
    """Pair ``names`` with ``targets``: equal strings first, then for each ``(name_key,
    target_key)`` of ``keys`` in turn, the still unpaired ones whose keys are equal, where that
    pairing is one to one.  A key shared by several names or several targets pairs nothing, or
    calls ``on_ambiguous(names, targets)`` (which may raise).  Returns ``{name: target}``.
    """
    names, targets = list(names), list(targets)
    target_set = set(targets)
    out = {n: n for n in names if n in target_set}
    for name_key, target_key in keys:
        taken = set(out.values())
        by_target: dict[str, list[str]] = {}
        for t in targets:
            if t not in taken:
                by_target.setdefault(target_key(t), []).append(t)
        by_name: dict[str, list[str]] = {}
        for n in names:
            if n not in out:
                by_name.setdefault(name_key(n), []).append(n)
        for k in sorted(by_name):
            ns, ts = by_name[k], by_target.get(k, [])
            if len(ns) == 1 and len(ts) == 1:
                out[ns[0]] = ts[0]
            elif ts and on_ambiguous is not None:
                on_ambiguous(ns, ts)
    return out


@contextlib.contextmanager
def signals_held():
    """Hold SIGINT and SIGTERM back for the block (in the main thread; elsewhere it does
    nothing), then deliver one that came meanwhile: for importing compiled libraries.

    An interrupt inside the import of a compiled module reaches Python code the module's
    initialisation calls, and the library reports it as its own failure: pybind11 modules
    (open3d's, pycolmap's C++ backend) raise "ImportError: initialization failed", pycolmap then
    "Cannot import the C++ backend" (a traceback, exit 1).  So, for the block:

    * the signals are blocked in this thread: threads the import starts inherit the mask, so a
      signal never lands in a library thread (glog's handler, which pycolmap's import installs,
      would kill the process there);
    * their Python handlers only note the signal: one delivered to another thread, or one
      already received as the block began, interrupts nothing inside the import;
    * afterwards the handlers in place before the block are set again (a library that replaced
      them, such as glog, loses them), and a noted or held-back signal reaches them.
    """
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "pthread_sigmask"):
        yield
        return
    signals = (signal.SIGTERM, signal.SIGINT)
    saved = {s: signal.getsignal(s) for s in signals}
    noted: list[int] = []
    for sig, handler in saved.items():
        if callable(handler):
            signal.signal(sig, lambda signum, frame: noted.append(signum))
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, signals)
    try:
        yield
    finally:
        for sig, handler in saved.items():
            if handler is not None:
                signal.signal(sig, handler)
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # a held-back signal arrives now
        if noted and callable(saved[noted[0]]):
            saved[noted[0]](noted[0], None)  # Ctrl-C's, or cider's SIGTERM handler: KeyboardInterrupt


def import_pycolmap():
    """``pycolmap``, imported with the signals held back (:func:`signals_held`), which also
    gives cider's SIGTERM and SIGINT handlers back after glog's failure-signal handler, installed
    at import, replaced them (on SIGTERM it prints a C stack trace and kills the process at
    once: no temporary files removed, no lock released)."""
    if "pycolmap" in sys.modules:
        return sys.modules["pycolmap"]
    with signals_held():
        import pycolmap  # here, not at the top: under signals_held
    return pycolmap


_STEADY_MALLOC = False


def steady_malloc(threshold: int = 8 << 20) -> bool:
    """Fix glibc malloc's mmap threshold at ``threshold`` bytes for the rest of the process.

    By default glibc raises the threshold after a large block is freed (up to 32 MiB), so
    later blocks up to that size come from the heap. Their freed holes stay resident, and the
    peak RSS of a large forward then varies from run to run (CIDER at 1600x1200, D = 192:
    2.4-3.4 GiB). With the threshold fixed, every block from ``threshold`` up is mapped on its
    own and returned when freed (docs/BENCHMARKS.md, "The peak from run to run"). Returns whether it is in effect; False
    where the C library is not glibc.
    """
    global _STEADY_MALLOC
    if _STEADY_MALLOC:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)
        if not hasattr(libc, "gnu_get_libc_version"):  # musl and others: no such mallopt
            return False
        M_MMAP_THRESHOLD = -3
        _STEADY_MALLOC = libc.mallopt(M_MMAP_THRESHOLD, int(threshold)) == 1
    except (OSError, AttributeError):
        return False
    return _STEADY_MALLOC
