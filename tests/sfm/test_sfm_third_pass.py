"""SfM's third pass (cider_pipeline/sfm/modes.py, run_passes; colmap_steps.THIRD_PASS) and the
contrast-enhanced extraction images a preset may ask for (photos.enhance_contrast,
``features.contrast_clip_limit``)."""
import cv2
import numpy as np
import pytest

from cider_pipeline.sfm import modes
from cider_pipeline.sfm.colmap_steps import (THIRD_PASS, resolve_conf, third_pass_camera_model,
                                             third_pass_conf)
from cider_pipeline.sfm.modes import SfmPass, run_passes
from cider_pipeline.sfm.photos import enhance_contrast, write_contrast_copies


class FakeModel:
    def __init__(self, registered, error=0.5):
        self.registered, self.error = registered, error

    def num_reg_images(self):
        return self.registered

    def compute_mean_reprojection_error(self):
        return self.error


def fake_pass(number, registered, images=16):
    recs = {0: FakeModel(registered)} if registered else {}
    return SfmPass(number, None, recs, {f"{i}.png" for i in range(images)}, [], [], 1.0)


EXTRA = [(2, {"c": 2}, "SIMPLE_RADIAL", "second"), (3, {"c": 3}, "SIMPLE_PINHOLE", "third")]


def run(first, registered_by_pass):
    calls = []

    def run_pass(number, conf, model):
        calls.append((number, conf, model))
        return fake_pass(number, registered_by_pass[number])

    return [p.number for p in run_passes(fake_pass(1, first), EXTRA, run_pass)], calls


def test_later_passes_run_only_while_photos_stay_unregistered():
    assert run(16, {}) == ([1], [])  # all registered on the first pass: nothing more runs
    assert run(13, {2: 16}) == ([1, 2], [(2, {"c": 2}, "SIMPLE_RADIAL")])
    assert run(3, {2: 3, 3: 9}) == ([1, 2, 3], [(2, {"c": 2}, "SIMPLE_RADIAL"), (3, {"c": 3}, "SIMPLE_PINHOLE")])
    # the best pass so far decides: a worse second pass does not hide a full first one, and a
    # first pass with no model at all is followed by both
    assert run(0, {2: 0, 3: 5})[0] == [1, 2, 3]
    assert run(15, {2: 10, 3: 16})[0] == [1, 2, 3]


def test_without_extra_passes_only_the_first_runs():
    assert [p.number for p in run_passes(fake_pass(1, 3), [], None)] == [1]


def test_third_pass_conf_and_camera_model():
    cfg = resolve_conf("default")
    third = third_pass_conf(cfg)
    for section, options in THIRD_PASS.items():
        assert {k: third[section][k] for k in options} == options
    assert third["features"]["max_image_size"] == cfg["features"]["max_image_size"]
    assert third["matching"]["matcher"] == cfg["matching"]["matcher"]
    assert "peak_threshold" not in cfg["features"] and not cfg["matching"]["guided_matching"]  # preset untouched
    assert third_pass_camera_model("SIMPLE_RADIAL") == third_pass_camera_model("OPENCV") == "SIMPLE_PINHOLE"
    assert third_pass_camera_model("PINHOLE") == "PINHOLE"


def test_enhance_contrast_raises_local_contrast_by_the_clip_limit():
    # noise of 5 grey levels (126..130, equally often): each tile's histogram has 5 bins of
    # N / 5 pixels, clipped at clip * N / 256 each, the excess (N - 5 clip N / 256) spread over
    # all 256 bins; the equalising map then steps 255 / N * (clip N / 256 + excess / 256) grey
    # levels per input level, which is the factor the spread of the image grows by
    grey = np.random.default_rng(0).integers(126, 131, (128, 128)).astype(np.uint8)
    for clip in (2.0, 3.0, 4.0):
        out = enhance_contrast(grey, clip_limit=clip)
        assert out.shape == grey.shape and out.dtype == np.uint8
        step = 255 / 256 * (clip + 1 - 5 * clip / 256)
        assert out.std() / grey.std() == pytest.approx(step, abs=0.15)
        assert np.corrcoef(out.ravel(), grey.ravel())[0, 1] > 0.99  # a monotone map of the grey levels
    flat = np.full((64, 64), 128, np.uint8)  # no contrast to raise: stays one level
    assert np.ptp(enhance_contrast(flat, 4.0)) == 0
    with pytest.raises(ValueError):
        enhance_contrast(np.zeros((8, 8, 3), np.uint8), 2.0)


def test_contrast_copies_have_the_same_names_and_sizes_and_leave_the_photos_alone(tmp_path):
    photos, dest = tmp_path / "photos", tmp_path / "features"
    photos.mkdir()
    rng = np.random.default_rng(0)
    for name, (h, w) in {"a.png": (48, 64), "b.jpg": (64, 48)}.items():
        cv2.imwrite(str(photos / name), (120 + rng.integers(0, 8, (h, w, 3))).astype(np.uint8))
    before = {p.name: p.read_bytes() for p in photos.iterdir()}
    assert write_contrast_copies(photos, dest, ["a.png", "b.jpg"], 3.0) == dest
    assert {p.name: p.read_bytes() for p in photos.iterdir()} == before
    for name in before:
        orig = cv2.imread(str(photos / name), cv2.IMREAD_UNCHANGED)
        copy = cv2.imread(str(dest / name), cv2.IMREAD_UNCHANGED)
        assert copy.ndim == 2 and copy.shape == orig.shape[:2]
        assert copy.std() > cv2.cvtColor(orig, cv2.COLOR_BGR2GRAY).std()


def test_a_pass_with_contrast_extracts_from_the_copies_and_maps_with_the_photos(tmp_path, monkeypatch):
    photos = tmp_path / "photos"
    photos.mkdir()
    names = ["a.png", "b.png"]
    for name in names:
        cv2.imwrite(str(photos / name), np.full((48, 64, 3), 100, np.uint8))
    seen = {}
    monkeypatch.setattr(modes, "extract_features_by_camera",
                        lambda db, source, groups, cfg, model, threads: seen.update(extract=source))
    monkeypatch.setattr(modes, "_images_read_by_colmap", lambda *a, **k: (set(names), []))
    monkeypatch.setattr(modes, "match_features", lambda *a: None)
    monkeypatch.setattr(modes, "map_images", lambda db, source, *a: seen.update(map=source) or {})
    cfg = resolve_conf({"features": {"contrast_clip_limit": 2.0}})
    p = modes._sfm_pass(1, tmp_path / "pass1", photos, photos, names, cfg, mapper="incremental",
                        camera_model="SIMPLE_RADIAL", cameras="agree", num_threads=1, progress=False, times={})
    assert seen == {"extract": tmp_path / "pass1" / "features", "map": photos}
    assert sorted(q.name for q in (tmp_path / "pass1" / "features").iterdir()) == names
    assert p.registered == 0
    seen.clear()
    modes._sfm_pass(2, tmp_path / "pass2", photos, photos, names, resolve_conf("default"), mapper="incremental",
                    camera_model="SIMPLE_RADIAL", cameras="agree", num_threads=1, progress=False, times={})
    assert seen == {"extract": photos, "map": photos} and not (tmp_path / "pass2" / "features").exists()
