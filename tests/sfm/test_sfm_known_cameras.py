"""SfM with known cameras (cider_pipeline/sfm/known_cameras.py, ``sfm.main(..., cameras=PATH)``):
matching images to cameras, the input checks, and a real run on six views of
examples/templeSparseRing with its ground-truth cameras."""
import re
import shutil

import numpy as np
import pycolmap
import pytest

from conftest import EXAMPLE, noise_image
from cider_pipeline import sfm, workspace
from cider_pipeline.geometry import Camera, look_at
from cider_pipeline.io import colmap as colmap_io
from cider_pipeline.io import mvsnet
from cider_pipeline.io.gtcams import read_gt_cameras
from cider_pipeline.sfm import known_cameras
from cider_pipeline.utils import CiderError

PAR = EXAMPLE.parent / "templeSR_par.txt"  # the ground-truth cameras of examples/templeSparseRing
# the README's tight bounding box of the temple
BOX = np.array([[-0.073568, 0.021728, -0.012445], [0.028855, 0.181892, 0.062736]])


def ring_cams(names, w=64, h=48):
    cams = []
    for i, name in enumerate(names):
        a = 0.4 * i
        R, t = look_at([2 * np.cos(a), 2 * np.sin(a), 0.5], [0, 0, 0])
        K = np.array([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]])
        cams.append(Camera(K, R, t, w, h, name=name))
    return cams


def write_strecha(folder, cams):
    """One Strecha ``NAME.camera`` file per camera (K, zero distortion, R camera-to-world, C, size)."""
    folder.mkdir(parents=True, exist_ok=True)
    for c in cams:
        rows = [" ".join(f"{v:.17g}" for v in r) for r in c.K]
        rows += ["0 0 0"]
        rows += [" ".join(f"{v:.17g}" for v in r) for r in c.R.T]
        rows += [" ".join(f"{v:.17g}" for v in c.center), f"{c.width} {c.height}"]
        (folder / f"{c.name}.camera").write_text("\n".join(rows) + "\n")


def write_middlebury(path, cams):
    lines = [str(len(cams))]
    for c in cams:
        v = np.concatenate([c.K.ravel(), c.R.ravel(), c.t])
        lines.append(c.name + " " + " ".join(f"{x:.17g}" for x in v))
    path.write_text("\n".join(lines) + "\n")


# --- matching images to cameras, input checks (no COLMAP run) ------------------------------------

def test_images_are_matched_to_cameras_by_name_then_stem():
    pairs, no_cam, no_img = known_cameras.match_images_to_cameras(
        ["a.png", "b.png", "c.jpg", "d.png", "e.png"], ["a.png", "b.jpg", "c", "x.png", "e.png"])
    assert pairs == {"a.png": "a.png", "b.png": "b.jpg", "c.jpg": "c", "e.png": "e.png"}
    assert no_cam == ["d.png"] and no_img == ["x.png"]
    # an exact match wins over a stem match; the other image of that stem gets no camera
    pairs, no_cam, no_img = known_cameras.match_images_to_cameras(["a.png", "a.jpg"], ["a.png"])
    assert pairs == {"a.png": "a.png"} and no_cam == ["a.jpg"] and no_img == []
    # two images that both match one camera only by stem: ambiguous
    with pytest.raises(CiderError, match=r"a.jpg, a.png and cameras a match only by stem"):
        known_cameras.match_images_to_cameras(["a.png", "a.jpg"], ["a"])
    with pytest.raises(CiderError, match=r"cameras a.jpg, a.tif match only by stem"):
        known_cameras.match_images_to_cameras(["a.png"], ["a.jpg", "a.tif"])


def test_camera_file_formats(tmp_path):
    (tmp_path / "x_par.txt").write_text("0\n")
    assert known_cameras.camera_file_format(tmp_path / "x_par.txt") == "middlebury"
    assert known_cameras.camera_file_format(tmp_path) == "middlebury"
    write_strecha(tmp_path / "s", ring_cams(["0000.jpg"]))
    assert known_cameras.camera_file_format(tmp_path / "s") == "strecha"
    assert known_cameras.camera_file_format(tmp_path / "s" / "0000.jpg.camera") == "strecha"
    assert known_cameras.camera_file_format(tmp_path / "cameras.npz") == "dtu"
    assert known_cameras.camera_file_format(tmp_path / "s" / "sparse") == "colmap"


def test_too_few_images_with_a_camera_is_an_error_naming_the_camera_file(tmp_path, caplog):
    photos = tmp_path / "photos"
    photos.mkdir()
    for i, s in enumerate("abcd"):
        noise_image(photos / f"{s}.png", seed=i)
    par = tmp_path / "cams_par.txt"
    write_middlebury(par, ring_cams(["a.png", "b.png", "x.png", "y.png"]))
    with pytest.raises(CiderError, match=re.escape(str(par)) + r": only 2 of the 4 images .* have a "
                       r"camera in it \(need 3\)"):
        sfm.main(photos, tmp_path / "ws", cameras=par)
    assert not (tmp_path / "ws" / "records").exists() and not (tmp_path / "ws" / "images").exists()
    with pytest.raises(CiderError, match=re.escape(str(tmp_path / "nothing")) + ": no such camera file"):
        sfm.main(photos, tmp_path / "ws", cameras=tmp_path / "nothing")
    with pytest.raises(CiderError, match="not both"):
        sfm.main(photos, tmp_path / "ws", cameras=par, from_colmap=tmp_path)


def test_image_size_must_match_its_camera(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    cams = ring_cams([f"{i:04d}.png" for i in range(4)])
    for i, c in enumerate(cams):
        noise_image(photos / c.name, 64, 48 if i != 2 else 50, seed=i)
    write_strecha(tmp_path / "strecha", cams)
    with pytest.raises(CiderError, match=re.escape(str(photos / "0002.png")) +
                       r": image is 64x50 .* its camera '0002.png' in .*strecha is 64x48"):
        sfm.main(photos, tmp_path / "ws", cameras=tmp_path / "strecha")
    assert not (tmp_path / "ws" / "records").exists()
    # a COLMAP model stores sizes too
    colmap_io.write_model(tmp_path / "model", cams, np.zeros((0, 3)), [[]] * 4, [c.name for c in cams])
    with pytest.raises(CiderError, match=re.escape(str(photos / "0002.png")) + r": image is 64x50"):
        sfm.main(photos, tmp_path / "ws", cameras=tmp_path / "model")


def test_formats_without_sizes_take_the_images_size(tmp_path, caplog):
    photos = tmp_path / "photos"
    photos.mkdir()
    names = ["v0.png", "v1.png", "v2.png", "v3.png"]
    for i, s in enumerate(names):
        noise_image(photos / s, 64, 50, seed=i)  # principal point (32, 24) would suggest 64x48
    cams = ring_cams(["v0.png", "v1.jpg", "v2.png", "w.png"])  # v1 by stem, w.png has no image
    par = tmp_path / "cams_par.txt"
    write_middlebury(par, cams)
    known, no_cam, no_img = known_cameras.load_known_cameras(par, photos, names)
    assert sorted(known) == ["v0.png", "v1.png", "v2.png"] and no_cam == ["v3.png"] and no_img == ["w.png"]
    for name, c in zip(sorted(known), cams[:3]):
        k = known[name]
        assert (k.width, k.height, k.name) == (64, 50, name)
        np.testing.assert_array_equal(k.K, c.K)
        np.testing.assert_allclose(k.R, c.R, atol=1e-15)
        np.testing.assert_allclose(k.t, c.t, atol=1e-15)
    assert "v3.png" in caplog.text and "w.png" in caplog.text


# --- a real run: six views of templeSparseRing with their GT cameras -------------------------------

def axis_angle(a: Camera, b: Camera) -> float:
    """Degrees between two cameras' optical axes (on the temple's ring: their longitude gap)."""
    return float(np.degrees(np.arccos(np.clip(a.R[2] @ b.R[2], -1, 1))))


@pytest.mark.slow
def test_known_cameras_on_temple(tmp_path):
    # six neighbouring views of the ring (about 23 degrees apart), 640x480
    names = [f"templeSR{i:04d}.png" for i in range(6, 12)]
    photos = tmp_path / "photos"
    photos.mkdir()
    for n in names + ["templeSR0001.png"]:  # 0001 gets no camera: reported and skipped
        shutil.copy(EXAMPLE / n, photos / n)
    lines = {ln.split()[0]: ln for ln in PAR.read_text().splitlines()[1:] if ln.strip()}
    par = tmp_path / "cams_par.txt"
    listed = names + ["templeSR0002.png"]  # 0002 has no image
    par.write_text(f"{len(listed)}\n" + "".join(lines[n] + "\n" for n in listed))
    gt = read_gt_cameras(PAR)
    out = tmp_path / "ws"

    s = sfm.main(photos, out, cameras=par, num_threads=1, progress=False)
    assert s["skipped"] is False and s["cameras_from"] == str(par)
    assert s["images"] == 7 and s["registered"] == 6 and s["unregistered"] == ["templeSR0001.png"]
    assert s["cameras_unmatched"] == ["templeSR0002.png"]
    assert s["views"] == 6 and s["rejected"] == [] and s["view_names"] == names
    assert set(s["stage_times"]) >= {"extract", "match", "triangulate", "write"}

    # the cameras are the GT ones: in cams/ (what the next stages read) and in sparse/
    views = workspace.load_views(out)
    assert [v.name for v in views] == names
    sparse = colmap_io.read_model(out / "sparse")
    triangulated = colmap_io.read_model(out / "sfm" / "models" / "0")  # what COLMAP wrote
    for v, sc, tc in zip(views, sparse.cameras, triangulated.cameras):
        g = gt[v.name]
        for c in (v.camera, sc, tc):  # triangulation kept the poses and intrinsics fixed
            np.testing.assert_allclose(c.K, g.K, rtol=0, atol=1e-9)
            np.testing.assert_allclose(c.R, g.R, rtol=0, atol=1e-9)
            np.testing.assert_allclose(c.t, g.t, rtol=0, atol=1e-9)
            assert (c.width, c.height) == (640, 480)
        assert v.image_path.read_bytes() == (EXAMPLE / v.name).read_bytes()  # copied as it is
    assert (out / "sfm" / "database.db").is_file()

    # the points lie on the temple
    pts = sparse.points
    assert len(pts) > 300 and s["num_points"] == len(pts)
    inside = np.all((pts > BOX[0] - 0.01) & (pts < BOX[1] + 0.01), axis=1)
    assert inside.mean() > 0.9, inside.mean()
    assert s["model"]["mean_reprojection_error"] < 1.0

    # every view's depth range holds the whole box, and its best source is a ring neighbour
    corners = np.array([[x, y, z] for x in BOX[:, 0] for y in BOX[:, 1] for z in BOX[:, 2]])
    for v in views:
        dmin, dmax = v.camera.depth_range
        z = v.camera.world_to_camera(corners)[:, 2]
        assert dmin <= z.min() and z.max() <= dmax, (v.name, (dmin, dmax), (z.min(), z.max()))
        best = views[v.sources[0][0]].name
        gap = axis_angle(gt[best], gt[v.name])
        assert gap < 30, (v.name, best, gap)  # neighbours are 23 degrees apart, the next 46

    # resume: the same inputs skip, also after rewriting the camera file unchanged
    again = sfm.main(photos, out, cameras=par, num_threads=1, progress=False)
    assert again["skipped"] is True and again["num_points"] == s["num_points"]
    par.write_text(par.read_text())
    assert sfm.main(photos, out, cameras=par, num_threads=1)["skipped"] is True
    record = workspace.read_record(out, "sfm")
    assert record["settings"]["mode"] == "cameras" and "cameras/cams_par.txt" in record["inputs"]

    # a changed camera file reruns: move camera 0008 by 1 mm along its optical axis
    row = lines["templeSR0008.png"].split()
    t_new = np.array(row[19:22], dtype=np.float64) + [0, 0, 0.001]
    row[19:22] = [f"{x:.17g}" for x in t_new]
    par.write_text(par.read_text().replace(lines["templeSR0008.png"], " ".join(row)))
    changed = sfm.main(photos, out, cameras=par, num_threads=1, progress=False)
    assert changed["skipped"] is False and changed["views"] == 6
    v8 = workspace.load_views(out)[2]
    assert v8.name == "templeSR0008.png"
    np.testing.assert_allclose(v8.camera.t, t_new, rtol=0, atol=1e-9)
    _, _, rng = mvsnet.read_cam(out / "cams" / mvsnet.cam_filename(2))
    assert rng[0] > 0
    rec = pycolmap.Reconstruction(str(out / "sfm" / "models" / "0"))
    im = rec.find_image_with_name("templeSR0008.png")
    np.testing.assert_allclose(im.cam_from_world().matrix()[:, 3], t_new, rtol=0, atol=1e-9)
