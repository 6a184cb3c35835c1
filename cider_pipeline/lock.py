"""One cider run per workspace: the lock file ``OUT/.cider.lock``.

Two runs writing the same workspace at once (``cider depth OUT`` started twice, ``cider fuse``
while ``cider reconstruct`` is still computing depth) would overwrite each other's files and
records.  :func:`workspace_lock` lets only one of them in; the other stops at once with a
one-line :class:`~cider_pipeline.utils.CiderError`.

How it works
------------
* The lock file is created with ``os.open(O_CREAT | O_EXCL)``: of several runs that find no
  lock, exactly one creates it.  It holds JSON ``{pid, host, command, started}``.
* Where ``fcntl`` exists (Linux, macOS) the owner also holds ``fcntl.flock(LOCK_EX)`` on the open
  file for as long as it runs.  The kernel drops that lock when the process ends, however it
  ends (``kill -9`` included), so "the file is there but nobody holds its flock" means the
  owner is gone.  A run that finds a lock file tries ``flock(LOCK_EX | LOCK_NB)`` on it:
  - it fails: a live run holds it -> "in use";
  - it succeeds: the owner is gone (even if its pid has been reused by another process
    since), unless the lock comes from another host (the file may be on a shared disk whose
    flocks we cannot see) -> "in use"; otherwise the stale lock is *taken over in place*: truncated and rewritten with our own
    JSON while we hold its flock.  The file is never deleted and re-created during a takeover,
    so two runs racing for the same stale lock cannot both win: only one gets its flock.
* A run that gets the flock of a file that is no longer the one at ``OUT/.cider.lock`` (its
  owner released it meanwhile) starts over.  An empty or unreadable lock file younger than a
  couple of seconds is one being written right now (the tiny gap between ``O_EXCL`` and
  ``flock``): we wait a moment and look again; an older one is a leftover and is taken over.
* Release (on leaving the block, also on an exception or ``KeyboardInterrupt``) deletes the file
  *while still holding its flock*, then closes it; a forked child never releases its parent's
  lock.
* Without ``fcntl`` (Windows), or where the filesystem has no flock, only ``O_EXCL`` and the
  recorded pid (``os.kill(pid, 0)``) protect the workspace; the
  takeover of a stale lock is then best effort, and the pid of a lock is taken to be alive
  (``os.kill`` would terminate the process there), so a stale lock has to be deleted by hand.
"""
from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import socket
import sys
import time
from datetime import datetime
from pathlib import Path

from .utils import CiderError
from .workspace import remove_leftovers

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

logger = logging.getLogger("cider")

LOCK_NAME = ".cider.lock"
_YOUNG_S = 2.0  # an empty lock file younger than this is being written right now
_MAX_TRIES = 200  # x _WAIT_S: give up (as "in use") after about 10 s of changing lock files
_WAIT_S = 0.05


def lock_path(out_dir) -> Path:
    return Path(out_dir) / LOCK_NAME


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists on this host (a recycled pid counts as alive)."""
    if os.name != "posix":  # pragma: no cover - os.kill(pid, 0) would kill it on Windows
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, belongs to another user
        return True
    except OSError:
        return False
    return True


def _read_owner(fd) -> dict | None:
    """The JSON of an open lock file, or None when it is empty or not ours."""
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        data = b""
        while chunk := os.read(fd, 65536):
            data += chunk
        owner = json.loads(data.decode())
    except (OSError, ValueError):
        return None
    if not isinstance(owner, dict) or not isinstance(owner.get("pid"), int) or owner["pid"] <= 0:
        return None
    return owner


def _write_owner(fd, owner: dict) -> None:
    data = (json.dumps(owner, sort_keys=True) + "\n").encode()
    os.ftruncate(fd, 0)
    os.lseek(fd, 0, os.SEEK_SET)
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]
    with contextlib.suppress(OSError):
        os.fsync(fd)


def _try_flock(fd) -> bool | None:
    """True: we now hold the file's flock; False: another process does; None: no flock here."""
    if fcntl is None:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError as e:
        if e.errno in (errno.EAGAIN, errno.EACCES):
            return False
        # flock not supported by this filesystem: rely on O_EXCL and the pid alone
        logger.debug("flock on the lock file failed (%s); using the recorded pid only", e)
        return None
    return True


def _same_file(fd, path: Path) -> bool:
    try:
        a, b = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _describe(owner: dict | None, host: str) -> str:
    if not owner:
        return "its owner is unknown"
    where = "" if owner.get("host") in (None, host) else f" on host {owner['host']}"
    started = f", started {owner['started']}" if owner.get("started") else ""
    return f"pid {owner['pid']}{where}{started}"


def _in_use(out: Path, owner: dict | None, host: str) -> CiderError:
    return CiderError(f"{out} is in use by another cider run ({_describe(owner, host)}); wait for it to "
                      f"finish, or delete {lock_path(out)} if that run is gone")


def _cannot_write(out: Path, e: OSError) -> CiderError:
    return CiderError(f"cannot write to {out} ({e.strerror or e})")


def _acquire(out: Path, command: str | None) -> int:
    """Take the lock of ``out`` (already a folder); returns the open, flocked file descriptor."""
    path = lock_path(out)
    host = socket.gethostname()
    me = {"pid": os.getpid(), "host": host,
          "command": command if command is not None else " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
          "started": datetime.now().astimezone().isoformat(timespec="seconds")}
    last_owner = None
    for _ in range(_MAX_TRIES):
        # 1. no lock yet: create it; exactly one racer succeeds
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            fd = None
        except OSError as e:
            raise _cannot_write(out, e) from None
        if fd is not None:
            # a racer may hold the flock of our fresh, still empty file for an instant: wait for it
            locked = False
            try:
                deadline = time.monotonic() + _YOUNG_S
                locked = _try_flock(fd)
                while locked is False and time.monotonic() < deadline:
                    time.sleep(0.01)
                    locked = _try_flock(fd)
                if locked is not False:  # ours (None: no flock here, O_EXCL made it ours)
                    _write_owner(fd, me)
            except BaseException as e:
                if locked is not False:  # it is ours: remove it (a racer's takeover is not)
                    with contextlib.suppress(OSError):
                        os.unlink(path)
                os.close(fd)
                if isinstance(e, OSError):
                    raise _cannot_write(out, e) from None
                raise
            if locked is not False:
                return fd
            os.close(fd)  # someone took it over after all: look again
            continue

        # 2. a lock exists: is its owner still there?
        try:
            fd = os.open(path, os.O_RDWR)
        except FileNotFoundError:
            continue  # released meanwhile
        except OSError as e:
            raise _cannot_write(out, e) from None
        try:
            verdict, owner = _inspect(fd, path, host)
            last_owner = owner or last_owner
            if verdict == "in use":
                raise _in_use(out, last_owner, host)
            if verdict == "take":
                if owner is None:
                    logger.warning("%s is empty or unreadable; taking it over", path)
                else:
                    logger.warning("taking over the lock of %s from a cider run that is gone (%s)",
                                   out, _describe(owner, host))
                _write_owner(fd, me)
                return fd
        except OSError as e:
            os.close(fd)
            raise _cannot_write(out, e) from None
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)  # "again" / "wait": let go of it before looking again
        if verdict == "wait":
            time.sleep(_WAIT_S)
    raise _in_use(out, last_owner, host)


def _inspect(fd, path: Path, host: str) -> tuple[str, dict | None]:
    """What to do with an existing lock file open on ``fd``: "in use", "take", "again" or "wait".

    On "take" we hold its flock.
    """
    flocked = _try_flock(fd)
    if flocked is False:
        return "in use", _read_owner(fd)
    if not _same_file(fd, path):
        return "again", None  # released (and maybe re-created) while we opened it
    owner = _read_owner(fd)
    if owner is None:
        if time.time() - os.fstat(fd).st_mtime < _YOUNG_S:
            return "wait", None  # being written right now
        return "take", None
    if owner.get("host", host) != host:
        return "in use", owner  # its pid cannot be checked from here
    if flocked is None and pid_alive(owner["pid"]):
        return "in use", owner  # without flock the recorded pid is all we have
    # with flock, a free flock means the owner is gone, even if its pid was reused since
    return "take", owner


def _release(fd, path: Path, owner_pid: int) -> None:
    try:
        if os.getpid() == owner_pid and _same_file(fd, path):
            with contextlib.suppress(OSError):
                os.unlink(path)  # while still holding the flock: nobody can take it over meanwhile
    finally:
        os.close(fd)  # drops the flock


@contextlib.contextmanager
def workspace_lock(out_dir, *, create: bool = True, command: str | None = None):
    """Hold ``OUT/.cider.lock`` for the duration of the block; one cider run per workspace.

    ``create``: make ``out_dir`` (and its parents) when it does not exist.  With
    ``create=False`` a missing folder is left alone and not locked (a stage that reads an
    existing workspace then reports the missing folder in its own words).  ``command`` is
    recorded in the lock file (default: this process's command line).

    Raises CiderError when another live run holds the lock, or when ``out_dir`` cannot be
    written.  A lock whose run is gone is taken over, with a warning.  Once the lock is held,
    the temporary files a killed run left are removed
    (:func:`cider_pipeline.workspace.remove_leftovers`).
    """
    out = Path(out_dir)
    if not out.is_dir():
        if not create and not out.exists():
            yield None
            return
        if out.exists():
            raise CiderError(f"{out}: not a folder")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise _cannot_write(out, e) from None
    fd = _acquire(out, command)
    pid = os.getpid()
    try:
        remove_leftovers(out)  # what a killed run left: nobody else writes here now
        yield lock_path(out)
    finally:
        _release(fd, lock_path(out), pid)
