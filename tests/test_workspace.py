"""Workspace helpers: image sizes read from headers or decoded and remembered per file (and
forgotten when the file changes); the record's settings."""
import os

import numpy as np
import pytest

from cider_pipeline import workspace
from cider_pipeline.io.images import is_image_name, plain_image_size, read_image, write_image

from conftest import EXAMPLE, shared_data


def test_image_size_of_a_plain_png_follows_the_file(tmp_path):
    p = tmp_path / "a.png"  # a plain PNG: its size from the header, every time
    write_image(p, np.zeros((8, 10, 3), np.uint8))
    assert workspace.image_size(p) == (10, 8)
    write_image(p, np.zeros((9, 12, 3), np.uint8))
    assert workspace.image_size(p) == (12, 9)


def test_decoded_image_size_is_remembered_until_the_file_changes(tmp_path):
    p, other = tmp_path / "a.bmp", tmp_path / "b.bmp"  # .bmp: decoded for its size
    write_image(p, np.zeros((12, 16, 3), np.uint8))
    write_image(other, np.zeros((16, 12, 3), np.uint8))
    assert p.stat().st_size == other.stat().st_size  # (the two layouts take the same bytes)
    assert plain_image_size(p) is None
    assert workspace.image_size(p) == (16, 12)
    # another image under the same name, size and modification time: the remembered size
    st = p.stat()
    os.replace(other, p)
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert workspace.image_size(p) == (16, 12)
    # a new modification time: decoded again
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert workspace.image_size(p) == (12, 16)


def test_header_sizes_of_the_example_photos_are_the_decoded_ones():
    photos = sorted(EXAMPLE.iterdir())
    assert len(photos) == 16
    for p in photos:  # 8-bit RGB PNGs
        assert plain_image_size(p) == read_image(p).shape[1::-1] == (640, 480), p


@pytest.mark.parametrize("folder", ["dtu_scan37/images", "fountain-P11/images", "kermit", "sacre_coeur/mapping"])
def test_header_sizes_of_the_benchmark_photos_are_the_decoded_ones(folder):
    """PNG (DTU) and JPEG (the others; sacre_coeur's of mixed sizes, portrait and landscape)."""
    photos = sorted(p for p in shared_data(folder).iterdir() if is_image_name(p))
    assert photos
    for p in photos[:3]:
        assert plain_image_size(p) == read_image(p).shape[1::-1], p


def test_record_settings_leave_out_later_settings_at_their_old_behaviour():
    s = {"a": 1, "ema": 0.0, "max_normal_error": None}
    added = {"ema": 0.0, "max_normal_error": None}
    assert workspace.record_settings(s, added) == {"a": 1}
    assert workspace.record_settings({**s, "ema": 0.5, "max_normal_error": 10.0}, added) == \
        {"a": 1, "ema": 0.5, "max_normal_error": 10.0}
    assert s == {"a": 1, "ema": 0.0, "max_normal_error": None}   # the input is left as it was
