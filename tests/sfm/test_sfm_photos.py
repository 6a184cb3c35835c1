"""The photos SfM reads (cider_pipeline/sfm/photos.py): the folder checks, the skipped files,
and the single-camera check."""
import logging

import pytest

from conftest import noise_image
from cider_pipeline import sfm
from cider_pipeline.sfm import photos
from cider_pipeline.utils import CiderError


def test_missing_folder(tmp_path):
    with pytest.raises(CiderError, match=r"photos.*does not exist"):
        sfm.main(tmp_path / "photos", tmp_path / "out")
    assert not (tmp_path / "out" / "records").exists()


def test_empty_folder_and_no_images(tmp_path):
    (tmp_path / "photos").mkdir()
    with pytest.raises(CiderError, match=r"photos: no images"):
        sfm.main(tmp_path / "photos", tmp_path / "out")
    (tmp_path / "photos" / "notes.txt").write_text("hello")
    (tmp_path / "photos" / "sub").mkdir()
    noise_image(tmp_path / "photos" / "sub" / "deep.png")  # only the top level counts
    with pytest.raises(CiderError, match=r"photos: no images"):
        sfm.main(tmp_path / "photos", tmp_path / "out")


def test_two_images_are_too_few(tmp_path):
    d = tmp_path / "photos"
    d.mkdir()
    noise_image(d / "a.png", seed=1)
    noise_image(d / "b.jpg", seed=2)
    with pytest.raises(CiderError, match=r"photos: only 2 usable image\(s\) of 2.*at least 3"):
        sfm.main(d, tmp_path / "out")
    (d / "c.png").write_bytes(b"not a png at all")  # unreadable: still 2
    with pytest.raises(CiderError, match=r"only 2 usable image\(s\) of 3"):
        sfm.main(d, tmp_path / "out")


def test_unreadable_images_are_skipped_with_a_warning(tmp_path, caplog):
    d = tmp_path / "photos"
    d.mkdir()
    for i, name in enumerate(["c.png", "a.png", "b.jpg"]):
        noise_image(d / name, seed=i)
    (d / "broken.jpg").write_bytes(b"\xff\xd8garbage")
    (d / "empty.png").write_bytes(b"")
    (d / "readme.md").write_text("not an image")
    with caplog.at_level(logging.WARNING, logger="cider"):
        good, bad = photos.list_images(d)
    assert good == ["a.png", "b.jpg", "c.png"]
    assert [b["name"] for b in bad] == ["broken.jpg", "empty.png"]
    assert "broken.jpg" in caplog.text and "empty.png" in caplog.text


def test_single_camera_needs_photos_of_one_size(tmp_path):
    for i, (w, h) in enumerate([(64, 48), (64, 48), (80, 60)]):
        noise_image(tmp_path / f"{i}.png", w, h, seed=i)
    photos.check_single_camera(tmp_path, ["0.png", "1.png"])  # one size: no error
    with pytest.raises(CiderError, match=r"2.png: is 80x60 but 0.png is 64x48; --single-camera"):
        photos.check_single_camera(tmp_path, ["0.png", "1.png", "2.png"])
