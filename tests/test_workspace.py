"""Workspace helpers: image sizes are remembered per file, and forgotten when the file changes."""
import os

import numpy as np

from cider_pipeline.io.images import write_image
from cider_pipeline.workspace import image_size


def test_image_size_follows_the_file(tmp_path):
    p = tmp_path / "a.png"
    write_image(p, np.zeros((8, 10, 3), np.uint8))
    assert image_size(p) == (10, 8)
    assert image_size(p) == (10, 8)
    write_image(p, np.zeros((9, 12, 3), np.uint8))
    st = p.stat()
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a new modification time, surely
    assert image_size(p) == (12, 9)


def test_header_sizes_of_the_real_photos_are_the_decoded_ones():
    from pathlib import Path

    from cider_pipeline.io.images import is_image_name, plain_image_size, read_image

    root = Path(__file__).resolve().parents[1]
    photos = sorted((root / "examples" / "templeSparseRing" / "images").iterdir())[:3]
    for name in ("dtu_scan37/images", "fountain-P11/images", "sacre_coeur", "kermit"):  # JPEG, PNG
        d = root.parent / "shared" / "data" / name
        photos += sorted(p for p in d.iterdir() if is_image_name(p))[:2] if d.is_dir() else []
    for p in photos:
        size = plain_image_size(p)
        assert size is None or size == read_image(p).shape[1::-1], p


def test_record_settings_leave_out_later_settings_at_their_old_behaviour():
    from cider_pipeline import workspace as ws_

    s = {"a": 1, "ema": 0.0, "max_normal_error": None}
    added = {"ema": 0.0, "max_normal_error": None}
    assert ws_.record_settings(s, added) == {"a": 1}
    assert ws_.record_settings({**s, "ema": 0.5, "max_normal_error": 10.0}, added) == \
        {"a": 1, "ema": 0.5, "max_normal_error": 10.0}
    assert s == {"a": 1, "ema": 0.0, "max_normal_error": None}   # the input is left as it was
