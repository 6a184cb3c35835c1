"""Utilities: atomic writes (the target appears whole or not at all, with ordinary permissions),
matching file names to camera names, and steady_malloc (when depth asks for it)."""
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from cider_pipeline import depth
from cider_pipeline.model import PRESETS
from cider_pipeline.utils import atomic_path, atomic_write_text, match_by_name


def test_atomic_write_replaces_and_has_umask_permissions(tmp_path):
    p = tmp_path / "a.txt"
    atomic_write_text(p, "one")
    atomic_write_text(p, "two")
    assert p.read_text() == "two"
    mask = os.umask(0)
    os.umask(mask)
    assert (p.stat().st_mode & 0o777) == (0o666 & ~mask)
    assert [q.name for q in tmp_path.iterdir()] == ["a.txt"]


def test_atomic_path_leaves_the_old_file_on_failure(tmp_path):
    p = tmp_path / "b.txt"
    p.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(p) as tmp:
            tmp.write_text("half")
            raise RuntimeError("crash")
    assert p.read_text() == "old"
    assert [q.name for q in tmp_path.iterdir()] == ["b.txt"]


def test_match_by_name_pairs_exact_then_by_key_one_to_one():
    def stem(s):
        return Path(s).stem

    def refuse(ns, ts):
        raise ValueError(", ".join(sorted(ns)))

    # exact names first; then stems, only where one to one ("b.png"/"b.jpg" both want camera "b")
    out = match_by_name(["a.png", "b.png", "b.jpg", "c.png", "x.png"], ["a.png", "b", "c.tif"], [(stem, stem)])
    assert out == {"a.png": "a.png", "c.png": "c.tif"}
    with pytest.raises(ValueError, match="b.jpg, b.png"):  # the ambiguous names go to the refusal
        match_by_name(["b.png", "b.jpg"], ["b"], [(stem, stem)], refuse)
    # keys are tried in turn: file name before stem
    name = (lambda s: Path(s).name, lambda s: Path(s).name)
    assert match_by_name(["d/a.png", "d/a.jpg"], ["a.jpg", "a.tif"], [name, (stem, stem)]) == {"d/a.jpg": "a.jpg", "d/a.png": "a.tif"}


def test_steady_malloc_fixes_glibcs_threshold_once():
    """In a fresh process: True on glibc (and again on a second call), False elsewhere."""
    code = "from cider_pipeline.utils import steady_malloc; print(steady_malloc(), steady_malloc())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    glibc = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"
    assert out == (["True", "True"] if glibc else ["False", "False"])


def test_steady_malloc_only_for_large_forwards(monkeypatch):
    calls = []
    monkeypatch.setattr(depth, "steady_malloc", lambda: calls.append(1) or True)  # the name depth calls
    cfg = PRESETS["cider"]
    # the bundled example (640x480 -> 160x120 features) at D = 192: glibc's own threshold
    assert depth.steady_malloc_for(cfg, 120, 160, 192, 5) is False and calls == []
    # 1600x1200 at D = 192: fixed
    assert depth.steady_malloc_for(cfg, 300, 400, 192, 5) is True and calls == [1]
