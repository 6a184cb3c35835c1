"""Images resampled onto a depth map's pixel grid: a view's colours and its object mask.

A depth map is smaller than its photo and may be cropped (its camera is the image camera
resized, its principal point shifted): :func:`colors_at_depth_resolution` maps any per-pixel
image onto that grid.  ``cider depth`` writes each view's colours this way
(``depth/NNNNNNNN_color.png``); ``cider fuse`` colours its points with them
(:func:`colors_of_view`: the colour map, or the photo decoded, a JPEG reduced where the depth
resolution allows, :func:`jpeg_reduction`) and keeps only the depth pixels wholly inside an
object mask (:func:`find_masks` matches the mask files to the images, :func:`read_mask` puts a
mask on the depth grid).
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from .geometry import Camera
from .io.images import is_image_name, read_image
from .utils import CiderError

logger = logging.getLogger("cider")


def colors_at_depth_resolution(image: np.ndarray, image_cam: Camera, depth_cam: Camera) -> np.ndarray:
    """The image resampled onto the depth map's pixel grid (HxWx3 uint8, or any HxW(xC) array).

    A plain resize (``cv2.INTER_AREA``) when the depth camera is the image camera resized; when
    the depth map is also cropped (its principal point shifted), the resized image is shifted
    to match (the pose is assumed shared).
    """
    Hd, Wd = depth_cam.height, depth_cam.width
    Hi, Wi = image.shape[:2]
    sx = depth_cam.K[0, 0] / image_cam.K[0, 0]
    sy = depth_cam.K[1, 1] / image_cam.K[1, 1]
    Wr, Hr = max(int(round(Wi * sx)), 1), max(int(round(Hi * sy)), 1)
    resized = image if (Wr, Hr) == (Wi, Hi) else cv2.resize(image, (Wr, Hr), interpolation=cv2.INTER_AREA)
    ax, ay = Wr / Wi, Hr / Hi  # the scale the resize really applied
    # depth pixel coordinate u_d = sx * u_i + ox (pixel corners at integers, see geometry.py)
    ox = depth_cam.K[0, 2] - sx * image_cam.K[0, 2]
    oy = depth_cam.K[1, 2] - sy * image_cam.K[1, 2]
    if (Wr, Hr) == (Wd, Hd) and abs(ox) < 1e-2 and abs(oy) < 1e-2:
        return np.ascontiguousarray(resized)
    # u_d = (sx / ax) u_r + ox, in OpenCV's centre-at-integer coordinates (u - 0.5)
    mx, my = sx / ax, sy / ay
    M = np.array([[mx, 0.0, ox + 0.5 * mx - 0.5], [0.0, my, oy + 0.5 * my - 0.5]])
    return cv2.warpAffine(resized, M, (Wd, Hd), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def colors_of_view(path, image_cam: Camera, depth_cam: Camera, color_map=None) -> np.ndarray:
    """A view's colours at the depth resolution (:func:`colors_at_depth_resolution`).

    ``color_map``: the colour map ``cider depth`` wrote (``depth/NNNNNNNN_color.png``), used
    when it exists, is not older than the image and has the depth map's size (no photo to
    decode).  Otherwise the image is decoded, a JPEG reduced where the depth resolution allows
    (:func:`jpeg_reduction`): libjpeg's scaled decoding instead of decoding whole and averaging,
    within 8 grey levels of it, mean < 0.5 (``tests/test_raster.py``)."""
    if color_map is not None:
        try:
            cm = Path(color_map)
            if cm.exists() and cm.stat().st_mtime_ns >= Path(path).stat().st_mtime_ns:
                colors = read_image(cm)
                if colors.shape[:2] == (depth_cam.height, depth_cam.width):
                    return colors
                logger.warning("%s: size %dx%d is not the depth map's; colours from the image", cm,
                               colors.shape[1], colors.shape[0])
        except (OSError, CiderError):
            logger.warning("%s: unreadable; colours from the image", color_map)
    f = jpeg_reduction(path, image_cam, depth_cam)
    cam = image_cam if f == 1 else image_cam.resized_to(image_cam.width // f, image_cam.height // f)
    return colors_at_depth_resolution(read_image(path, reduce=f), cam, depth_cam)


def jpeg_reduction(path, image_cam: Camera, depth_cam: Camera) -> int:
    """The largest factor (8, 4, 2; else 1) by which a JPEG can be decoded reduced
    (:func:`~cider_pipeline.io.images.read_image`) for colours at the depth resolution: one
    dividing both the image size and the integer scale from the image to the depth map (so the
    reduced image is the image scaled by exactly 1/factor and what remains is a whole-pixel
    average, as decoding whole does)."""
    if Path(path).suffix.lower() not in (".jpg", ".jpeg"):
        return 1
    scale = [image_cam.K[i, i] / depth_cam.K[i, i] for i in (0, 1)]
    if any(abs(s - round(s)) > 1e-6 for s in scale):
        return 1
    for f in (8, 4, 2):
        if (image_cam.width % f == 0 and image_cam.height % f == 0
                and all(round(s) % f == 0 for s in scale)):
            return f
    return 1


def find_masks(mask_dir, names: Sequence[str]) -> dict[str, Path]:
    """The mask file of each image name in ``mask_dir``.

    Matched by the same file name, else the same stem with any image extension (``a.jpg`` ->
    ``a.png``), else a numeric stem of the same value (DTU: ``000.png`` for ``000000.png``).
    Names without a mask are left out; an ambiguous match is an error.
    """
    mask_dir = Path(mask_dir)
    if not mask_dir.is_dir():
        raise CiderError(f"{mask_dir}: mask folder does not exist")
    files = sorted(p for p in mask_dir.iterdir() if p.is_file() and is_image_name(p.name))
    if not files:
        raise CiderError(f"{mask_dir}: no mask images")
    by_name = {p.name: p for p in files}
    by_stem: dict[str, list[Path]] = {}
    by_number: dict[int, list[Path]] = {}
    for p in files:
        by_stem.setdefault(p.stem, []).append(p)
        if p.stem.isdigit():
            by_number.setdefault(int(p.stem), []).append(p)
    out = {}
    for n in names:
        stem = Path(n).stem
        cands = ([by_name[n]] if n in by_name else by_stem.get(stem)
                 or (by_number.get(int(stem)) if stem.isdigit() else None) or [])
        if len(cands) > 1:
            raise CiderError(f"{mask_dir}: several masks match image {n} ({', '.join(p.name for p in cands)})")
        if cands:
            out[n] = cands[0]
    return out


def read_mask(path, image_cam: Camera, depth_cam: Camera) -> np.ndarray:
    """A mask file as bool on the depth map's pixel grid (grey level >= 128 is object).

    The mask is taken at the image's size (resized if it has another), then resampled onto the
    depth grid like the colours (:func:`colors_at_depth_resolution`); a depth pixel is kept only
    when its whole footprint is object (area average >= 0.999): a depth pixel that straddles the
    silhouette mixes object and background depth, and fused it lands outside the object in
    other views (docs/BENCHMARKS.md, "Masks and the visual hull").
    """
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise CiderError(f"{path}: not a readable mask image")
    m = (m >= 128).astype(np.float32)
    if m.shape != (image_cam.height, image_cam.width):
        m = cv2.resize(m, (image_cam.width, image_cam.height), interpolation=cv2.INTER_NEAREST)
    return colors_at_depth_resolution(m, image_cam, depth_cam) >= 0.999
