"""The report's numpy renderer against hand-computed projections."""
import numpy as np

from cider_pipeline.geometry import Camera, look_at
from cider_pipeline.report import render
from cider_pipeline.report.render import (AMBIENT, BACKGROUND, render_camera, render_mesh, render_points, thumbnail,
                                          top_view, up_direction, zbuffer)

RED, GREEN = (255, 0, 0), (0, 255, 0)


def camera(width=40, height=30):
    """Looking down +z from the origin; the optical axis meets pixel (row 10, col 20)."""
    K = np.array([[50.0, 0, 20.5], [0, 50.0, 10.5], [0, 0, 1]])
    return Camera(K, np.eye(3), np.zeros(3), width, height)


def drawn(image):
    return np.argwhere((image != BACKGROUND).any(axis=2))


def test_a_point_lands_on_the_pixel_its_projection_falls_in():
    # (0, 0, 4) projects to (u, v) = (20.5, 10.5): the centre of pixel (row 10, col 20);
    # (0.2, -0.1, 2) to (20.5 + 5, 10.5 - 2.5) = (25.5, 8.0): pixel (row 8, col 25)
    image = render_points(camera(), np.array([[0, 0, 4.0], [0.2, -0.1, 2.0]]), np.array([RED, GREEN]), radius=0)
    assert tuple(image[10, 20]) == RED and tuple(image[8, 25]) == GREEN
    assert sorted(map(tuple, drawn(image))) == [(8, 25), (10, 20)]


def test_the_nearer_point_wins_whatever_the_order():
    near, far = [0, 0, 2.0], [0, 0, 6.0]  # the same ray
    for pts, cols, want in [([near, far], [RED, GREEN], RED), ([far, near], [GREEN, RED], RED)]:
        image = render_points(camera(), np.array(pts), np.array(cols, np.uint8), radius=2)
        assert tuple(image[10, 20]) == want
    # a far point's splat still shows where the near one's does not reach
    image = render_points(camera(), np.array([[0, 0, 2.0], [0.4, 0, 10.0]]), np.array([RED, GREEN]), radius=1)
    assert tuple(image[10, 22]) == GREEN and tuple(image[10, 21]) == RED


def test_a_splat_covers_the_square_around_its_pixel_and_is_clipped_at_the_border():
    image = render_points(camera(), np.array([[0, 0, 4.0]]), np.array([RED]), radius=2)
    assert len(drawn(image)) == 25 and (drawn(image).min(0) == [8, 18]).all()
    corner = render_points(camera(), np.array([[-1.6, -0.8, 4.0]]), np.array([RED]), radius=2)  # (0.5, 0.5)
    assert sorted(map(tuple, drawn(corner))) == [(r, c) for r in range(3) for c in range(3)]  # around (0, 0)


def test_points_behind_the_camera_or_outside_are_not_drawn():
    pts = np.array([[0, 0, -4.0], [10.0, 0, 1.0], [0, 0, 0.0]])
    assert len(drawn(render_points(camera(), pts, np.array([RED] * 3)))) == 0
    assert len(drawn(render_points(camera(), np.zeros((0, 3)), np.zeros((0, 3), np.uint8)))) == 0


def test_zbuffer_keeps_the_smallest_depth_of_each_pixel():
    def one(pixels):
        return lambda: [(np.array(pixels), np.arange(len(pixels)))]

    pixels, nearest = zbuffer(one([5, 3, 5, 3, 7]), np.array([2.0, 1.0, 1.0, 4.0, 9.0]), 8)
    assert pixels.tolist() == [3, 5, 7] and nearest.tolist() == [1, 2, 4]
    pixels, nearest = zbuffer(one([2, 2, 2]), np.array([3.0, 1.0, 1.0]), 4)  # a tie: the first
    assert pixels.tolist() == [2] and nearest.tolist() == [1]
    # several batches (a splat's offsets): point 1 in two pixels, nearer than point 0 in one
    def batches():
        return [(np.array([0, 1]), np.array([0, 1])), (np.array([1, 2]), np.array([0, 1]))]

    pixels, nearest = zbuffer(batches, np.array([5.0, 2.0]), 3)
    assert pixels.tolist() == [0, 1, 2] and nearest.tolist() == [0, 1, 1]


def test_render_camera_keeps_the_aspect_and_the_projection():
    cam = camera(400, 300)
    small = render_camera(cam, 80)
    assert (small.width, small.height) == (80, 60)
    uv, _ = cam.project(np.array([0.3, 0.1, 3.0]))
    uv_small, _ = small.project(np.array([0.3, 0.1, 3.0]))
    assert np.allclose(uv_small, uv * 0.2)


def ring(n=8, roll=0.0, arc=2 * np.pi, height=1.0):
    """Cameras on a ring at ``height`` over the origin looking at it, rolled about their axes."""
    cams = []
    c, s = np.cos(roll), np.sin(roll)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    for a in np.linspace(0, arc, n, endpoint=False):
        R, t = look_at(np.array([3 * np.cos(a), 3 * np.sin(a), height]), np.zeros(3))
        cams.append(Camera(np.array([[50.0, 0, 20], [0, 50, 15], [0, 0, 1]]), Rz @ R, Rz @ t, 40, 30))
    return cams


def test_up_is_the_normal_of_the_cameras_ring_whichever_way_the_photos_are_turned():
    for roll in (0.0, np.pi / 2, -np.pi / 2, 0.3):  # upright, on either side, tilted (not upside down)
        assert np.allclose(up_direction(ring(roll=roll)), [0, 0, 1], atol=1e-9)
    assert np.allclose(up_direction(ring(arc=np.pi / 2, roll=np.pi / 2)), [0, 0, 1], atol=1e-9)
    # cameras on a line (a walk): their image up
    line = [Camera(np.eye(3), look_at(np.array([x, -3.0, 0]), np.array([x, 0, 0]))[0],
                   look_at(np.array([x, -3.0, 0]), np.array([x, 0, 0]))[1], 40, 30) for x in range(4)]
    assert np.allclose(up_direction(line), [0, 0, 1], atol=1e-9)


def test_top_view_draws_the_cameras_and_the_points_from_above():
    cams = ring()
    pts = np.array([[0, 0, 0.0], [0, 0, 0.5]])  # one above the other: the higher one is seen
    image = top_view(cams, pts, np.array([GREEN, (0, 0, 255)], np.uint8), size=200)
    assert image.shape == (200, 200, 3)
    blue = np.argwhere((image == (0, 0, 255)).all(axis=2))
    assert len(blue) == 9 and abs(blue.mean(axis=0) - 100).max() <= 1  # the centre of the ring, drawn on top
    assert not (image == GREEN).all(axis=2).any()
    red = np.argwhere((image[..., 0] > 150) & (image[..., 1] < 80) & (image[..., 2] < 80))
    assert len(red) > 8 * 9 and np.ptp(red, axis=0).min() > 150  # the ring of cameras spans the picture


def test_thumbnail_shrinks_to_the_long_side_and_never_enlarges():
    assert thumbnail(np.zeros((300, 600, 3), np.uint8), 240).shape == (120, 240, 3)
    assert thumbnail(np.zeros((30, 60, 3), np.uint8), 240).shape == (30, 60, 3)


# --- the triangle rasterizer (render_mesh) -----------------------------------------------------

def at_depth(uv, z):
    """World points (the camera of :func:`camera`) that project to pixels ``uv`` at depth ``z``."""
    uv = np.asarray(uv, np.float64)
    return np.column_stack([(uv[:, 0] - 20.5) * z / 50, (uv[:, 1] - 10.5) * z / 50, np.broadcast_to(z, len(uv))])


def test_a_triangle_covers_exactly_the_pixels_whose_centres_lie_in_it():
    # corners at (u, v) = (10.25, 5.25), (30.25, 5.25), (10.25, 25.25): no pixel centre on an
    # edge; centre (c + .5, r + .5) is inside iff c >= 10, r >= 5 and c + r <= 34: 20 * 21 / 2 pixels
    corners = at_depth([(10.25, 5.25), (30.25, 5.25), (10.25, 25.25)], 5.0)
    for order in ([0, 1, 2], [0, 2, 1]):  # either winding: both sides are drawn
        image = render_mesh(camera(), corners, np.array([order]), np.array([RED] * 3, np.uint8))
        want = sorted((r, c) for r in range(30) for c in range(40) if c >= 10 and r >= 5 and c + r <= 34)
        assert sorted(map(tuple, drawn(image))) == want and len(want) == 210
        # one colour, flat: the vertex colour times the shade at the centroid, lit from the camera
        normal, ray = np.array([0, 0, 1.0]), corners.mean(axis=0)
        shade = AMBIENT + (1 - AMBIENT) * abs(normal @ ray) / np.linalg.norm(ray)
        assert {tuple(image[r, c]) for r, c in want} == {(round(255 * shade), 0, 0)}


def test_vertex_colours_are_interpolated_across_the_triangle():
    corners = at_depth([(10.25, 5.25), (30.25, 5.25), (10.25, 25.25)], 5.0)
    image = render_mesh(camera(), corners, np.array([[0, 1, 2]]), np.array([RED, GREEN, (0, 0, 255)], np.uint8))
    shade = render.shading(camera(), corners[None])[0]
    for r, c in [(5, 10), (10, 15), (6, 27), (22, 11)]:
        u, v = c + 0.5, r + 0.5  # fronto-parallel: the weights in the image are the world's
        w1, w2 = (u - 10.25) / 20, (v - 5.25) / 20
        want = shade * (255 * np.array([1 - w1 - w2, w1, w2]))
        assert np.abs(image[r, c].astype(float) - want).max() <= 0.5 + 1e-9, (r, c)


def test_the_nearer_surface_wins_with_perspective_correct_depth():
    # a far wall z = 5.05 (green) and a plane tilted in depth, z = 4 + X (red): along the
    # middle row a pixel's ray meets the tilted plane at z = 4 / (1 - (u - 20.5) / 50), nearer
    # than the wall for u < 30.9: columns up to 30 red, 31 on green.  (Depth interpolated
    # linearly in the image instead would put the crossing at u = 28.7.)
    wall = np.array([[-3, -2, 5.05], [3, -2, 5.05], [3, 2, 5.05], [-3, 2, 5.05]])
    tilted = np.array([[x, y, 4 + x] for x, y in [(-0.8, -0.5), (1.6, -0.5), (1.6, 0.5), (-0.8, 0.5)]])
    quads = np.array([[0, 1, 2], [0, 2, 3]])
    for first in ("wall", "tilted"):  # the order of the triangles does not matter
        parts = [(wall, GREEN), (tilted, RED)] if first == "wall" else [(tilted, RED), (wall, GREEN)]
        vertices = np.concatenate([p for p, _ in parts])
        colors = np.repeat(np.array([c for _, c in parts], np.uint8), 4, axis=0)
        image = render_mesh(camera(), vertices, np.concatenate([quads, quads + 4]), colors)
        row = image[10]
        red = [c for c in range(40) if row[c, 0] > 0 and row[c, 1] == 0]
        assert red == list(range(8, 31)), first
        assert all(row[c, 1] > 0 and row[c, 0] == 0 for c in range(40) if c not in red)


def test_triangles_behind_the_camera_or_edge_on_are_not_drawn_and_big_ones_are_batched(monkeypatch):
    behind = np.array([[0, 0, -4.0], [1, 0, -4.0], [0, 1, -4.0]])
    edge_on = np.array([[0, 0, 4.0], [0, 0, 5.0], [0, 0, 6.0]])  # on one ray: no area
    for corners in (behind, edge_on):
        assert len(drawn(render_mesh(camera(), corners, np.array([[0, 1, 2]]), np.array([RED] * 3)))) == 0
    assert len(drawn(render_mesh(camera(), np.zeros((0, 3)), np.zeros((0, 3), int), np.zeros((0, 3))))) == 0
    # a triangle over the whole picture, rasterized in batches smaller than one triangle's box
    big = at_depth([(-100, -100), (300, -100), (-100, 300)], 5.0)
    whole = render_mesh(camera(), big, np.array([[0, 1, 2]] * 3), np.array([RED] * 3))
    monkeypatch.setattr(render, "FRAGMENTS", 7)
    assert len(drawn(whole)) == 40 * 30
    assert (render_mesh(camera(), big, np.array([[0, 1, 2]] * 3), np.array([RED] * 3)) == whole).all()
