"""PFM maps (cider_pipeline.io.pfm): round trip, orientation and MVSNet's header."""
import numpy as np
import pytest

from cider_pipeline.io.pfm import read_pfm, write_pfm
from cider_pipeline.utils import CiderError


def test_round_trip_and_orientation(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4) / 7
    a[0] = [100, 200, 300, 400]  # distinctive first (top) row
    path = tmp_path / "d.pfm"
    write_pfm(path, a)
    b = read_pfm(path)
    assert b.dtype == np.float32 and b.shape == (3, 4)
    assert np.array_equal(b, a) and np.array_equal(b[0], [100, 200, 300, 400])


def test_header_and_bottom_up_storage(tmp_path):
    a = np.array([[1, 2, 3], [4, 5, 6]], np.float32)
    path = tmp_path / "d.pfm"
    write_pfm(path, a)
    data = path.read_bytes()
    assert data.startswith(b"Pf\n3 2\n-1\n")  # MVSNet's save_pfm: W H, negative scale = little-endian
    body = np.frombuffer(data[len(b"Pf\n3 2\n-1\n"):], "<f4")
    assert np.array_equal(body, [4, 5, 6, 1, 2, 3])  # PFM rows are bottom-up


def test_colour_round_trip(tmp_path):
    a = np.random.default_rng(0).random((5, 6, 3)).astype(np.float32)
    write_pfm(tmp_path / "c.pfm", a)
    assert (tmp_path / "c.pfm").read_bytes().startswith(b"PF\n6 5\n")
    assert np.array_equal(read_pfm(tmp_path / "c.pfm"), a)


def test_reads_big_endian(tmp_path):
    a = np.array([[1.5, -2.0], [3.25, 0.0]], np.float32)
    path = tmp_path / "be.pfm"
    path.write_bytes(b"Pf\n2 2\n1.0\n" + np.flipud(a).astype(">f4").tobytes())
    assert np.array_equal(read_pfm(path), a)


def test_bad_files(tmp_path):
    (tmp_path / "x.pfm").write_bytes(b"P6\n2 2\n255\n")
    with pytest.raises(CiderError, match="x.pfm: not a PFM"):
        read_pfm(tmp_path / "x.pfm")
    (tmp_path / "t.pfm").write_bytes(b"Pf\n4 4\n-1\n" + b"\0" * 12)
    with pytest.raises(CiderError, match=r"t.pfm: truncated PFM \(3 of 16 values\)"):
        read_pfm(tmp_path / "t.pfm")
    with pytest.raises(CiderError, match="missing.pfm: cannot read PFM"):
        read_pfm(tmp_path / "missing.pfm")
    with pytest.raises(ValueError, match=r"HxW or HxWx3 array, got shape \(2, 2, 2\)"):
        write_pfm(tmp_path / "bad.pfm", np.zeros((2, 2, 2)))
    assert not (tmp_path / "bad.pfm").exists()
