"""Duplicate photos (cider_pipeline/sfm/photos.py, skip_duplicates): byte-identical and
near-identical copies are skipped before SfM with a warning naming both files, and recorded."""
import logging
import shutil

import cv2
import numpy as np
import pytest

from conftest import EXAMPLE
from cider_pipeline import sfm
from cider_pipeline.sfm import photos
from cider_pipeline.utils import CiderError


def scene(path, seed, w=160, h=120):
    """A photo of smooth random blobs (distinct photos differ by tens of grey levels)."""
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(0, 256, (6, 8, 3), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)
    cv2.imwrite(str(path), img)
    return img


def test_byte_identical_and_near_identical_copies_are_skipped_naming_both(tmp_path, caplog):
    for i in range(3):
        scene(tmp_path / f"p{i}.png", seed=i)
    shutil.copy(tmp_path / "p1.png", tmp_path / "p1_copy.png")  # the same bytes
    img = cv2.imread(str(tmp_path / "p2.png"))
    small = cv2.resize(img, (80, 60), interpolation=cv2.INTER_AREA)  # re-encoded at half size
    cv2.imwrite(str(tmp_path / "p2_small.jpg"), small, [cv2.IMWRITE_JPEG_QUALITY, 70])
    names = sorted(p.name for p in tmp_path.iterdir())
    with caplog.at_level(logging.WARNING, logger="cider"):
        kept, skipped = photos.skip_duplicates(tmp_path, names)
    assert kept == ["p0.png", "p1.png", "p2.png"]
    by_name = {s["name"]: s for s in skipped}
    assert set(by_name) == {"p1_copy.png", "p2_small.jpg"}
    assert by_name["p1_copy.png"]["duplicate_of"] == "p1.png"
    assert "byte-identical to p1.png" in by_name["p1_copy.png"]["reason"]
    assert by_name["p2_small.jpg"]["duplicate_of"] == "p2.png"
    assert "nearly identical to p2.png" in by_name["p2_small.jpg"]["reason"]
    for s in skipped:  # the warning names both files
        assert any(s["name"] in r.message and s["duplicate_of"] in r.message for r in caplog.records)


def test_distinct_photos_and_other_aspect_ratios_are_kept(tmp_path):
    for i in range(4):
        scene(tmp_path / f"p{i}.png", seed=10 + i)
    img = cv2.imread(str(tmp_path / "p0.png"))
    cv2.imwrite(str(tmp_path / "wide.png"), cv2.resize(img, (200, 120)))  # same content, another shape
    names = sorted(p.name for p in tmp_path.iterdir())
    kept, skipped = photos.skip_duplicates(tmp_path, names)
    assert kept == names and skipped == []


def test_neighbouring_views_of_the_example_are_not_duplicates(tmp_path):
    names = [f"templeSR{i:04d}.png" for i in range(2, 10)]  # 22.5 deg apart
    kept, skipped = photos.skip_duplicates(EXAMPLE, names)
    assert kept == names and skipped == []


def test_too_few_distinct_photos_is_an_error(tmp_path):
    scene(tmp_path / "a.png", seed=1)
    scene(tmp_path / "b.png", seed=2)
    shutil.copy(tmp_path / "a.png", tmp_path / "c.png")
    with pytest.raises(CiderError, match=r"only 2 distinct image\(s\) of 3"):
        photos.skip_duplicates(tmp_path, ["a.png", "b.png", "c.png"])


def test_sfm_gives_colmap_only_the_distinct_photos(tmp_path, monkeypatch):
    d = tmp_path / "photos"
    d.mkdir()
    for i in range(3):
        scene(d / f"p{i}.png", seed=20 + i)
    shutil.copy(d / "p0.png", d / "p9.png")
    seen = {}

    def stop(database, image_dir, groups, *a, **k):  # what SfM gives COLMAP, then stop
        seen["names"] = sorted(n for g in groups for n in g.names)
        raise CiderError("stop here")

    monkeypatch.setattr("cider_pipeline.sfm.modes.extract_features_by_camera", stop)
    with pytest.raises(CiderError, match="stop here"):
        sfm.main(d, tmp_path / "ws", progress=False)
    assert seen["names"] == ["p0.png", "p1.png", "p2.png"]
