"""SfM's COLMAP steps (cider_pipeline/sfm/colmap_steps.py): the presets and where the matcher is
chosen, the spatial matcher's GPS check, and which model is kept."""
import pycolmap
import pytest

from cider_pipeline.sfm import colmap_steps
from cider_pipeline.sfm.colmap_steps import (AUTO_EXHAUSTIVE_MAX_IMAGES, AUTO_INCREMENTAL_MAX_IMAGES, auto_mapper,
                                             auto_matcher, resolve_conf)
from cider_pipeline.utils import CiderError


def test_presets_grow_in_size_and_overrides_leave_them_unchanged():
    confs = colmap_steps.confs
    assert set(confs) >= {"fast", "default", "high"}
    sizes = [confs[k]["features"]["max_image_size"] for k in ("fast", "default", "high")]
    assert sizes == sorted(sizes) and len(set(sizes)) == 3
    cfg = resolve_conf("fast", matcher="sequential", max_image_size=640)
    assert cfg["matching"]["matcher"] == "sequential" and cfg["features"]["max_image_size"] == 640
    assert confs["fast"]["matching"]["matcher"] == "exhaustive"  # presets are not modified
    assert confs["fast"]["features"]["max_image_size"] == 1000
    # a dict like the presets updates the default preset's sections
    cfg = resolve_conf({"features": {"max_num_features": 100}})
    assert cfg["features"]["max_num_features"] == 100
    assert cfg["features"]["max_image_size"] == confs["default"]["features"]["max_image_size"]
    assert confs["default"]["features"]["max_num_features"] == 8192


def test_unknown_preset_and_matcher_are_errors():
    with pytest.raises(CiderError, match="unknown sfm preset 'ultra'"):
        resolve_conf("ultra")
    with pytest.raises(CiderError, match="unknown matcher 'vocab'"):
        resolve_conf("default", matcher="vocab")


def test_auto_matcher_switches_large_sets_to_sequential():
    n = AUTO_EXHAUSTIVE_MAX_IMAGES
    assert auto_matcher(resolve_conf("default"), n, None)["matching"]["matcher"] == "exhaustive"
    assert auto_matcher(resolve_conf("default"), n + 1, None)["matching"]["matcher"] == "sequential"
    # an explicit choice is kept
    cfg = resolve_conf("default", matcher="exhaustive")
    assert auto_matcher(cfg, n + 1, "exhaustive")["matching"]["matcher"] == "exhaustive"


def test_auto_mapper_maps_large_sets_globally(monkeypatch):
    n = AUTO_INCREMENTAL_MAX_IMAGES
    assert n >= AUTO_EXHAUSTIVE_MAX_IMAGES  # sets that are matched exhaustively are mapped incrementally
    assert auto_mapper(2, None) == auto_mapper(n, None) == "incremental"
    assert auto_mapper(n + 1, None) == "global"
    # an explicit choice is kept, whatever the size
    assert auto_mapper(n + 1, "incremental") == "incremental" and auto_mapper(3, "global") == "global"
    # a pycolmap without a global mapper keeps the incremental one
    monkeypatch.delattr(pycolmap, "global_mapping")
    assert auto_mapper(n + 1, None) == "incremental"


def test_spatial_matching_needs_gps(tmp_path):
    db = pycolmap.Database.open(str(tmp_path / "database.db"))
    db.close()
    with pytest.raises(CiderError, match="spatial matching needs GPS"):
        colmap_steps.match_features(tmp_path / "database.db", {"matcher": "spatial"}, num_threads=1)


class FakeModel:
    def __init__(self, n, p):
        self.n, self.p = n, p

    def num_reg_images(self):
        return self.n

    def num_points3D(self):
        return self.p

    def compute_mean_reprojection_error(self):
        return 0.5


def test_the_largest_model_is_kept_and_the_others_reported():
    best, stats, others = colmap_steps.pick_largest({0: FakeModel(3, 900), 1: FakeModel(7, 100),
                                                     2: FakeModel(7, 50)})
    assert best == 1 and stats["registered"] == 7 and stats["points"] == 100
    assert [(m["index"], m["registered"]) for m in others] == [(0, 3), (2, 7)]


def test_a_pycolmap_failure_is_one_line_naming_the_step():
    with pytest.raises(CiderError, match=r"^photos: feature extraction failed \(bad image\)$"):
        with colmap_steps.reported_as("photos: feature extraction"):
            raise RuntimeError("Check failed\n  at somewhere.cc:12\nbad image")
    with pytest.raises(CiderError, match="^ours$"):  # cider's own errors pass as they are
        with colmap_steps.reported_as("photos: matching"):
            raise CiderError("ours")
