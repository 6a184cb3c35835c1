"""The workspace writer every way into a workspace ends with (cider_pipeline/sfm/workspace_writer.py):
rejected views, errors that leave nothing half-written, and the swap of staged outputs."""
import numpy as np
import pytest

from conftest import noise_image, ring_scene
from cider_pipeline import workspace
from cider_pipeline.io import colmap as colmap_io
from cider_pipeline.io import mvsnet
from cider_pipeline.sfm.workspace_writer import replace_outputs, write_workspace_from_cameras
from cider_pipeline.utils import CiderError


def test_views_with_too_few_points_or_no_partner_are_rejected(tmp_path):
    cams, points, vis = ring_scene()
    vis[2] = vis[2][:5]                        # 5 points: no depth range
    lonely = len(points)
    points = np.vstack([points, np.random.default_rng(1).uniform(-0.3, 0.3, (20, 3))])
    vis[5] = np.arange(lonely, lonely + 20)    # 20 points nobody else sees
    paths = []
    for i, c in enumerate(cams):
        paths.append(tmp_path / "src" / c.name)
        noise_image(paths[-1], c.width, c.height, seed=i)
    ws = write_workspace_from_cameras(tmp_path / "ws", paths, cams, points, vis, min_points_per_view=10)
    assert ws["accepted"] == [0, 1, 3, 4]
    reasons = {r["index"]: r["reason"] for r in ws["rejected"]}
    assert "5 sparse point(s)" in reasons[2] and "shares no sparse points" in reasons[5]
    out = tmp_path / "ws"
    assert sorted(p.name for p in (out / "cams").iterdir()) == [mvsnet.cam_filename(i) for i in (0, 1, 3, 4)]
    pairs = mvsnet.read_pair(out / "pair.txt")
    assert pairs[2] == [] and pairs[5] == []
    for i in (0, 1, 3, 4):
        assert pairs[i] and all(s in (0, 1, 3, 4) for s, _ in pairs[i])
    # rejected views stay in the COLMAP model and the name list; load_views skips them
    assert (out / "image_names.txt").read_text().split() == [c.name for c in cams]
    assert colmap_io.read_model(out / "sparse").names == [c.name for c in cams]
    assert [v.index for v in workspace.load_views(out)] == [0, 1, 3, 4]
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no staging left behind


def test_no_usable_view_is_an_error(tmp_path):
    cams, points, vis = ring_scene(n=3)
    paths = []
    for i, c in enumerate(cams):
        paths.append(tmp_path / c.name)
        noise_image(paths[-1], c.width, c.height, seed=i)
    with pytest.raises(CiderError, match="no view has a depth range"):
        write_workspace_from_cameras(tmp_path / "ws", paths, cams, np.zeros((0, 3)), [[], [], []])
    assert not (tmp_path / "ws" / "images").exists()


def test_image_size_must_match_camera(tmp_path):
    cams, points, vis = ring_scene(n=3)
    paths = []
    for i, c in enumerate(cams):
        paths.append(tmp_path / c.name)
        noise_image(paths[-1], c.width, c.height if i != 1 else c.height + 2, seed=i)
    with pytest.raises(CiderError, match=r"img01.png: image is 320x242.*camera is 320x240"):
        write_workspace_from_cameras(tmp_path / "ws", paths, cams, points, vis)
    assert not (tmp_path / "ws" / "cams").exists()


def test_replace_outputs_swaps_each_entry_and_removes_those_not_staged(tmp_path):
    dest, staging = tmp_path / "ws", tmp_path / "staging"
    (dest / "cams").mkdir(parents=True)
    (dest / "cams" / "old.txt").write_text("old")
    (dest / "pair.txt").write_text("old pair")
    (dest / "kept.txt").write_text("not an entry")
    (staging / "cams").mkdir(parents=True)
    (staging / "cams" / "new.txt").write_text("new")
    replace_outputs(staging, dest, ["cams", "pair.txt"])
    assert [p.name for p in (dest / "cams").iterdir()] == ["new.txt"]
    assert not (dest / "pair.txt").exists()  # not staged: removed
    assert (dest / "kept.txt").read_text() == "not an entry"
    assert sorted(p.name for p in dest.iterdir()) == ["cams", "kept.txt"]  # no .old-* left
