"""The SfM stage: input checks, the shared workspace writer, COLMAP import, resume, a real run."""
import logging
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from cider_pipeline import sfm, workspace
from cider_pipeline.geometry import Camera, look_at
from cider_pipeline.io import colmap as colmap_io
from cider_pipeline.io import mvsnet
from cider_pipeline.io.images import write_image
from cider_pipeline.utils import CiderError

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
TEMPLE = DATA / "templeSparseRing"


def noise_image(path, w=64, h=48, seed=0):
    rng = np.random.default_rng(seed)
    write_image(path, rng.integers(0, 255, (h, w, 3), dtype=np.uint8))


def ring_scene(n=6, num_points=120, seed=0, size=(320, 240)):
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / (2 * n)  # half a ring: neighbours about 15 degrees apart
        R, t = look_at([3 * np.cos(a), 3 * np.sin(a), 0.5], [0, 0, 0])
        K = np.array([[300.0, 0, size[0] / 2], [0, 300.0, size[1] / 2], [0, 0, 1]])
        cams.append(Camera(K, R, t, size[0], size[1], name=f"img{i:02d}.png"))
    points = rng.uniform(-0.4, 0.4, (num_points, 3))
    vis = []
    for c in cams:
        uv, z = c.project(points)
        ok = (z > 0) & (uv[:, 0] > 0) & (uv[:, 0] < c.width) & (uv[:, 1] > 0) & (uv[:, 1] < c.height)
        vis.append(np.flatnonzero(ok))
    return cams, points, vis


def write_pinhole_model(folder, image_dir, cams, points, vis):
    image_dir.mkdir(parents=True, exist_ok=True)
    for i, c in enumerate(cams):
        noise_image(image_dir / c.name, c.width, c.height, seed=i)
    colmap_io.write_model(folder, cams, points, vis, [c.name for c in cams])


# --- input checks -------------------------------------------------------------------------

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
        good, bad = sfm.list_images(d)
    assert good == ["a.png", "b.jpg", "c.png"]
    assert [b["name"] for b in bad] == ["broken.jpg", "empty.png"]
    assert "broken.jpg" in caplog.text and "empty.png" in caplog.text


def test_presets_and_bad_options(tmp_path):
    assert set(sfm.confs) >= {"fast", "default", "high"}
    sizes = [sfm.confs[k]["features"]["max_image_size"] for k in ("fast", "default", "high")]
    assert sizes == sorted(sizes) and len(set(sizes)) == 3
    cfg = sfm.resolve_conf("fast", matcher="sequential", max_image_size=640)
    assert cfg["matching"]["matcher"] == "sequential" and cfg["features"]["max_image_size"] == 640
    assert sfm.confs["fast"]["matching"]["matcher"] == "exhaustive"  # presets are not modified
    with pytest.raises(CiderError, match="unknown sfm preset 'ultra'"):
        sfm.resolve_conf("ultra")
    with pytest.raises(CiderError, match="unknown matcher 'vocab'"):
        sfm.resolve_conf("default", matcher="vocab")
    d = tmp_path / "photos"
    d.mkdir()
    with pytest.raises(CiderError, match="unknown mapper"):
        sfm.main(d, tmp_path / "out", mapper="hierarchical")
    with pytest.raises(CiderError, match="unknown camera model 'PINHOLEX'"):
        sfm.main(d, tmp_path / "out", camera_model="PINHOLEX")


def test_spatial_matching_needs_gps(tmp_path):
    db = pycolmap.Database.open(str(tmp_path / "database.db"))
    db.close()
    with pytest.raises(CiderError, match="spatial matching needs GPS"):
        sfm._match(tmp_path / "database.db", {"matcher": "spatial"}, num_threads=1)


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
    best, stats, others = sfm.pick_largest({0: FakeModel(3, 900), 1: FakeModel(7, 100), 2: FakeModel(7, 50)})
    assert best == 1 and stats["registered"] == 7 and stats["points"] == 100
    assert [(m["index"], m["registered"]) for m in others] == [(0, 3), (2, 7)]


def test_photos_inside_the_workspace_images_folder_are_refused(tmp_path):
    (tmp_path / "ws" / "images").mkdir(parents=True)
    with pytest.raises(CiderError, match="workspace's own images"):
        sfm.main(tmp_path / "ws" / "images", tmp_path / "ws")


# --- the shared writer -----------------------------------------------------------------------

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
    ws = sfm.write_workspace_from_cameras(tmp_path / "ws", paths, cams, points, vis, min_points_per_view=10)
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
        sfm.write_workspace_from_cameras(tmp_path / "ws", paths, cams, np.zeros((0, 3)), [[], [], []])
    assert not (tmp_path / "ws" / "images").exists()


def test_image_size_must_match_camera(tmp_path):
    cams, points, vis = ring_scene(n=3)
    paths = []
    for i, c in enumerate(cams):
        paths.append(tmp_path / c.name)
        noise_image(paths[-1], c.width, c.height if i != 1 else c.height + 2, seed=i)
    with pytest.raises(CiderError, match=r"img01.png: image is 320x242.*camera is 320x240"):
        sfm.write_workspace_from_cameras(tmp_path / "ws", paths, cams, points, vis)
    assert not (tmp_path / "ws" / "cams").exists()


# --- import of a COLMAP model, resume, overwrite ------------------------------------------------

def test_from_colmap_pinhole_resume_and_rerun(tmp_path):
    cams, points, vis = ring_scene()
    write_pinhole_model(tmp_path / "model", tmp_path / "photos", cams, points, vis)
    out = tmp_path / "ws"
    s = sfm.main(tmp_path / "photos", out, from_colmap=tmp_path / "model", progress=False)
    assert s["skipped"] is False and s["registered"] == 6 and s["accepted"] == list(range(6))
    views = workspace.load_views(out)
    for v, c in zip(views, cams):
        np.testing.assert_allclose(v.camera.K, c.K, rtol=1e-9)
        np.testing.assert_allclose(v.camera.R, c.R, atol=1e-9)
        np.testing.assert_allclose(v.camera.t, c.t, atol=1e-9)
        assert v.image_path.read_bytes() == (tmp_path / "photos" / c.name).read_bytes()
    record = workspace.read_record(out, "sfm")
    assert record["settings"]["num_sources"] == 10 and "img00.png" in record["inputs"]

    again = sfm.main(tmp_path / "photos", out, from_colmap=tmp_path / "model")
    assert again["skipped"] is True and again["accepted"] == s["accepted"]
    assert sfm.main(tmp_path / "photos", out, from_colmap=tmp_path / "model", overwrite=True)["skipped"] is False
    # a changed setting or a changed input image invalidates the result
    assert sfm.main(tmp_path / "photos", out, from_colmap=tmp_path / "model", num_sources=2)["skipped"] is False
    assert all(len(p) <= 2 for p in mvsnet.read_pair(out / "pair.txt").values())
    noise_image(tmp_path / "photos" / "img03.png", 320, 240, seed=99)
    assert sfm.main(tmp_path / "photos", out, from_colmap=tmp_path / "model", num_sources=2)["skipped"] is False
    # missing outputs invalidate it too
    (out / "cams" / mvsnet.cam_filename(4)).unlink()
    assert sfm.main(tmp_path / "photos", out, from_colmap=tmp_path / "model", num_sources=2)["skipped"] is False
    assert (out / "cams" / mvsnet.cam_filename(4)).exists()


def test_failed_rerun_keeps_the_previous_workspace(tmp_path):
    cams, points, vis = ring_scene()
    write_pinhole_model(tmp_path / "model", tmp_path / "photos", cams, points, vis)
    out = tmp_path / "ws"
    sfm.main(tmp_path / "photos", out, from_colmap=tmp_path / "model")
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    # a rerun whose images do not fit their cameras fails in the writer, after reading everything
    noise_image(tmp_path / "photos" / "img02.png", 100, 100)
    with pytest.raises(CiderError, match="img02.png: image is 100x100"):
        sfm.main(tmp_path / "photos", out, from_colmap=tmp_path / "model")
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before


def test_from_colmap_errors(tmp_path):
    cams, points, vis = ring_scene()
    write_pinhole_model(tmp_path / "model", tmp_path / "photos", cams, points, vis)
    (tmp_path / "photos" / "img04.png").unlink()
    with pytest.raises(CiderError, match=r"img04.png: image of the COLMAP model is missing \(1 of 6"):
        sfm.main(tmp_path / "photos", tmp_path / "ws", from_colmap=tmp_path / "model")
    with pytest.raises(CiderError, match="not a COLMAP model"):
        sfm.main(tmp_path / "photos", tmp_path / "ws", from_colmap=tmp_path / "photos")


def test_from_colmap_with_distortion_is_undistorted(tmp_path):
    cams, points, vis = ring_scene(n=4)
    write_pinhole_model(tmp_path / "pinhole", tmp_path / "photos", cams, points, vis)
    rec = pycolmap.Reconstruction(str(tmp_path / "pinhole"))
    for cam in rec.cameras.values():  # turn the cameras into OPENCV ones with some distortion
        fx, fy, cx, cy = cam.params
        rec.cameras[cam.camera_id] = pycolmap.Camera(camera_id=cam.camera_id, model="OPENCV",
                                                     width=cam.width, height=cam.height,
                                                     params=[fx, fy, cx, cy, -0.05, 0.01, 0, 0])
    (tmp_path / "opencv").mkdir()
    rec.write(str(tmp_path / "opencv"))
    assert colmap_io.needs_undistortion(tmp_path / "opencv")
    s = sfm.main(tmp_path / "photos", tmp_path / "ws", from_colmap=tmp_path / "opencv")
    assert s["registered"] == 4
    model = colmap_io.read_model(tmp_path / "ws" / "sparse")
    views = workspace.load_views(tmp_path / "ws")
    for v, c, m in zip(views, cams, model.cameras):
        # poses are kept, intrinsics are those of the undistorted images (and agree between formats)
        np.testing.assert_allclose(v.camera.R, c.R, atol=1e-9)
        np.testing.assert_allclose(v.camera.t, c.t, atol=1e-9)
        np.testing.assert_allclose(v.camera.K, m.K, rtol=1e-9)
        assert (v.camera.width, v.camera.height) == (m.width, m.height)
    assert not any(p.name.startswith(".run-") for p in (tmp_path / "ws" / "sfm").iterdir())


# --- a real SfM run ------------------------------------------------------------------------------

def read_middlebury(path):
    lines = path.read_text().split("\n")[1:]
    out = {}
    for ln in lines:
        w = ln.split()
        if len(w) == 22:
            v = np.array(w[1:], dtype=np.float64)
            out[w[0]] = (v[9:18].reshape(3, 3), v[18:21])
    return out


@pytest.mark.slow
@pytest.mark.skipif(not TEMPLE.is_dir(), reason="../shared/data/templeSparseRing is missing")
def test_real_sfm_on_temple(tmp_path, caplog):
    # six neighbouring views of the ring (about 23 degrees apart), 640x480 (already small)
    names = [f"templeSR{i:04d}.png" for i in range(6, 12)]
    photos = tmp_path / "photos"
    photos.mkdir()
    for n in names:
        shutil.copy(TEMPLE / n, photos / n)
    (photos / "broken.png").write_bytes(b"\x89PNG truncated")
    out = tmp_path / "ws"
    with caplog.at_level(logging.WARNING, logger="cider"):
        s = sfm.main(photos, out, "fast", num_threads=2, progress=False)
    assert "broken.png" in caplog.text
    assert s["images"] == 7 and [b["name"] for b in s["images_skipped"]] == ["broken.png"]
    assert s["registered"] >= 3 and len(s["accepted"]) >= 3
    assert set(s["stage_times"]) >= {"extract", "match", "map", "undistort", "write"}

    # COLMAP reads the sparse model; it is PINHOLE and matches the image files
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    assert rec.num_reg_images() == s["registered"]
    assert {c.model.name for c in rec.cameras.values()} == {"PINHOLE"}
    assert (out / "sfm" / "database.db").is_file() and any((out / "sfm" / "models").iterdir())

    views = workspace.load_views(out)
    assert len(views) == len(s["accepted"]) == s["views"] and all(v.sources for v in views)
    assert [v.name for v in views] == [s["view_names"][i] for i in s["accepted"]]
    gt = read_middlebury(TEMPLE / "templeSR_par.txt")
    for v in views:
        assert v.camera.depth_range[0] > 0
        # relative rotations agree with the ground truth (world-to-camera convention kept)
        for w in views:
            if w.index <= v.index:
                continue
            rel = w.camera.R @ v.camera.R.T
            rel_gt = gt[w.name][0] @ gt[v.name][0].T
            err = np.degrees(np.arccos(np.clip((np.trace(rel @ rel_gt.T) - 1) / 2, -1, 1)))
            assert err < 2.0, (v.name, w.name, err)
    # the best source of each view is a ring neighbour (23 degrees away; the next is 45)
    order = {v.index: names.index(v.name) for v in views}
    for v in views:
        assert abs(order[v.sources[0][0]] - order[v.index]) == 1, (v.name, v.sources)

    again = sfm.main(photos, out, "fast", num_threads=2, progress=False)
    assert again["skipped"] is True and again["registered"] == s["registered"]


@pytest.mark.slow
@pytest.mark.skipif(not TEMPLE.is_dir(), reason="../shared/data/templeSparseRing is missing")
def test_real_sfm_global_sequential_single_camera(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(6, 12):
        shutil.copy(TEMPLE / f"templeSR{i:04d}.png", photos)
    s = sfm.main(photos, tmp_path / "ws", "fast", mapper="global", matcher="sequential",
                 single_camera=True, num_threads=2, progress=False)
    assert s["registered"] >= 3
    db = pycolmap.Database.open(str(tmp_path / "ws" / "sfm" / "database.db"))
    try:
        assert db.num_cameras() == 1
    finally:
        db.close()
    rec = pycolmap.Reconstruction(str(tmp_path / "ws" / "sparse"))
    assert rec.num_cameras() == 1  # one undistorted camera shared by all views


def test_auto_matcher_switches_large_sets_to_sequential():
    from cider_pipeline.sfm import AUTO_EXHAUSTIVE_MAX_IMAGES, auto_matcher, resolve_conf

    n = AUTO_EXHAUSTIVE_MAX_IMAGES
    assert auto_matcher(resolve_conf("default"), n, None)["matching"]["matcher"] == "exhaustive"
    assert auto_matcher(resolve_conf("default"), n + 1, None)["matching"]["matcher"] == "sequential"
    # an explicit choice is kept
    cfg = resolve_conf("default", matcher="exhaustive")
    assert auto_matcher(cfg, n + 1, "exhaustive")["matching"]["matcher"] == "exhaustive"
