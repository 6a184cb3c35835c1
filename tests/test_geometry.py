"""The camera convention (cider_pipeline.geometry) against closed forms."""
import numpy as np
import pytest

from cider_pipeline.geometry import (Camera, camera_from_mvsnet, decompose_projection, depth_to_camera_points,
                                     look_at, normals_from_depth, qvec_to_rotmat, rotmat_to_qvec)


def random_rotation(rng):
    q = rng.normal(size=4)
    return qvec_to_rotmat(q / np.linalg.norm(q))


@pytest.fixture
def cam():
    rng = np.random.default_rng(1)
    K = np.array([[520.0, 0.3, 319.2], [0, 515.0, 241.7], [0, 0, 1]])
    return Camera(K, random_rotation(rng), rng.normal(size=3), 640, 480)


def test_project_backproject_round_trip(cam):
    rng = np.random.default_rng(2)
    uv = rng.uniform([0, 0], [640, 480], size=(100, 2))
    depth = rng.uniform(0.5, 20, size=100)
    X = cam.backproject(uv, depth)
    uv2, z2 = cam.project(X)
    assert np.allclose(uv2, uv, atol=1e-9) and np.allclose(z2, depth, rtol=1e-12)
    # depth is z along the optical axis, not the distance to the centre
    assert np.allclose((X - cam.center) @ cam.viewing_direction, depth)
    # P = K [R | t] projects the same
    h = np.hstack([X, np.ones((100, 1))]) @ cam.P.T
    assert np.allclose(h[:, :2] / h[:, 2:], uv)
    assert np.allclose(cam.world_to_camera(cam.center), 0, atol=1e-12)


def test_pixel_grid_centres():
    cam = Camera(np.diag([100.0, 100.0, 1.0]), np.eye(3), np.zeros(3), 4, 3)
    g = cam.pixel_grid()
    assert g.shape == (3, 4, 2)
    assert np.array_equal(g[0, 0], [0.5, 0.5]) and np.array_equal(g[2, 3], [3.5, 2.5])


def test_look_at_sees_target_at_principal_point():
    K = np.array([[400.0, 0, 160], [0, 400.0, 120], [0, 0, 1]])
    center, target = np.array([3.0, -2.0, 1.5]), np.array([0.2, 0.5, -0.3])
    R, t = look_at(center, target)
    cam = Camera(K, R, t, 320, 240)
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
    assert np.allclose(cam.center, center)
    uv, z = cam.project(target)
    assert np.allclose(uv, [160, 120]) and np.isclose(z, np.linalg.norm(target - center))
    # image y points down: a point above the target (world +z) is in the upper half
    assert cam.project(target + [0, 0, 0.1])[0][1] < 120
    # looking straight down the up axis still gives a rotation
    R, _ = look_at([0, 0, 5], [0, 0, 0])
    assert np.allclose(R @ R.T, np.eye(3)) and np.allclose(R[2], [0, 0, -1])


@pytest.mark.parametrize("s", [0.25, 0.5, 2.0, 1 / 3])
def test_scaled_matches_scaling_pixel_coordinates(cam, s):
    rng = np.random.default_rng(3)
    X = cam.backproject(rng.uniform([0, 0], [640, 480], size=(50, 2)), rng.uniform(1, 10, size=50))
    uv, z = cam.project(X)
    small = cam.scaled(s)
    uv_s, z_s = small.project(X)
    assert np.allclose(uv_s, s * uv, rtol=1e-12, atol=1e-9) and np.allclose(z_s, z)
    assert (small.width, small.height) == (round(640 * s), round(480 * s))
    # pixel-corner convention: the corner (0, 0) stays at (0, 0), e.g. at half size the centre of
    # pixel (0, 0) is the corner shared by the four original pixels it averages
    assert np.allclose(cam.scaled(0.5).K[:2, 2], cam.K[:2, 2] / 2)


def test_resized_to_scales_each_axis_by_its_own_factor(cam):
    r = cam.resized_to(160, 100)
    assert (r.width, r.height) == (160, 100)
    assert np.allclose(r.K[0], cam.K[0] * 160 / 640) and np.allclose(r.K[1], cam.K[1] * 100 / 480)
    X = cam.backproject(np.array([[300.0, 200.0], [10.0, 470.0]]), np.array([4.0, 2.5]))
    assert np.allclose(r.project(X)[0], cam.project(X)[0] * [160 / 640, 100 / 480])


def test_cropped_moves_the_pixels_not_the_pose(cam):
    X = cam.backproject(np.array([[300.0, 200.0]]), np.array([4.0]))
    crop = cam.cropped(100, 50, 200, 300)
    assert (crop.width, crop.height) == (200, 300)
    assert np.allclose(crop.project(X)[0], [[200.0, 150.0]])
    assert np.allclose(crop.R, cam.R) and np.allclose(crop.t, cam.t)


@pytest.mark.parametrize("scale", [-3.7, 2.5])
def test_decompose_projection_recovers_k_r_t_at_any_scale(cam, scale):
    P = scale * cam.P
    K, R, t = decompose_projection(P)
    assert np.allclose(K, cam.K) and np.allclose(R, cam.R) and np.allclose(t, cam.t)
    assert np.isclose(np.linalg.det(R), 1) and np.all(np.diag(K) > 0)


def test_qvec_round_trip():
    rng = np.random.default_rng(4)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        R = qvec_to_rotmat(q)
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
        assert np.allclose(rotmat_to_qvec(R), q)
    # COLMAP order (w, x, y, z): 90 degrees about z maps x to y
    Rz = qvec_to_rotmat([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    assert np.allclose(Rz @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(qvec_to_rotmat([1, 0, 0, 0]), np.eye(3))


def test_camera_from_mvsnet_extrinsic(cam):
    c = camera_from_mvsnet(cam.extrinsic, cam.K, 640, 480, name="a", depth_range=(1.0, 2.0))
    assert np.allclose(c.R, cam.R) and np.allclose(c.t, cam.t) and np.allclose(c.center, cam.center)
    assert c.depth_range == (1.0, 2.0) and c.name == "a"


def test_normals_from_depth_of_a_tilted_plane_and_an_edge():
    K = np.array([[100.0, 0, 32], [0, 100, 24], [0, 0, 1]])
    rays = depth_to_camera_points(np.ones((48, 64)), K)
    depth = 2.0 / (1.0 - 0.5 * rays[..., 0])          # the plane z = 2 + 0.5 x
    depth[:, 40:] *= 1.5                               # a depth edge between columns 39 and 40
    depth[3, 20] = 0                                   # a hole
    n = normals_from_depth(depth, K)
    expect = np.array([0.5, 0.0, -1.0]) / np.sqrt(1.25)
    np.testing.assert_allclose(n[5:-5, 5:35], np.broadcast_to(expect, n[5:-5, 5:35].shape), atol=1e-5)
    # beside the edge and beside the hole: one-sided differences keep the plane's normal
    np.testing.assert_allclose(n[20, 39], expect, atol=1e-5)
    np.testing.assert_allclose(n[3, 21], expect, atol=1e-5)
    assert np.all(n[3, 20] == 0)
    # the far side is the same plane scaled: same normal direction, facing the camera
    assert np.all(np.sum(n[5:-5, 42:-2] * depth_to_camera_points(depth, K)[5:-5, 42:-2], -1) < 0)
    # without edge handling the normals at the edge tilt
    n_raw = normals_from_depth(depth, K, edge_rel_depth=None)
    assert np.abs(n_raw[20, 39] - expect).max() > 0.1


def test_normals_from_depth_at_some_pixels_are_the_whole_maps_there():
    """``pixels=`` (what fusion uses) gives exactly the whole map's values: borders, edges, holes."""
    K = np.array([[80.0, 0, 30], [0, 80, 20], [0, 0, 1]])
    rng = np.random.default_rng(1)
    depth = 3.0 + rng.random((40, 60)) * 0.1
    depth[:, 30:] += 1.0                         # an edge
    depth[rng.random(depth.shape) < 0.1] = 0     # holes
    depth[5, 5] = np.nan
    rows, cols = np.nonzero(rng.random(depth.shape) < 0.3)
    rows, cols = np.r_[rows, 0, 39, 0, 39, 5], np.r_[cols, 0, 59, 59, 0, 5]  # corners, the NaN
    for kw in ({}, {"fallback_to_ray": True}, {"edge_rel_depth": None}):
        full = normals_from_depth(depth, K, **kw)
        assert np.array_equal(normals_from_depth(depth, K, pixels=(rows, cols), **kw), full[rows, cols])
