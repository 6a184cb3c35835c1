"""One cider run per workspace: OUT/.cider.lock, its takeover when stale, and SIGTERM = Ctrl-C."""
import hashlib
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from cider_pipeline.lock import LOCK_NAME, workspace_lock
from cider_pipeline.utils import CiderError

from conftest import one_line_error, run

REPO = Path(__file__).resolve().parents[1]

fcntl = pytest.importorskip("fcntl")


def python(code, **kw):
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], cwd=REPO, env=env,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, **kw)


def dead_pid():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def snapshot(root):
    return {str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(Path(root).rglob("*")) if p.is_file()}


@pytest.fixture
def cider_log():
    """Records of the 'cider' logger (the CLI turns its propagation off, so caplog may miss them)."""
    records = []

    class H(logging.Handler):
        def emit(self, record):
            records.append(record)

    logger = logging.getLogger("cider")
    h = H(logging.WARNING)
    logger.addHandler(h)
    yield records
    logger.removeHandler(h)


def test_lock_file_records_the_owner_and_is_removed_on_exit(tmp_path):
    out = tmp_path / "new" / "ws"  # does not exist yet: created
    with workspace_lock(out, command="cider depth ws") as path:
        assert path == out / LOCK_NAME
        owner = json.loads(path.read_text())
        assert owner["pid"] == os.getpid()
        assert owner["command"] == "cider depth ws"
        assert owner["host"] and owner["started"]
    assert out.is_dir()
    assert not (out / LOCK_NAME).exists()


def test_second_lock_is_refused_naming_the_pid_then_free_after_release(tmp_path):
    with workspace_lock(tmp_path):
        with pytest.raises(CiderError) as e:
            with workspace_lock(tmp_path):
                pytest.fail("two locks on one workspace")
        msg = str(e.value)
        assert "in use by another cider run" in msg
        assert f"pid {os.getpid()}" in msg
        assert str(tmp_path / LOCK_NAME) in msg  # tells what to delete if that run is gone
        assert (tmp_path / LOCK_NAME).exists()  # the refused attempt did not remove the holder's lock
    with workspace_lock(tmp_path):
        pass
    assert not (tmp_path / LOCK_NAME).exists()


def test_a_lock_held_by_another_process_is_refused(tmp_path):
    p = python(f"""
        import sys
        from cider_pipeline.lock import workspace_lock
        with workspace_lock({str(tmp_path)!r}):
            print("held", flush=True)
            sys.stdin.read()
    """)
    try:
        assert p.stdout.readline().strip() == "held", p.stderr.read()
        with pytest.raises(CiderError, match=rf"in use by another cider run \(pid {p.pid}, started"):
            with workspace_lock(tmp_path):
                pass
    finally:
        p.communicate("", timeout=30)
    assert p.returncode == 0
    assert not (tmp_path / LOCK_NAME).exists()


def test_stale_lock_of_a_dead_pid_is_taken_over(tmp_path, cider_log):
    pid = dead_pid()
    (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": pid, "host": socket.gethostname(),
                                                  "command": "cider depth", "started": "earlier"}))
    with workspace_lock(tmp_path) as path:
        assert json.loads(path.read_text())["pid"] == os.getpid()
    assert not (tmp_path / LOCK_NAME).exists()
    assert any(f"pid {pid}" in r.getMessage() and "gone" in r.getMessage() for r in cider_log)


def test_stale_lock_whose_pid_was_reused_is_taken_over(tmp_path, cider_log):
    """Nobody holds the flock: the owner is gone, though its pid now names a live process."""
    out = tmp_path / "ws"
    out.mkdir()
    live = os.getppid()  # alive, and not a cider run holding this lock
    (out / LOCK_NAME).write_text(json.dumps({"pid": live, "host": socket.gethostname(),
                                             "command": "cider depth", "started": "earlier"}))
    with workspace_lock(out):
        assert json.loads((out / LOCK_NAME).read_text())["pid"] == os.getpid()
    assert not (out / LOCK_NAME).exists()
    assert any(f"pid {live}" in r.getMessage() and "gone" in r.getMessage() for r in cider_log)


@pytest.mark.parametrize("content", ["", "{not json"])
def test_an_empty_or_unreadable_lock_nobody_holds_is_taken_over(tmp_path, cider_log, content):
    # e.g. a run killed between creating the lock file and writing its owner
    (tmp_path / LOCK_NAME).write_text(content)
    with workspace_lock(tmp_path) as path:
        assert json.loads(path.read_text())["pid"] == os.getpid()
    assert not (tmp_path / LOCK_NAME).exists()
    assert any("empty or unreadable; taking it over" in r.getMessage() for r in cider_log)


def test_a_flock_held_lock_is_in_use_even_if_its_recorded_pid_is_dead(tmp_path):
    # e.g. a forked worker of a killed run still holds the open lock file
    path = tmp_path / LOCK_NAME
    path.write_text(json.dumps({"pid": dead_pid(), "host": socket.gethostname(), "started": "earlier"}))
    with open(path) as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(CiderError, match="in use by another cider run"):
            with workspace_lock(tmp_path):
                pass
    assert path.exists()


def test_lock_from_another_host_is_not_taken_over(tmp_path):
    (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": dead_pid(), "host": "some-other-host.invalid",
                                                  "started": "earlier"}))
    with pytest.raises(CiderError, match="on host some-other-host.invalid"):
        with workspace_lock(tmp_path):
            pass


def test_racers_for_a_stale_lock_cannot_both_win(tmp_path):
    (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": dead_pid(), "host": socket.gethostname(),
                                                  "started": "earlier"}))
    code = f"""
        import sys
        from cider_pipeline.lock import workspace_lock
        from cider_pipeline.utils import CiderError
        sys.stdin.readline()  # "go": all racers start together
        try:
            with workspace_lock({str(tmp_path)!r}):
                print("won", flush=True)
                sys.stdin.read()  # hold it until every racer has answered
        except CiderError as e:
            print("busy", e, flush=True)
    """
    racers = [python(code) for _ in range(4)]
    try:
        for p in racers:
            p.stdin.write("go\n")
            p.stdin.flush()
        answers = [p.stdout.readline().split()[:1] for p in racers]
    finally:
        for p in racers:
            p.communicate("", timeout=30)
    assert sorted(answers) == [["busy"], ["busy"], ["busy"], ["won"]], answers
    assert all(p.returncode == 0 for p in racers)
    assert not (tmp_path / LOCK_NAME).exists()


def test_lock_removed_after_an_exception_or_interrupt(tmp_path):
    for exc in (RuntimeError("boom"), CiderError("bad input"), KeyboardInterrupt()):
        with pytest.raises(type(exc)):
            with workspace_lock(tmp_path):
                assert (tmp_path / LOCK_NAME).exists()
                raise exc
        assert not (tmp_path / LOCK_NAME).exists()


def test_missing_folder_is_not_created_without_create(tmp_path):
    with workspace_lock(tmp_path / "nothing", create=False) as path:
        assert path is None
    assert not (tmp_path / "nothing").exists()


def test_unwritable_output_folder(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(CiderError, match=r"cannot write to .*file/ws \("):
        with workspace_lock(tmp_path / "file" / "ws"):
            pass
    with pytest.raises(CiderError, match="not a folder"):
        with workspace_lock(tmp_path / "file"):
            pass


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root may write to read-only folders")
def test_read_only_output_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(CiderError, match=r"cannot write to .*ro \("):
            with workspace_lock(ro):
                pass
    finally:
        ro.chmod(0o755)


@pytest.mark.parametrize("command", ["fuse", "depth"])
def test_cli_refuses_a_workspace_in_use_and_leaves_it_unchanged(tiny_workspace, command):
    before = snapshot(tiny_workspace)
    with workspace_lock(tiny_workspace):
        lock_before = (tiny_workspace / LOCK_NAME).read_text()
        code, out = run(command, tiny_workspace)
        assert (tiny_workspace / LOCK_NAME).read_text() == lock_before
    assert code == 1, out
    line = one_line_error(out)
    assert "in use by another cider run" in line and f"pid {os.getpid()}" in line
    assert snapshot(tiny_workspace) == before


def test_cli_sfm_and_reconstruct_lock_out(tmp_path):
    out = tmp_path / "out"
    with workspace_lock(out):
        for command in ("sfm", "reconstruct"):
            code, text = run(command, tmp_path / "photos", out)
            assert code == 1, text
            line = one_line_error(text)
            assert "in use by another cider run" in line and f"pid {os.getpid()}" in line
    assert os.listdir(out) == []  # nothing written, the lock gone with its holder


@pytest.mark.parametrize("uses_pycolmap", [False, True])
def test_sigterm_exits_130_and_cleans_up(tmp_path, uses_pycolmap):
    # with pycolmap imported inside the run, as the stages import it: its glog would otherwise
    # take SIGTERM over (a C stack trace, the process killed with its lock and temp file left)
    p = python(f"""
        import time
        from pathlib import Path
        from cli.entry import install_sigterm_handler
        from cli.main import handle_errors
        from cider_pipeline.lock import workspace_lock
        from cider_pipeline.utils import atomic_path, import_pycolmap

        @handle_errors
        def run():
            if {uses_pycolmap!r}:
                import_pycolmap()
            with workspace_lock({str(tmp_path)!r}):
                with atomic_path(Path({str(tmp_path)!r}) / "result.txt") as tmp:
                    tmp.write_text("half")
                    print("ready", flush=True)
                    time.sleep(60)

        install_sigterm_handler()
        run()
    """)
    try:
        assert p.stdout.readline().strip() == "ready", p.stderr.read()
        assert (tmp_path / LOCK_NAME).exists()
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert err.strip() == "error: interrupted; finished work is kept: rerun the same command to resume"
    assert os.listdir(tmp_path) == []  # no lock, no result, no temporary file
