"""Pictures of a reconstruction drawn with numpy: no OpenGL, so they work on a headless machine.

* :func:`render_points`: a cloud seen through a camera (the package's convention,
  :mod:`cider_pipeline.geometry`): every point projected, drawn as a square splat, the nearest
  point of each pixel kept (a z-buffer; of equally near points the first, every run alike).
* :func:`top_view`: the cameras and the sparse points from above, orthographic, "up" guessed
  from the cameras (:func:`up_direction`).
* :func:`thumbnail`: an image shrunk to a given longest side.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..geometry import Camera

BACKGROUND = (255, 255, 255)


def zbuffer(batches, depth: np.ndarray, num_pixels: int) -> tuple[np.ndarray, np.ndarray]:
    """The nearest point of each pixel.  ``batches()`` (called twice) yields pairs (flat pixel
    indices in ``[0, num_pixels)``, the points they belong to, indices into ``depth``).
    Returns (pixels drawn, in increasing order; the nearest point of each, of equally near
    points the lowest index).  Memory is that of one batch, not of all of them."""
    nearest = np.full(num_pixels, np.inf)
    for pixels, which in batches():
        np.minimum.at(nearest, pixels, depth[which])
    first = np.full(num_pixels, len(depth))
    for pixels, which in batches():
        wins = depth[which] == nearest[pixels]
        np.minimum.at(first, pixels[wins], which[wins])
    drawn = np.nonzero(first < len(depth))[0]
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
