"""cider mesh: analytic surfaces sampled into a fused.ply, meshed and measured against the closed form."""
import json
import shutil

import numpy as np
import open3d as o3d
import pytest

from conftest import EXAMPLE, one_line_error, run

from cider_pipeline import mesh
from cider_pipeline.io.gltf import srgb_to_linear
from cider_pipeline.io.ply import write_ply

CENTRE = np.array([0.3, -0.2, 1.5])
RADIUS = 2.0
CAP = 0.8      # the sampled sphere has no points where (z - cz) / r > CAP: a hole at the top
RED, BLUE = (200, 30, 30), (30, 30, 200)
DEPTH = 6      # small Poisson grids keep the tests fast


def sphere_cloud(n=3000, seed=0):
    """Points of the sphere (CENTRE, RADIUS) without its top cap, outward normals, the upper half
    red and the lower blue."""
    d = np.random.default_rng(seed).normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] < CAP]
    colors = np.where(d[:, 2:3] > 0, RED, BLUE).astype(np.uint8)
    return CENTRE + RADIUS * d, colors, d


def box_cloud(n=3000, seed=0):
    """Points on the faces of the cube [-1, 1]^3 with outward face normals, grey."""
    rng = np.random.default_rng(seed)
    face, uv = rng.integers(0, 6, n), rng.uniform(-1, 1, (n, 2))
    axis, side = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    points, normals = np.zeros((n, 3)), np.zeros((n, 3))
    for a in range(3):
        k, (u, v) = axis == a, [b for b in range(3) if b != a]
        points[k, a], points[k, u], points[k, v] = side[k], uv[k, 0], uv[k, 1]
        normals[k, a] = side[k]
    return points, np.full((n, 3), 128, np.uint8), normals


def workspace(tmp_path, cloud):
    tmp_path.mkdir(parents=True, exist_ok=True)
    write_ply(tmp_path / "fused.ply", *cloud)
    return tmp_path


def read_mesh(path):
    m = o3d.io.read_triangle_mesh(str(path))
    return np.asarray(m.vertices), np.round(np.asarray(m.vertex_colors) * 255).astype(int), np.asarray(m.triangles)


@pytest.fixture(scope="module")
def sphere_mesh(tmp_path_factory):
    root = workspace(tmp_path_factory.mktemp("sphere"), sphere_cloud())
    summary = mesh.main(root, depth=DEPTH, progress=False)
    return root, summary, read_mesh(root / "mesh.ply")


def test_sphere_mesh_lies_on_the_sphere(sphere_mesh):
    _, summary, (vertices, _, triangles) = sphere_mesh
    assert summary["num_vertices"] == len(vertices) > 1000 and summary["num_triangles"] == len(triangles)
    err = np.abs(np.linalg.norm(vertices - CENTRE, axis=1) - RADIUS) / RADIUS
    assert np.percentile(err, 95) < 0.005 and err.max() < 0.025, (np.percentile(err, 95), err.max())


def test_sphere_hole_stays_open(sphere_mesh):
    root, _, (vertices, _, _) = sphere_mesh
    height = (vertices[:, 2] - CENTRE[2]) / RADIUS
    assert height.max() < 0.9, height.max()          # nothing over the cap (the rim is at 0.8)
    # while Poisson itself closes it: the trimming is what keeps it open
    points, _, normals = sphere_cloud()
    raw, _ = mesh.poisson(points, normals, DEPTH)
    assert ((np.asarray(raw.vertices)[:, 2] - CENTRE[2]) / RADIUS > 0.95).sum() > 10


def test_sphere_colours_are_carried(sphere_mesh):
    _, _, (vertices, colors, _) = sphere_mesh
    height = (vertices[:, 2] - CENTRE[2]) / RADIUS
    assert (colors[height > 0.05] == RED).all() and (colors[height < -0.05] == BLUE).all()


def test_box_mesh_lies_on_the_box(tmp_path):
    root = workspace(tmp_path, box_cloud())
    mesh.main(root, depth=DEPTH, progress=False)
    vertices, colors, _ = read_mesh(root / "mesh.ply")
    q = np.abs(vertices) - 1
    err = np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0))
    # Poisson rounds the edges and corners by about a grid cell (1/32 of the box at depth 6)
    assert np.percentile(err, 95) < 0.02 and err.max() < 0.05, (np.percentile(err, 95), err.max())
    assert (colors == 128).all()


def test_decimation_to_a_triangle_budget(tmp_path):
    root = workspace(tmp_path, box_cloud())
    summary = mesh.main(root, depth=DEPTH, max_triangles=1000, format="obj", progress=False)
    vertices, _, triangles = read_mesh(root / "mesh.obj")
    assert summary["num_triangles"] == len(triangles) <= 1000 and len(triangles) > 500
    assert np.abs(vertices).max() < 1.1
    assert "# object name: mesh\n" in (root / "mesh.obj").read_text()  # not the temporary file's name


def test_glb_is_read_back_with_linear_colours(tmp_path):
    root = workspace(tmp_path, box_cloud())
    summary = mesh.main(root, depth=DEPTH, format="glb", progress=False)
    m = o3d.io.read_triangle_mesh(str(root / "mesh.glb"))  # assimp's glTF reader
    assert len(m.triangles) == summary["num_triangles"] and len(m.vertices) == summary["num_vertices"]
    assert np.abs(np.asarray(m.vertices)).max() < 1.1
    assert np.allclose(np.asarray(m.vertex_colors), srgb_to_linear(128 / 255), atol=1e-6)


def test_cli_mesh_resumes_and_overwrite_redoes_it(tmp_path):
    root = workspace(tmp_path, sphere_cloud(1500))
    (root / ".mesh.abcd1234.tmp.ply").write_bytes(b"ply")  # what a killed run left
    code, out = run("mesh", root, "--depth", DEPTH)
    assert code == 0 and "written to" in out and "up to date" not in out, out
    assert not (root / ".mesh.abcd1234.tmp.ply").exists()
    first, mtime = (root / "mesh.ply").read_bytes(), (root / "mesh.ply").stat().st_mtime_ns
    record = (root / "records" / "mesh.json").read_text()
    run_ = json.loads(record)["run"]  # the run's time and peak memory (stage.Meter)
    assert run_["time_s"] > 0 and run_["peak_rss_mib"] >= run_["start_rss_mib"] > 0
    code, out = run("mesh", root, "--depth", DEPTH)
    assert code == 0 and "up to date" in out, out
    assert (root / "mesh.ply").stat().st_mtime_ns == mtime
    assert (root / "records" / "mesh.json").read_text() == record  # the figures of the run that made it
    code, out = run("mesh", root, "--depth", DEPTH, "--overwrite")
    assert code == 0 and "up to date" not in out, out
    assert (root / "mesh.ply").stat().st_mtime_ns != mtime
    assert (root / "mesh.ply").read_bytes() == first  # single-threaded Poisson: the same bytes
    # a changed setting redoes it too
    code, out = run("mesh", root, "--depth", DEPTH, "--trim", 0)
    assert code == 0 and "up to date" not in out, out


def test_auto_depth_makes_cells_about_the_point_spacing():
    # a 101 x 101 grid of spacing 0.01: extent 1, Poisson's cube 1.1, 110 spacings across it
    g = np.linspace(0, 1, 101)
    plane = np.column_stack([np.repeat(g, 101), np.tile(g, 101), np.zeros(101 * 101)])
    assert mesh.median_spacing(plane) == pytest.approx(0.01)
    # round(log2(110 / cell)): 110 -> 6.78 -> 7; 220 -> 7.78 -> 8; 55 -> 5.78 -> 6
    assert [mesh.auto_depth(plane, cell) for cell in (1.0, 0.5, 2.0)] == [7, 8, 6]
    assert mesh.auto_depth(plane * 1000, 1.0) == 7  # whatever the unit
    assert mesh.auto_depth(plane, 100.0) == mesh.AUTO_DEPTHS[0] and mesh.auto_depth(plane, 1e-3) == mesh.AUTO_DEPTHS[1]


def test_auto_depth_is_recorded_and_a_given_depth_wins(tmp_path):
    root = workspace(tmp_path / "auto", sphere_cloud(1500))
    points = mesh.read_cloud(root / "fused.ply")[0]
    s = mesh.main(root, progress=False)
    assert s["settings"]["depth"] == "auto" and s["poisson_depth"] == mesh.auto_depth(points, 1.0)
    assert mesh.main(workspace(tmp_path / "given", sphere_cloud(1500)), depth=5, progress=False)["poisson_depth"] == 5


@pytest.mark.parametrize("case, message", [
    ("missing", "run 'cider fuse' first"),
    ("tiny", "too few to mesh"),
    ("no normals", "no normals"),
    ("not a ply", "not a PLY file"),
])
def test_cli_mesh_bad_cloud_is_one_line_error(tmp_path, case, message):
    points, colors, normals = sphere_cloud(1500)
    if case == "tiny":
        write_ply(tmp_path / "fused.ply", points[:50], colors[:50], normals[:50])
    elif case == "no normals":
        write_ply(tmp_path / "fused.ply", points, colors)
    elif case == "not a ply":
        (tmp_path / "fused.ply").write_bytes(b"\x00garbage" * 100)
    code, out = run("mesh", tmp_path)
    assert code == 1 and message in one_line_error(out), out
    assert sorted(p.name for p in tmp_path.iterdir()) == ([] if case == "missing" else ["fused.ply"])


@pytest.mark.slow
def test_reconstruct_mesh_on_six_photos(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(6, 12):
        shutil.copy(EXAMPLE / f"templeSR{i:04d}.png", photos)
    out = tmp_path / "out"
    code, output = run("reconstruct", photos, out, "--sfm-preset", "fast", "--depth-preset", "fast",
                       "--max-size", 320, "--num-depths", 64, "--mesh", "--mesh-preset", "fast")
    assert code == 0 and "mesh: " in output and "mesh " in output.split("summary:")[1], output
    vertices, _, triangles = read_mesh(out / "mesh.ply")
    points, _, _ = mesh.read_cloud(out / "fused.ply")
    assert len(triangles) > 100
    # the trimmed surface keeps to the cloud: no vertex beyond the distance cut
    gap = mesh.confs["fast"]["max_gap"] * mesh.median_spacing(points)
    assert mesh.nearest(points, vertices)[1].max() <= 1.001 * gap  # (float32 in the PLY)
