"""COLMAP dense arrays (byte layout, round trip, COLMAP's own reader) and sparse models."""
import numpy as np
import pycolmap
import pytest

from cider_pipeline import workspace
from cider_pipeline.geometry import Camera, look_at
from cider_pipeline.io import colmap as colmap_io
from cider_pipeline.io.colmap import SparseModel, read_colmap_array, read_model, write_colmap_array
from cider_pipeline.io.images import write_image
from cider_pipeline.sfm.workspace_writer import write_workspace_from_cameras
from cider_pipeline.utils import CiderError


# --- dense arrays ---------------------------------------------------------------------------

def test_known_byte_layout_2x3(tmp_path):
    a = np.array([[1, 2, 3], [4, 5, 6]], dtype=np.float32)  # H=2, W=3
    p = tmp_path / "a.bin"
    write_colmap_array(p, a)
    # header "W&H&C&", then row after row (element (r, c) at r * W + c), float32 little endian
    expected = b"3&2&1&" + np.array([1, 2, 3, 4, 5, 6], dtype="<f4").tobytes()
    assert p.read_bytes() == expected
    # a hand-written file reads back to the same array
    q = tmp_path / "hand.bin"
    q.write_bytes(b"3&2&1&" + b"".join(np.float32(v).astype("<f4").tobytes() for v in [1, 2, 3, 4, 5, 6]))
    np.testing.assert_array_equal(read_colmap_array(q), a)


def test_known_byte_layout_channels(tmp_path):
    # element (row, col, channel) sits at channel * W * H + row * W + col: one plane per channel
    a = np.arange(2 * 3 * 2, dtype=np.float32).reshape(2, 3, 2)  # a[r, c, k] = 6r + 2c + k
    p = tmp_path / "n.bin"
    write_colmap_array(p, a)
    raw = p.read_bytes()
    assert raw.startswith(b"3&2&2&")
    data = np.frombuffer(raw[len(b"3&2&2&"):], dtype="<f4")
    np.testing.assert_array_equal(data, [0, 2, 4, 6, 8, 10, 1, 3, 5, 7, 9, 11])


def test_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    for shape in [(5, 7), (4, 6, 3), (1, 1), (3, 2, 1)]:
        a = rng.normal(size=shape).astype(np.float32)
        p = tmp_path / "x.bin"
        write_colmap_array(p, a)
        b = read_colmap_array(p)
        assert b.dtype == np.float32
        np.testing.assert_array_equal(b, a.reshape(a.shape[:2]) if a.ndim == 3 and a.shape[2] == 1 else a)


def test_colmap_reads_what_we_write_and_we_read_colmap(tmp_path):
    rng = np.random.default_rng(2)
    depth = rng.uniform(1, 5, (6, 9)).astype(np.float32)
    write_colmap_array(tmp_path / "d.bin", depth)
    dm = pycolmap.DepthMap()
    dm.read(str(tmp_path / "d.bin"))
    assert (dm.width, dm.height) == (9, 6)
    np.testing.assert_array_equal(np.asarray(dm.to_array()), depth)
    dm.write(str(tmp_path / "d2.bin"))
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "d2.bin"), depth)


def test_colmap_sees_our_normals_per_pixel(tmp_path):
    # COLMAP's NormalMap::ToBitmap reads each pixel's normal with Mat::GetSlice (the C++
    # layout) and colours it (127.5 (1 - nx), 127.5 (1 - ny), -255 nz).  (pycolmap's
    # NormalMap.to_array copies the planar buffer as if it were HxWx3 interleaved, so it is
    # no reference for more than one channel.)
    rng = np.random.default_rng(4)
    n = rng.normal(size=(4, 5, 3))
    n[..., 2] = -np.abs(n[..., 2])
    n = (n / np.linalg.norm(n, axis=2, keepdims=True)).astype(np.float32)
    write_colmap_array(tmp_path / "n.bin", n)
    nm = pycolmap.NormalMap()
    nm.read(str(tmp_path / "n.bin"))
    rgb = np.asarray(nm.to_bitmap().to_array()).astype(np.float64)
    expected = np.stack([127.5 * (1 - n[..., 0]), 127.5 * (1 - n[..., 1]), -255.0 * n[..., 2]], axis=-1)
    assert rgb.shape == (4, 5, 3)
    assert np.abs(rgb - expected).max() <= 1.0


def test_bad_arrays(tmp_path):
    p = tmp_path / "bad.bin"
    p.write_bytes(b"3&2&1&" + b"\0" * 20)  # needs 24 bytes
    with pytest.raises(CiderError, match="bad.bin.*truncated"):
        read_colmap_array(p)
    p.write_bytes(b"PF\n3 2\n")
    with pytest.raises(CiderError, match="bad.bin"):
        read_colmap_array(p)
    with pytest.raises(CiderError, match="missing.bin"):
        read_colmap_array(tmp_path / "missing.bin")


# --- sparse models ----------------------------------------------------------------------------

def ring_scene(n=6, radius=3.0, num_points=80, seed=0):
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n
        R, t = look_at([radius * np.cos(a), radius * np.sin(a), 0.8], [0, 0, 0])
        f = 400.0 + 10 * i
        K = np.array([[f, 0, 160.5 + i], [0, f * 1.01, 120.25], [0, 0, 1]])
        cams.append(Camera(K, R, t, 320, 240, name=f"view{i:02d}.png"))
    points = rng.uniform(-0.5, 0.5, (num_points, 3))
    vis = []
    for c in cams:
        uv, z = c.project(points)
        inside = (z > 0) & (uv[:, 0] > 0) & (uv[:, 0] < c.width) & (uv[:, 1] > 0) & (uv[:, 1] < c.height)
        keep = inside & (rng.random(num_points) < 0.8)
        vis.append(np.flatnonzero(keep))
    return cams, points, vis


def write_images(folder, cams):
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for c in cams:
        p = folder / c.name
        write_image(p, np.full((c.height, c.width, 3), 128, np.uint8))
        paths.append(p)
    return paths


def test_model_round_trip_through_workspace(tmp_path):
    cams, points, vis = ring_scene()
    colors = np.random.default_rng(3).integers(0, 255, (len(points), 3)).astype(np.uint8)
    paths = write_images(tmp_path / "src", cams)
    # give the views out of name order: the workspace numbers them in name order
    perm = [3, 0, 5, 1, 4, 2]
    ws = write_workspace_from_cameras(tmp_path / "ws", [paths[i] for i in perm], [cams[i] for i in perm],
                                      points, [vis[i] for i in perm], colors=colors)
    assert ws["view_names"] == [c.name for c in cams]
    assert ws["accepted"] == list(range(6))

    model = read_model(tmp_path / "ws" / "sparse")
    assert model.names == [c.name for c in cams]
    for a, b in zip(model.cameras, cams):
        np.testing.assert_allclose(a.K, b.K, rtol=1e-12)
        np.testing.assert_allclose(a.R, b.R, atol=1e-12)
        np.testing.assert_allclose(a.t, b.t, atol=1e-12)
        assert (a.width, a.height) == (b.width, b.height)
    # every point seen by someone survives, with its colour and its observers
    seen = np.unique(np.concatenate(vis))
    np.testing.assert_allclose(model.points, points[seen], atol=1e-12)
    np.testing.assert_array_equal(model.colors, colors[seen])
    remap = {int(p): k for k, p in enumerate(seen)}
    for i in range(6):
        assert sorted(model.visibility[i].tolist()) == sorted(remap[int(p)] for p in vis[i])
        # stored 2D points are the projections
        uv, _ = cams[i].project(model.points[model.visibility[i]])
        np.testing.assert_allclose(model.observations[i], uv, atol=1e-9)

    # the MVSNet side of the same workspace agrees
    views = workspace.load_views(tmp_path / "ws")
    assert [v.name for v in views] == [c.name for c in cams]
    for v, c in zip(views, cams):
        np.testing.assert_allclose(v.camera.K, c.K, rtol=1e-9)
        np.testing.assert_allclose(v.camera.R, c.R, atol=1e-9)
        np.testing.assert_allclose(v.camera.t, c.t, atol=1e-9)
        z = c.world_to_camera(points[vis[v.index]])[:, 2]
        assert v.camera.depth_range[0] <= z.min() and v.camera.depth_range[1] >= z.max()
        assert v.sources and all(s != v.index for s, _ in v.sources)


def test_shared_intrinsics_give_one_colmap_camera(tmp_path):
    cams, points, vis = ring_scene()
    for c in cams:
        c.K = cams[0].K.copy()
    rec = colmap_io.build_reconstruction(cams, points, vis, [c.name for c in cams])
    assert rec.num_cameras() == 1 and rec.num_reg_images() == 6
    assert {im.camera_id for im in rec.images.values()} == {1}


def test_text_model_reads_as_the_binary_one(tmp_path):
    cams, points, vis = ring_scene(n=4)
    rec = colmap_io.build_reconstruction(cams, points, vis, [c.name for c in cams])
    for kind, write in (("txt", rec.write_text), ("bin", rec.write)):
        (tmp_path / kind).mkdir()
        write(str(tmp_path / kind))
    text, binary = read_model(tmp_path / "txt"), read_model(tmp_path / "bin")
    assert isinstance(text, SparseModel) and text.names == binary.names == [c.name for c in cams]
    for a, b, c in zip(text.cameras, binary.cameras, cams):
        for m in (a, b):
            np.testing.assert_allclose(m.K, c.K, rtol=1e-12)
            np.testing.assert_allclose(m.R, c.R, atol=1e-12)
            np.testing.assert_allclose(m.t, c.t, atol=1e-12)
            assert (m.width, m.height) == (c.width, c.height)
    np.testing.assert_allclose(text.points, binary.points, atol=1e-12)
    assert len(text.points) == len(np.unique(np.concatenate(vis)))
    for i in range(4):
        np.testing.assert_array_equal(text.visibility[i], binary.visibility[i])
        np.testing.assert_allclose(text.observations[i], binary.observations[i], atol=1e-9)


def test_missing_and_distorted_models(tmp_path):
    with pytest.raises(CiderError, match="does not exist"):
        read_model(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CiderError, match="empty.*not a COLMAP model"):
        read_model(tmp_path / "empty")
    # a SIMPLE_RADIAL model must be undistorted first
    cams, points, vis = ring_scene(n=3)
    rec = colmap_io.build_reconstruction(cams, points, vis, [c.name for c in cams])
    cam = rec.cameras[1]
    radial = pycolmap.Camera(camera_id=1, model="SIMPLE_RADIAL", width=cam.width, height=cam.height,
                             params=[cam.params[0], cam.params[2], cam.params[3], 0.01])
    rec2 = pycolmap.Reconstruction()
    rec2.add_camera_with_trivial_rig(radial)
    for im in rec.images.values():
        if im.camera_id == 1:
            rec2.add_image_with_trivial_frame(pycolmap.Image(name=im.name, camera_id=1, image_id=im.image_id),
                                              im.cam_from_world())
    (tmp_path / "radial").mkdir()
    rec2.write(str(tmp_path / "radial"))
    assert colmap_io.needs_undistortion(tmp_path / "radial")
    assert not colmap_io.needs_undistortion(rec)
    with pytest.raises(CiderError, match="SIMPLE_RADIAL.*undistort"):
        read_model(tmp_path / "radial")


def test_skewed_intrinsics_are_refused(tmp_path):
    cams, points, vis = ring_scene(n=3)
    cams[1].K[0, 1] = 5.0
    with pytest.raises(CiderError, match="skew"):
        colmap_io.build_reconstruction(cams, points, vis, [c.name for c in cams])
