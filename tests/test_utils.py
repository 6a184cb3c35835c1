"""Atomic writes: the target appears whole or not at all, with ordinary permissions."""
import os

import pytest

from cider_pipeline.utils import atomic_path, atomic_write_text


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
    from pathlib import Path

    import pytest

    from cider_pipeline.utils import match_by_name

    def stem(s):
        return Path(s).stem
    # exact names first; then stems, only where one to one ("b.png"/"b.jpg" both want camera "b")
    out = match_by_name(["a.png", "b.png", "b.jpg", "c.png", "x.png"], ["a.png", "b", "c.tif"], [(stem, stem)])
    assert out == {"a.png": "a.png", "c.png": "c.tif"}
    with pytest.raises(ValueError, match="b.jpg, b.png"):
        def refuse(ns, ts):
            raise ValueError(", ".join(sorted(ns)))
        match_by_name(["b.png", "b.jpg"], ["b"], [(stem, stem)], refuse)
    # keys are tried in turn: file name before stem
    name = (lambda s: Path(s).name, lambda s: Path(s).name)
    assert match_by_name(["d/a.png", "d/a.jpg"], ["a.jpg", "a.tif"], [name, (stem, stem)]) == {"d/a.jpg": "a.jpg", "d/a.png": "a.tif"}
