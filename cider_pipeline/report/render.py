"""Pictures of a reconstruction drawn with numpy: no OpenGL, so they work on a headless machine.

* :func:`render_points`: a cloud seen through a camera (the package's convention,
  :mod:`cider_pipeline.geometry`): every point projected, drawn as a square splat, the nearest
  point of each pixel kept (a z-buffer; of equally near points the first, every run alike).
* :func:`render_mesh`: a triangle mesh seen through a camera: each triangle rasterized (the
  pixels whose centres it covers), its depth interpolated perspective-correctly, the nearest
  triangle of each pixel kept by the same z-buffer; its colour interpolated from the vertex
  colours and flat-shaded (one light at the camera: a triangle facing it is drawn at full
  brightness, one seen edge-on at :data:`AMBIENT`).
* :func:`top_view`: the cameras and the sparse points from above, orthographic, "up" guessed
  from the cameras (:func:`up_direction`).
* :func:`thumbnail`: an image shrunk to a given longest side.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..geometry import Camera

BACKGROUND = (255, 255, 255)
AMBIENT = 0.3  # the brightness of a triangle seen edge-on (1 facing the camera)
NEAR = 1e-6  # a triangle with a vertex nearer than this (or behind the camera) is not drawn
FRAGMENTS = 2_000_000  # candidate pixels rasterized at once (bounds the renderer's memory)


def zbuffer(batches, depth: np.ndarray, num_pixels: int) -> tuple[np.ndarray, np.ndarray]:
    """The nearest point of each pixel.  ``batches()`` (called twice) yields pairs (flat pixel
    indices in ``[0, num_pixels)``, the points they belong to, indices into ``depth``).
    Returns (pixels drawn, in increasing order; the nearest point of each, of equally near
    points the lowest index).  Memory is that of one batch, not of all of them."""
    return nearest_fragments(lambda: ((pixels, which, depth[which]) for pixels, which in batches()),
                             num_pixels, len(depth))


def nearest_fragments(batches, num_pixels: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`zbuffer` for fragments with depths of their own: ``batches()`` (called twice,
    yielding the same both times) yields triples (flat pixel indices, the items in ``[0,
    count)`` they belong to, their depths).  Returns (pixels drawn, the item of each: the
    nearest, of equally near ones the lowest)."""
    nearest = np.full(num_pixels, np.inf)
    for pixels, which, z in batches():
        np.minimum.at(nearest, pixels, z)
    first = np.full(num_pixels, count)
    for pixels, which, z in batches():
        wins = z == nearest[pixels]
        np.minimum.at(first, pixels[wins], which[wins])
    drawn = np.nonzero(first < count)[0]
    return drawn, first[drawn]


def render_points(camera: Camera, points: np.ndarray, colors: np.ndarray, *, radius: int = 1,
                  background=BACKGROUND) -> np.ndarray:
    """HxWx3 uint8 RGB of ``points`` (N, 3) with ``colors`` (N, 3) uint8 seen by ``camera``.

    A point in front of the camera (depth > 0) covers the (2 radius + 1)^2 pixels around the
    pixel its centre falls in; where splats overlap the nearest point wins.
    """
    h, w = camera.height, camera.width
    image = np.empty((h, w, 3), np.uint8)
    image[:] = background
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) == 0:
        return image
    uv, z = camera.project(points)
    ok = np.isfinite(uv).all(axis=1) & (z > 0) & (np.abs(uv) < 1e9).all(axis=1)
    uv, z, colors = uv[ok], z[ok], np.asarray(colors, np.uint8).reshape(-1, 3)[ok]
    col = np.floor(uv[:, 0]).astype(np.int64)  # pixel (row r, col c) covers u in [c, c + 1)
    row = np.floor(uv[:, 1]).astype(np.int64)
    pixels, nearest = zbuffer(lambda: splats(row, col, h, w, radius), z, h * w)
    image.reshape(-1, 3)[pixels] = colors[nearest]
    return image


def splats(row: np.ndarray, col: np.ndarray, h: int, w: int, radius: int):
    """The batches of :func:`zbuffer` for square splats around pixels (row, col) of an h x w
    image: one per offset of the splat, the pixels inside the image."""
    for dr in range(-radius, radius + 1):
        for dc in range(-radius, radius + 1):
            r, c = row + dr, col + dc
            inside = np.nonzero((r >= 0) & (r < h) & (c >= 0) & (c < w))[0]
            yield r[inside] * w + c[inside], inside


def render_mesh(camera: Camera, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray, *,
                background=BACKGROUND) -> np.ndarray:
    """HxWx3 uint8 RGB of the mesh (``vertices`` (N, 3), ``triangles`` (T, 3) indices,
    vertex ``colors`` (N, 3) uint8) seen by ``camera``: module docstring.

    A pixel (row r, column c) is drawn when its centre (c + 0.5, r + 0.5) lies in a triangle
    (on its edge included); both sides of a triangle are drawn.  Triangles with a vertex
    behind the camera are left out (no clipping: the renders look at an object from outside).
    """
    h, w = camera.height, camera.width
    image = np.empty((h, w, 3), np.uint8)
    image[:] = background
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    triangles = np.asarray(triangles, np.int64).reshape(-1, 3)
    colors = np.asarray(colors, np.uint8).reshape(-1, 3)
    if len(vertices) == 0 or len(triangles) == 0:
        return image
    uv, z = camera.project(vertices)
    corner_uv, corner_z = uv[triangles], z[triangles]  # (T, 3, 2), (T, 3)
    keep = (corner_z > NEAR).all(axis=1) & np.isfinite(corner_uv).all(axis=(1, 2))
    keep &= (np.abs(corner_uv) < 1e7).all(axis=(1, 2))
    area = _edge(corner_uv[:, 0], corner_uv[:, 1], corner_uv[:, 2])
    keep &= np.abs(area) > 1e-12  # seen edge-on (or degenerate): covers no area
    tris = np.nonzero(keep)[0]
    if len(tris) == 0:
        return image
    corner_uv, corner_z, area = corner_uv[tris], corner_z[tris], area[tris]
    pixels, winner = nearest_fragments(lambda: _fragments(corner_uv, corner_z, area, h, w), h * w, len(tris))
    # the colour of each drawn pixel: its triangle's vertex colours, interpolated at the pixel
    # centre (perspective-correct), times the triangle's shade
    centre = np.stack([pixels % w + 0.5, pixels // w + 0.5], axis=1)
    weights = _perspective_weights(corner_uv[winner], corner_z[winner], area[winner], centre)
    corner_rgb = colors[triangles[tris[winner]]].astype(np.float64)  # (P, 3 corners, 3)
    rgb = np.einsum("pk,pkc->pc", weights, corner_rgb)
    rgb *= shading(camera, vertices[triangles[tris]])[winner, None]
    image.reshape(-1, 3)[pixels] = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
    return image


def shading(camera: Camera, corners: np.ndarray) -> np.ndarray:
    """(T,) brightness of triangles ``corners`` (T, 3, 3) lit from the camera centre:
    ``AMBIENT + (1 - AMBIENT) |cos|`` of the angle between the normal and the ray to the
    triangle's centroid."""
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    ray = corners.mean(axis=1) - camera.center
    cos = np.abs(np.einsum("ij,ij->i", normal, ray))
    cos /= np.maximum(np.linalg.norm(normal, axis=1) * np.linalg.norm(ray, axis=1), 1e-300)
    return AMBIENT + (1 - AMBIENT) * np.minimum(cos, 1.0)


def _edge(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Twice the signed area of the triangle (a, b, p), points (..., 2): positive when p lies
    to the left of a -> b."""
    return (b[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (p[..., 0] - a[..., 0])


def _screen_weights(corner_uv: np.ndarray, area: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(P, 3) barycentric weights in the image of the points ``q`` (P, 2) in the triangles
    ``corner_uv`` (P, 3, 2) of doubled signed ``area`` (P,); all >= 0 inside."""
    a, b, c = corner_uv[:, 0], corner_uv[:, 1], corner_uv[:, 2]
    return np.stack([_edge(b, c, q), _edge(c, a, q), _edge(a, b, q)], axis=1) / area[:, None]


def _perspective_weights(corner_uv, corner_z, area, q) -> np.ndarray:
    """(P, 3) barycentric weights in the world (perspective-correct) of the image points ``q``."""
    w = _screen_weights(corner_uv, area, q) / corner_z
    return w / w.sum(axis=1, keepdims=True)


def _fragments(corner_uv: np.ndarray, corner_z: np.ndarray, area: np.ndarray, h: int, w: int):
    """The batches of :func:`nearest_fragments` for the triangles: every pixel whose centre a
    triangle covers, with its depth (the depth is 1 / z interpolated in the image, exact for a
    plane); at most about :data:`FRAGMENTS` candidate pixels (a triangle's bounding box) per batch."""
    lo = np.ceil(corner_uv.min(axis=1) - 0.5).astype(np.int64)  # the first pixel whose centre may be in
    hi = np.floor(corner_uv.max(axis=1) - 0.5).astype(np.int64)
    lo, hi = np.maximum(lo, 0), np.minimum(hi, [w - 1, h - 1])
    size = np.maximum(hi - lo + 1, 0)  # (T, 2): columns, rows of the box inside the image
    count = size[:, 0] * size[:, 1]
    ends = np.cumsum(count)
    start = 0
    while start < len(count):
        stop = max(start + 1, int(np.searchsorted(ends, ends[start] - count[start] + FRAGMENTS, side="right")))
        yield _rasterized(np.arange(start, stop), corner_uv, corner_z, area, lo, size, count, w)
        start = stop


def _rasterized(tris, corner_uv, corner_z, area, lo, size, count, w):
    """(flat pixels, triangle of each, depth of each) of the pixels the triangles ``tris`` cover."""
    n = count[tris]
    tri = np.repeat(tris, n)
    local = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    col = lo[tri, 0] + local % size[tri, 0]
    row = lo[tri, 1] + local // size[tri, 0]
    q = np.stack([col + 0.5, row + 0.5], axis=1)
    weights = _screen_weights(corner_uv[tri], area[tri], q)
    inside = (weights >= 0).all(axis=1)
    tri, weights = tri[inside], weights[inside]
    depth = 1.0 / (weights / corner_z[tri]).sum(axis=1)
    return row[inside] * w + col[inside], tri, depth


def up_direction(cameras: list[Camera]) -> np.ndarray:
    """The world's up, unit, as COLMAP's model aligner guesses it: the normal of the plane the
    camera centres lie in (a ring, an orbit, a walk on flat ground), turned to the side the
    cameras' image up points to and away from where they look (they tend to look down); when
    the centres do not span a plane, the mean of the cameras' image up directions; +z when
    those cancel out."""
    if not cameras:
        return np.array([0.0, 0.0, 1.0])
    image_up = -np.mean([c.R[1] for c in cameras], axis=0)
    looking = np.mean([c.viewing_direction for c in cameras], axis=0)
    centres = np.array([c.center for c in cameras])
    if len(cameras) >= 3:
        _, sv, vt = np.linalg.svd(centres - centres.mean(axis=0), full_matrices=False)
        if sv[1] > 1e-9 and sv[2] < 0.5 * sv[1]:  # the centres span a plane
            normal = vt[2]
            return normal if normal @ image_up - normal @ looking >= 0 else -normal
    n = np.linalg.norm(image_up)
    return image_up / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])


def top_view(cameras: list[Camera], points: np.ndarray | None, colors: np.ndarray | None, *,
             size: int = 480, margin: int = 16) -> np.ndarray:
    """size x size RGB: the sparse points (3 x 3 splats of their colours; the highest of each
    pixel drawn) and the cameras (red dots, a line along each viewing direction) seen from above."""
    up = up_direction(cameras)
    a = np.cross(up, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(up, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    basis = np.stack([a, b])  # image x along a, image y along b
    centers = np.array([c.center for c in cameras]).reshape(-1, 3)
    pts = np.zeros((0, 3)) if points is None else np.asarray(points, np.float64).reshape(-1, 3)
    cols = np.full((len(pts), 3), 90, np.uint8) if colors is None else np.asarray(colors, np.uint8)
    both = np.concatenate([centers, robust_subset(pts)])
    flat = both @ basis.T
    lo, hi = flat.min(axis=0), flat.max(axis=0)
    scale = (size - 2 * margin) / max(float((hi - lo).max()), 1e-9)

    def to_pixel(x):
        p = (x @ basis.T - lo) * scale + margin
        return p + ((size - 2 * margin) - (hi - lo) * scale) / 2  # centred

    image = np.empty((size, size, 3), np.uint8)
    image[:] = BACKGROUND
    if len(pts):
        p = np.floor(to_pixel(pts)).astype(np.int64)
        pixels, nearest = zbuffer(lambda: splats(p[:, 1], p[:, 0], size, size, 1), -(pts @ up), size * size)
        image.reshape(-1, 3)[pixels] = cols[nearest]
    arrow = 0.06 * (size - 2 * margin) / scale
    for c, centre in zip(cameras, centers):
        p0 = to_pixel(centre[None])[0]
        p1 = to_pixel((centre + arrow * c.viewing_direction)[None])[0]
        cv2.line(image, tuple(int(round(x)) for x in p0), tuple(int(round(x)) for x in p1), (200, 0, 0), 1,
                 cv2.LINE_AA)
        cv2.circle(image, tuple(int(round(x)) for x in p0), 3, (220, 0, 0), -1, cv2.LINE_AA)
    return image


def robust_subset(points: np.ndarray) -> np.ndarray:
    """The points within the 1st to 99th percentile box (so a few far outliers do not shrink
    the picture to a dot)."""
    if len(points) < 20:
        return points
    lo, hi = np.percentile(points, [1, 99], axis=0)
    return points[((points >= lo) & (points <= hi)).all(axis=1)]


def render_camera(camera: Camera, long_side: int) -> Camera:
    """``camera`` for an image whose longer side is ``long_side`` (aspect kept)."""
    s = long_side / max(camera.width, camera.height)
    return camera.resized_to(max(1, round(camera.width * s)), max(1, round(camera.height * s)))


def thumbnail(image: np.ndarray, long_side: int) -> np.ndarray:
    """``image`` shrunk (area averaging) so that its longer side is ``long_side``; never enlarged."""
    h, w = image.shape[:2]
    s = long_side / max(h, w)
    if s >= 1:
        return image
    return cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
