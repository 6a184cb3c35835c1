"""The `cider` entry point: an interrupt at any moment, even while Python imports, exits 130
with one line."""
import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import REPO


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupt_while_importing_exits_130_with_one_line(tmp_path, sig):
    p = subprocess.Popen([sys.executable, "-c", "from cli.entry import main; main()", "depth", str(tmp_path)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    time.sleep(0.3)  # inside the imports of numpy, OpenCV and click (about a second)
    assert p.poll() is None, "finished before the signal"
    p.send_signal(sig)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert err.strip().splitlines() == ["error: interrupted; finished work is kept: rerun the same command to resume"]


def test_usage_errors_and_help_keep_clicks_exit_codes(tmp_path):
    def cider(*args):
        return subprocess.run([sys.executable, "-c", "from cli.entry import main; main()", *args],
                              capture_output=True, text=True, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert cider("--help").returncode == 0 and "Usage: cider" in cider("--help").stdout
    bad = cider("depth", "--bogus")
    assert bad.returncode == 2 and "No such option" in bad.stderr
    missing = cider("depth", str(tmp_path / "none"))
    assert missing.returncode == 1 and missing.stderr.strip().splitlines() == [
        f"error: {tmp_path / 'none'}: workspace folder does not exist"]
