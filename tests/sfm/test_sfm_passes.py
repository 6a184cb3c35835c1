"""SfM's second pass (cider_pipeline/sfm/modes.py, full_sfm; colmap_steps.SECOND_PASS): its
settings, which pass is kept, the cameras it shares, and a real run in which the first pass
leaves photos unregistered."""
import shutil

import cv2
import numpy as np
import pycolmap
import pytest

from conftest import EXAMPLE
from cider_pipeline import sfm, workspace
from cider_pipeline.sfm import colmap_steps
from cider_pipeline.sfm.colmap_steps import SECOND_PASS, resolve_conf, second_pass_conf
from cider_pipeline.sfm.modes import SfmPass, pick_pass
from cider_pipeline.sfm.photos import camera_groups
from cider_pipeline.utils import CiderError


def test_second_pass_conf_puts_its_options_over_the_preset_and_leaves_the_preset_alone():
    cfg = resolve_conf("default")
    strong = second_pass_conf(cfg)
    assert strong["features"]["domain_size_pooling"] and strong["features"]["estimate_affine_shape"]
    assert strong["mapping"] == cfg["mapping"] and strong["matching"] == cfg["matching"]
    # what the second pass does not set stays the preset's
    assert strong["features"]["max_image_size"] == cfg["features"]["max_image_size"]
    assert strong["matching"]["matcher"] == cfg["matching"]["matcher"]
    assert not cfg["features"]["domain_size_pooling"] and not cfg["features"].get("estimate_affine_shape")


class FakeModel:
    def __init__(self, registered, error):
        self.registered, self.error = registered, error

    def num_reg_images(self):
        return self.registered

    def compute_mean_reprojection_error(self):
        return self.error


def fake_pass(number, *models):
    recs = {k: FakeModel(*m) for k, m in enumerate(models)}
    cameras = [{"images": 15, "focal": None}, {"images": 1, "focal": 900.0}]
    return SfmPass(number, None, recs, {f"{i}.png" for i in range(16)}, [], cameras, 1.0)


def test_the_pass_that_registers_more_is_kept_and_ties_go_to_the_lower_error():
    assert pick_pass([fake_pass(1, (13, 0.5)), fake_pass(2, (16, 0.9))]).number == 2
    assert pick_pass([fake_pass(1, (16, 0.9)), fake_pass(2, (12, 0.4), (4, 0.1))]).number == 1  # largest model counts
    assert pick_pass([fake_pass(1, (16, 0.9)), fake_pass(2, (16, 0.6))]).number == 2
    assert pick_pass([fake_pass(1, (16, 0.6)), fake_pass(2, (16, 0.9))]).number == 1
    assert pick_pass([fake_pass(1), fake_pass(2, (5, 1.0))]).number == 2  # no model at all in pass 1
    record = fake_pass(2, (16, 0.61234567)).record(kept=True)
    assert record == {"pass": 2, "registered": 16, "images": 16, "mean_reprojection_error": 0.6123,
                      "cameras": 2, "shared_cameras": 1, "focal_priors": 1, "seconds": 1.0, "kept": True}


def test_camera_groups_single_by_size_or_one_per_photo(tmp_path):
    for name, (w, h) in {"a.png": (80, 60), "b.png": (80, 60), "c.png": (60, 80)}.items():
        cv2.imwrite(str(tmp_path / name), np.zeros((h, w, 3), np.uint8))
    names = ["a.png", "b.png", "c.png"]
    by_size = camera_groups(tmp_path, tmp_path, names, "agree")
    assert [(g.names, g.size) for g in by_size] == [(["a.png", "b.png"], (80, 60)), (["c.png"], (60, 80))]
    assert [g.names for g in camera_groups(tmp_path, tmp_path, names, "exif")] == [["a.png"], ["b.png"], ["c.png"]]
    assert [g.names for g in camera_groups(tmp_path, tmp_path, names[:2], "single")] == [names[:2]]
    assert all(g.focal is None for g in by_size)


@pytest.mark.slow
def test_a_weak_first_pass_is_followed_by_a_second_that_is_kept(tmp_path, monkeypatch):
    # six neighbouring temple views; a first pass with 40 features a photo cannot register
    # them all, the second (its features raised here) registers more with one shared camera
    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(6, 12):
        shutil.copy(EXAMPLE / f"templeSR{i:04d}.png", photos)
    shutil.copy(EXAMPLE / "templeSR0006.png", photos / "zz_copy.png")  # skipped, and recorded
    monkeypatch.setitem(colmap_steps.SECOND_PASS, "features",
                        {**SECOND_PASS["features"], "max_num_features": 4096})
    s = sfm.main(photos, tmp_path / "ws", {"features": {"max_num_features": 40, "max_image_size": 640}},
                 num_threads=2, progress=False)
    first, second = s["passes"][:2]  # a third pass runs only if the second leaves photos unregistered
    assert len(s["passes"]) == (2 if second["registered"] == 6 else 3)
    assert first["pass"] == 1 and not first["kept"] and first["registered"] < 6
    assert second["pass"] == 2 and second["registered"] > first["registered"]
    kept = [p for p in s["passes"] if p["kept"]]
    assert len(kept) == 1 and kept[0]["registered"] == s["registered"] == max(p["registered"] for p in s["passes"])
    assert second["cameras"] == second["shared_cameras"] == 1 and first["shared_cameras"] == 0
    assert first["cameras"] == 6 and s["camera_groups"][0]["images"] == 6
    assert {"extract", "match", "map", "extract_2", "match_2", "map_2"} <= set(s["stage_times"])
    assert s["images"] == 7 and [(d["name"], d["duplicate_of"]) for d in s["images_skipped"]] == \
        [("zz_copy.png", "templeSR0006.png")]
    assert workspace.read_record(tmp_path / "ws", "sfm")["summary"]["passes"] == s["passes"]
    # the database kept is the second pass's: one camera for the six photos
    db = pycolmap.Database.open(str(tmp_path / "ws" / "sfm" / "database.db"))
    try:
        assert db.num_cameras() == 1 and db.num_images() == 6
    finally:
        db.close()
    # without the second pass the weak first pass is all there is
    if first["registered"] >= 3:
        s1 = sfm.main(photos, tmp_path / "ws1", {"features": {"max_num_features": 40, "max_image_size": 640}},
                      num_threads=2, progress=False, second_pass=False)
        assert len(s1["passes"]) == 1 and s1["registered"] == first["registered"]
    else:
        with pytest.raises(CiderError, match="SfM"):
            sfm.main(photos, tmp_path / "ws1", {"features": {"max_num_features": 40, "max_image_size": 640}},
                     num_threads=2, progress=False, second_pass=False)
