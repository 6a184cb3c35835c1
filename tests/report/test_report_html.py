"""OUT/report.html: written by `cider reconstruct` and `cider report`, self-contained, its
content equal to the records', small enough, and drawn by a real browser."""
import base64
import html
import re
import shutil
import subprocess

import cv2
import numpy as np
import open3d as o3d
import pytest

from cider_pipeline import workspace
from cider_pipeline.geometry import Camera
from cider_pipeline.io.images import write_image
from cider_pipeline.io.ply import write_ply
from cider_pipeline.report import main as write_report
from cider_pipeline.report.collect import Facts, ViewFacts
from cider_pipeline.report.html import page

from conftest import noise_workspace, ring_cameras, run

IMAGE = re.compile(r'src="data:image/jpeg;base64,([A-Za-z0-9+/=]+)"')
BROWSERS = ("chromium", "chromium-browser", "google-chrome")


@pytest.fixture(scope="module")
def reconstructed(tmp_path_factory):
    """`cider reconstruct` (SfM imported from the tiny workspace's model, plane-sweep depth,
    fusion): (workspace, the command's output)."""
    base = tmp_path_factory.mktemp("reconstruct")
    model = noise_workspace(base / "model", ring_cameras(), base / "photos") / "sparse"
    out = base / "out"
    code, text = run("reconstruct", base / "photos", out, "--from-colmap", model, "--method", "planesweep",
                     "--max-size", 64, "--num-depths", 8, "--min-confidence", 0.0, "--min-views", 2)
    assert code == 0, text
    return out, text


def images_of(page):
    """The embedded JPEGs of a page, decoded."""
    return [cv2.imdecode(np.frombuffer(base64.b64decode(b), np.uint8), cv2.IMREAD_COLOR) for b in IMAGE.findall(page)]


def test_reconstruct_writes_the_report(reconstructed):
    out, text = reconstructed
    assert (out / "report.html").is_file()
    summary = [ln for ln in text.splitlines() if ln.startswith("summary:")]
    assert f"report: {out / 'report.html'}" in text and len(summary) == 1 and "report " in summary[0]  # its time


def test_the_report_shows_the_records(reconstructed):
    out, _ = reconstructed
    page = (out / "report.html").read_text()
    text = html.unescape(re.sub(r"<[^>]+>", " ", page))
    sfm = workspace.read_record(out, "sfm")["summary"]
    fuse = workspace.read_record(out, "fuse")["summary"]
    names = workspace.list_view_names(out)
    for h in ("Warnings", "Inputs", "Structure from motion", f"Views ({len(names)})", "Fusion", "Stages"):
        assert f"<h2>{h}</h2>" in page
    assert f"{sfm['images']} photos found" in text and f"{sfm['images']} used, 0 skipped" in text
    assert f"{sfm['registered']} images registered, 0 not registered; {sfm['num_points']:,} points" in text
    assert f"{fuse['num_points']:,} points from {fuse['num_views']} views" in text
    for k, n in fuse["views_histogram"].items():
        assert re.search(rf'<td class="n">{k}</td><td class="n">{n:,}</td>', page)
    rows = re.findall(r"<tr><td>(\d+)<br>([^<]*)</td>", page)
    assert [(int(i), html.unescape(n)) for i, n in rows] == list(enumerate(names))
    for stage in ("sfm", "depth", "fuse"):
        assert f"<td>{stage}</td>" in page


def test_every_stage_records_its_time_and_peak_memory_and_the_report_shows_them(reconstructed):
    out, _ = reconstructed
    page = (out / "report.html").read_text()
    for stage in ("sfm", "depth", "fuse", "report"):  # each its own run, in one process
        run_ = workspace.read_record(out, stage)["run"]
        assert run_["time_s"] > 0 and run_["peak_rss_mib"] >= run_["start_rss_mib"] > 0, stage
        if stage != "report":  # (the page shows its own run up to its writing, before its record)
            assert (f'<td>{stage}</td><td class="n">{run_["time_s"]:.1f} s</td>'
                    f'<td class="n">{run_["peak_rss_mib"]:,.0f} MiB') in page, stage
    assert re.search(r'<td>report</td><td class="n">[\d.]+ s</td><td class="n">[\d,]+ MiB', page)


def test_the_report_is_self_contained_and_its_images_decode(reconstructed):
    out, _ = reconstructed
    page = (out / "report.html").read_text()
    assert "http://" not in page and "https://" not in page and "<script" not in page
    assert re.findall(r'src="([^"]{0,30})', page) and all(
        s.startswith("data:image/jpeg;base64,") for s in re.findall(r'src="([^"]{0,30})', page))
    images = images_of(page)
    views = len(workspace.list_view_names(out))
    # per view: photo, depth, confidence; the top view; three renders of the cloud
    assert len(images) == 3 * views + 1 + 3
    assert all(im is not None and max(im.shape[:2]) <= 480 for im in images)


def test_a_workspace_after_sfm_only_says_what_has_not_run(tmp_path):
    ws = noise_workspace(tmp_path / "ws", ring_cameras(), tmp_path / "photos")
    s = write_report(ws, progress=False)
    page = (ws / "report.html").read_text()
    assert s["output"] == str(ws / "report.html") and s["bytes"] == len(page.encode()) and s["views"] == 6
    assert "Depth has not run" in page and "Fusion has not run" in page
    assert len(images_of(page)) == 6 + 1  # the photos and the top view
    other = tmp_path / "elsewhere" / "r.html"
    write_report(ws, output=other, progress=False)
    assert other.is_file()


def test_the_report_of_50_views_stays_under_10_mb(tmp_path):
    """Worst case for JPEG: noise photos (320x240) and noise depth and confidence previews at
    400x300, a cloud of 200k random points."""
    cams = ring_cameras(50, width=320, height=240, f=300.0)
    ws = noise_workspace(tmp_path / "ws", cams, tmp_path / "photos")
    rng = np.random.default_rng(1)
    for i in range(50):
        p = workspace.depth_paths(ws, i)
        for key in ("depth_png", "conf_png"):
            write_image(p[key], rng.integers(0, 255, (300, 400, 3), dtype=np.uint8))
    write_ply(ws / "fused.ply", rng.normal(size=(200_000, 3)), rng.integers(0, 255, (200_000, 3), dtype=np.uint8))
    (ws / "records").mkdir(exist_ok=True)
    (ws / "records" / "fuse.json").write_text('{"summary": {"num_points": 200000, "views_histogram": {"3": 200000}}}')
    s = write_report(ws, progress=False)
    page = (ws / "report.html").read_text()
    assert len(images_of(page)) == 3 * 50 + 1 + 3
    assert s["bytes"] < 10e6, s


def test_a_headless_browser_draws_the_report(reconstructed, tmp_path):
    browser = next((shutil.which(b) for b in BROWSERS if shutil.which(b)), None)
    if browser is None:
        pytest.skip("no headless browser installed (apt-get install chromium)")
    out, _ = reconstructed
    shot = tmp_path / "report.png"
    subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                    "--window-size=1200,1600", f"--screenshot={shot}", (out / "report.html").as_uri()],
                   capture_output=True, timeout=180, check=True, cwd=tmp_path)
    image = cv2.imread(str(shot), cv2.IMREAD_COLOR)
    assert image is not None and image.shape[:2] == (1600, 1200)
    colours = np.unique(image.reshape(-1, 3), axis=0)
    assert len(colours) > 5000  # text alone has a few hundred: the embedded noise photos are drawn
    assert (image < 100).all(axis=2).mean() > 0.001  # and text


def test_a_killed_report_write_leaves_nothing_the_next_run_keeps(tmp_path):
    ws = noise_workspace(tmp_path / "ws", ring_cameras(), tmp_path / "photos")
    leftover = ws / ".report.abcd1234.tmp.html"  # what utils.atomic_path leaves when killed
    leftover.write_text("<html>half")
    write_report(ws, progress=False)
    assert not leftover.exists() and (ws / "report.html").read_text().endswith("</html>\n")


def test_a_mesh_beside_the_cloud_gets_its_own_renders(tmp_path):
    ws = noise_workspace(tmp_path / "ws", ring_cameras(), tmp_path / "photos")
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=0.5, resolution=30)  # as cider mesh writes it
    sphere.paint_uniform_color([0.8, 0.2, 0.2])
    o3d.io.write_triangle_mesh(str(ws / "mesh.ply"), sphere, write_ascii=False, write_vertex_colors=True)
    (ws / "records").mkdir(exist_ok=True)
    (ws / "records" / "mesh.json").write_text('{"stage": "mesh", "num_triangles": %d, "time_s": 1.5}'
                                              % len(sphere.triangles))
    write_report(ws, progress=False)
    page = (ws / "report.html").read_text()
    assert "<h2>Mesh</h2>" in page and f"mesh.ply: {len(sphere.vertices):,} vertices, " \
        f"{len(sphere.triangles):,} triangles." in page
    assert re.search(r"<td>mesh</td><td class=\"n\">1.5 s</td>", page)
    pictures = images_of(page)
    assert len(pictures) == 6 + 1 + 3  # photos, top view, three renders of the mesh
    for image in pictures[-3:]:  # triangles, not points: a disc without a hole, shaded red
        drawn = (image < 230).any(axis=2)
        outside = (~drawn).astype(np.uint8)
        cv2.floodFill(outside, None, (0, 0), 2)  # the background reachable from the corner
        assert drawn.mean() > 0.2 and (outside == 1).sum() == 0
        middle = image[image.shape[0] // 2, image.shape[1] // 2]  # BGR: red facing the light
        assert middle[2] > 150 and middle[1] < 80 and middle[0] < 80


def test_a_mesh_whose_faces_cannot_be_read_is_drawn_as_its_vertices(tmp_path):
    ws = noise_workspace(tmp_path / "ws", ring_cameras(), tmp_path / "photos")
    d = np.random.default_rng(2).normal(size=(5000, 3))
    write_ply(ws / "mesh.ply", d / np.linalg.norm(d, axis=1, keepdims=True), np.full((5000, 3), 90, np.uint8))
    write_report(ws, progress=False)
    page = (ws / "report.html").read_text()
    assert "mesh.ply: 5,000 vertices (drawn as points: its faces could not be read)." in page
    assert len(images_of(page)) == 6 + 1 + 3


def test_names_from_the_workspace_are_escaped(tmp_path):
    cam = Camera(np.eye(3), np.eye(3), np.zeros(3), 4, 3)
    v = ViewFacts(0, '<blink>"x"&.png', cam, tmp_path / "x.png", ['<marquee>src'])
    text = page(Facts(root=tmp_path, views=[v], stages=[], warnings=["photo <script>.jpg skipped"]), {})
    assert "<blink" not in text and "<marquee" not in text and "<script" not in text
    assert "&lt;blink&gt;&quot;x&quot;&amp;.png" in text and "photo &lt;script&gt;.jpg skipped" in text
