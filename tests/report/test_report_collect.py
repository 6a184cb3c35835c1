"""What the report reads from a workspace equals what the workspace's records and files say."""
import json
import shutil

import numpy as np
import open3d as o3d
import pytest

from cider_pipeline import workspace
from cider_pipeline.io.colmap import read_model
from cider_pipeline.io.pfm import read_pfm
from cider_pipeline.io.ply import read_ply
from cider_pipeline.io.ply import write_ply
from cider_pipeline.report.collect import CONFIDENT, PAIR_SOURCES, collect, read_mesh, read_own_ply
from cider_pipeline.utils import CiderError
from cider_pipeline.views import select_sources

from conftest import noise_workspace, one_line_error, ring_cameras, run

DEPTH_ARGS = ["--method", "planesweep", "--max-size", 64, "--num-depths", 8]
FUSE_ARGS = ["--min-confidence", 0.0, "--min-views", 2]  # noise images: keep some points


@pytest.fixture(scope="module")
def workspaces(tmp_path_factory):
    """(the tiny workspace after sfm only, a copy of it after depth and fuse)."""
    base = tmp_path_factory.mktemp("collect")
    sfm_only = noise_workspace(base / "sfm", ring_cameras(), base / "photos")
    fused = base / "fused"
    shutil.copytree(sfm_only, fused)
    assert run("depth", fused, *DEPTH_ARGS)[0] == 0
    assert run("fuse", fused, *FUSE_ARGS)[0] == 0
    return sfm_only, fused


def test_views_and_sfm_facts_come_from_the_cameras_and_the_sparse_model(workspaces):
    sfm_only, _ = workspaces
    f = collect(sfm_only)
    assert [v.name for v in f.views] == workspace.list_view_names(sfm_only)
    model = read_model(sfm_only / "sparse")
    tracks = np.bincount(np.concatenate(model.visibility), minlength=len(model.points))
    assert f.sfm["registered"] == model.names and f.sfm["points"] == len(model.points)
    assert f.sfm["track_length_mean"] == pytest.approx(tracks.mean())
    assert sum(f.sfm["track_lengths"].values()) == np.count_nonzero(tracks)
    assert len(f.sparse_points) == len(model.points)


def test_stages_that_have_not_run_are_none(workspaces):
    f = collect(workspaces[0])
    assert f.depth is None and f.fusion is None and f.cloud is None and f.mesh is None
    assert f.inputs is None  # no sfm record: the fixture's workspace is written without `cider sfm`
    assert all(v.depth_png is None and v.confident is None and v.fused is None for v in f.views)
    # without depth, a view's sources are pair.txt's best
    views = {v.index: v for v in workspace.load_views(workspaces[0])}
    for v in f.views:
        assert v.sources == [views[s].name for s, _ in views[v.index].sources[:PAIR_SOURCES]]


def test_depth_and_fusion_facts_equal_the_records(workspaces):
    _, root = workspaces
    f = collect(root)
    depth_rec, fuse_rec = workspace.read_record(root, "depth"), workspace.read_record(root, "fuse")
    assert f.depth["done"] == sorted(int(i) for i in depth_rec["views"]) and f.depth["missing"] == []
    assert f.fusion["points"] == fuse_rec["summary"]["num_points"] > 0
    assert f.fusion["views_histogram"] == {int(k): n for k, n in fuse_rec["summary"]["views_histogram"].items()}
    assert len(f.cloud[0]) == f.fusion["points"]
    views = {v.index: v for v in workspace.load_views(root)}
    s = depth_rec["settings"]
    for v in f.views:
        p = workspace.depth_paths(root, v.index)
        conf = read_pfm(p["conf"])
        assert v.confident == pytest.approx(np.mean(conf >= CONFIDENT))
        assert v.depth_size == (conf.shape[1], conf.shape[0])
        assert v.depth_png == p["depth_png"] and v.conf_png == p["conf_png"]
        assert v.fused == fuse_rec["per_view"][v.name]
        used = select_sources(views[v.index].sources, s["num_views"] - 1, s["min_source_score"])
        assert v.sources == [views[i].name for i in used]
    stages = {st.name: st for st in f.stages}
    assert list(stages) == ["depth", "fuse"]
    for name, rec in (("depth", depth_rec), ("fuse", fuse_rec)):  # the run's time and peak (stage.Meter)
        assert stages[name].seconds == rec["run"]["time_s"] > 0
        assert stages[name].peak_mib == rec["run"]["peak_rss_mib"] >= stages[name].start_mib > 0
    assert stages["depth"].settings == s


def test_a_record_without_a_run_shows_no_time_or_memory(workspaces, tmp_path):
    root = tmp_path / "ws"
    shutil.copytree(workspaces[1], root)
    record = workspace.read_record(root, "depth")
    del record["run"]  # a record of an older cider
    workspace.write_record(root, "depth", record)
    depth = {st.name: st for st in collect(root).stages}["depth"]
    assert depth.seconds is None and depth.peak_mib is None and depth.start_mib is None


def test_the_sfm_record_gives_inputs_and_warnings(workspaces, tmp_path):
    root = tmp_path / "ws"
    shutil.copytree(workspaces[0], root)
    names = workspace.list_view_names(root)
    summary = {"images": 9, "image_dir": "/photos", "view_names": names,
               "images_skipped": [{"name": "cut.jpg", "reason": "not a readable image"}],
               "unregistered": ["blur.jpg", "far.jpg"],
               "rejected": [{"index": 7, "name": "x.jpg", "reason": "few points"}],
               "model": {"mean_reprojection_error": 0.42}, "other_models": [],
               "stage_times": {"extract": 1.5, "match": 0.5, "total": 2.5}}
    (root / "records").mkdir(exist_ok=True)
    (root / "records" / "sfm.json").write_text(json.dumps({"stage": "sfm", "settings": {"mapper": "incremental"},
                                                           "summary": summary}))
    f = collect(root)
    assert f.inputs["found"] == 9 and f.inputs["used"] == 8
    assert f.inputs["skipped"] == summary["images_skipped"]
    assert f.sfm["unregistered"] == ["blur.jpg", "far.jpg"] and f.sfm["mean_reprojection_error"] == 0.42
    assert f.warnings == ["photo cut.jpg skipped: not a readable image", "photo blur.jpg not registered by SfM",
                          "photo far.jpg not registered by SfM", "view 7 (x.jpg) rejected: few points"]
    sfm = f.stages[0]
    assert (sfm.name, sfm.seconds, sfm.times, sfm.settings) == ("sfm", 2.5, {"extract": 1.5, "match": 0.5},
                                                                 {"mapper": "incremental"})


def test_a_folder_that_is_not_a_workspace_is_a_one_line_error(tmp_path):
    with pytest.raises(CiderError, match="not a workspace"):
        collect(tmp_path)
    code, out = run("report", tmp_path)
    assert code == 1 and "not a workspace" in one_line_error(out)
    code, out = run("report", tmp_path / "missing")
    assert code == 1 and "does not exist" in one_line_error(out)
    assert not (tmp_path / "missing").exists() and not (tmp_path / "report.html").exists()


def test_clouds_are_read_in_cider_s_layout_and_a_mesh_through_open3d(workspaces, tmp_path):
    _, root = workspaces
    points, colors = read_own_ply(root / "fused.ply")
    expected = read_ply(root / "fused.ply")
    assert np.array_equal(points, expected[0]) and np.array_equal(colors, expected[1])
    ws = tmp_path / "ws"
    shutil.copytree(root, ws)
    (ws / "mesh.ply").write_text(  # an ASCII mesh: two triangles
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nelement face 2\n"
        "property list uchar int vertex_indices\nend_header\n"
        "0 0 0 255 0 0\n1 0 0 0 255 0\n0 1 0 0 0 255\n1 1 0 9 9 9\n3 0 1 2\n3 1 3 2\n")
    assert read_own_ply(ws / "mesh.ply") is None
    mesh = collect(ws).mesh
    assert np.allclose(mesh[0], [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    assert mesh[1].tolist() == [[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9]]


def test_read_mesh_reads_what_open3d_writes_and_refuses_other_faces(tmp_path):
    box = o3d.geometry.TriangleMesh.create_box(1.0, 2.0, 3.0)
    box.vertex_colors = o3d.utility.Vector3dVector(np.linspace(0, 1, 24).reshape(8, 3))
    o3d.io.write_triangle_mesh(str(tmp_path / "m.ply"), box, write_ascii=False, write_vertex_normals=True,
                               write_vertex_colors=True)
    vertices, colors, triangles = read_mesh(tmp_path / "m.ply")
    again = o3d.io.read_triangle_mesh(str(tmp_path / "m.ply"))
    assert np.array_equal(vertices, np.asarray(again.vertices)) and np.array_equal(triangles, np.asarray(again.triangles))
    assert np.array_equal(colors, np.round(np.asarray(again.vertex_colors) * 255).astype(np.uint8))
    quads = ("ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
             "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n").encode()
    quads += np.zeros(12, "<f4").tobytes() + bytes([4]) + np.arange(4, dtype="<i4").tobytes()
    (tmp_path / "q.ply").write_bytes(quads)
    assert read_mesh(tmp_path / "q.ply") is None  # a quad: not triangles
    write_ply(tmp_path / "cloud.ply", np.zeros((3, 3)), np.zeros((3, 3), np.uint8))
    assert read_mesh(tmp_path / "cloud.ply") is None  # no faces
