"""The SfM stage (cider_pipeline/sfm/__init__.py, main): option checks, the lock, importing a
COLMAP model, resume and the record, a failed rerun, and real runs on templeSparseRing."""
import logging
import shutil

import numpy as np
import pycolmap
import pytest

from conftest import EXAMPLE, noise_image, ring_scene, write_pinhole_model
from cider_pipeline import sfm, stage, workspace
from cider_pipeline.io import colmap as colmap_io
from cider_pipeline.io import mvsnet
from cider_pipeline.lock import LOCK_NAME, workspace_lock
from cider_pipeline.utils import CiderError, settings_hash

PAR = EXAMPLE.parent / "templeSR_par.txt"  # the ground-truth cameras of examples/templeSparseRing


# --- option checks ---------------------------------------------------------------------------

def test_unknown_mapper_and_camera_model_are_errors(tmp_path):
    d = tmp_path / "photos"
    d.mkdir()
    with pytest.raises(CiderError, match="unknown mapper"):
        sfm.main(d, tmp_path / "out", mapper="hierarchical")
    with pytest.raises(CiderError, match="unknown camera model 'PINHOLEX'"):
        sfm.main(d, tmp_path / "out", camera_model="PINHOLEX")


def test_photos_inside_the_workspace_images_folder_are_refused(tmp_path):
    (tmp_path / "ws" / "images").mkdir(parents=True)
    with pytest.raises(CiderError, match="workspace's own images"):
        sfm.main(tmp_path / "ws" / "images", tmp_path / "ws")


# --- the lock ----------------------------------------------------------------------------------

def test_main_refuses_a_workspace_another_run_holds(tmp_path):
    cams, points, vis = ring_scene()
    write_pinhole_model(tmp_path / "model", tmp_path / "photos", cams, points, vis)
    out = tmp_path / "ws"
    with workspace_lock(out):  # as another run would hold it (not through stage.running)
        with pytest.raises(CiderError, match="in use by another cider run"):
            sfm.main(tmp_path / "photos", out, from_colmap=tmp_path / "model")
    assert not (out / "records").exists() and not (out / "images").exists()


def test_main_runs_inside_the_lock_its_caller_holds(tmp_path):
    cams, points, vis = ring_scene()
    write_pinhole_model(tmp_path / "model", tmp_path / "photos", cams, points, vis)
    out = tmp_path / "ws"
    with stage.running(out):  # as the CLI holds it around the stage
        s = sfm.main(tmp_path / "photos", out, from_colmap=tmp_path / "model")
        assert (out / LOCK_NAME).exists()  # still the caller's
    assert s["registered"] == 6 and not (out / LOCK_NAME).exists()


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
    assert set(record) == {"stage", "version", "settings", "settings_hash", "inputs", "summary", "outputs", "run"}
    assert record["stage"] == "sfm" and record["settings_hash"] == settings_hash(record["settings"])
    assert record["settings"] == {"mode": "colmap", "min_points_per_view": 10, "num_sources": 10}
    assert "img00.png" in record["inputs"] and "model/images.bin" in record["inputs"]
    assert record["summary"] == s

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


# --- real SfM runs on six views of examples/templeSparseRing ------------------------------------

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
def test_real_sfm_on_temple(tmp_path, caplog):
    # six neighbouring views of the ring (about 23 degrees apart), 640x480 (already small)
    names = [f"templeSR{i:04d}.png" for i in range(6, 12)]
    photos = tmp_path / "photos"
    photos.mkdir()
    for n in names:
        shutil.copy(EXAMPLE / n, photos / n)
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
    gt = read_middlebury(PAR)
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
def test_real_sfm_global_sequential_single_camera(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(6, 12):
        shutil.copy(EXAMPLE / f"templeSR{i:04d}.png", photos)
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
