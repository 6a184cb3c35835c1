"""The photos SfM reads: which files of the folder are used, and the copies COLMAP is given.

:func:`list_images` picks the usable photos (unreadable, tiny and duplicate ones are skipped
with a warning), :func:`prepare_photos` gives COLMAP upright 8-bit RGB copies of those it would
read differently from the other stages, and :func:`check_single_camera` checks that
``--single-camera`` photos share one size.
"""
from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import cv2

from ..io.images import IMAGE_EXTENSIONS, is_image_name, needs_normalising, read_image, write_normalised
from ..utils import CiderError
from ..workspace import image_size

logger = logging.getLogger("cider")

MIN_REGISTERED = 3  # SfM needs at least this many photos (and registered images)
MIN_IMAGE_SIDE = 64  # photos whose longer side is smaller are skipped
MAX_IMAGE_SIDE = 8000  # larger photos are shrunk to this for SfM (and so for the workspace)


def list_images(image_dir) -> tuple[list[str], list[dict]]:
    """Readable images at the top level of ``image_dir`` (sorted) and the skipped ones.

    Skipped with a warning (``{'name', 'reason'}``), as long as at least 3 images remain:
    files that cannot be decoded (corrupt, truncated, empty), broken symbolic links, images
    smaller than :data:`MIN_IMAGE_SIDE` pixels on their longer side, and a second file whose name
    differs from an earlier one only in case or extension (``IMG_1.JPG`` beside ``img_1.jpg``
    or ``img_1.png``: the same photo twice, or names that collide on case-insensitive disks).
    Subfolders are ignored with a warning; symbolic links to images are followed.
    """
    d = Path(image_dir)
    if not d.exists():
        raise CiderError(f"{d}: image folder does not exist")
    if not d.is_dir():
        raise CiderError(f"{d}: not a folder (pass the folder that holds the photos)")
    entries = sorted(d.iterdir(), key=lambda q: q.name)
    subdirs = [q.name for q in entries if q.is_dir()]
    candidates = [q.name for q in entries if is_image_name(q.name) and not q.is_dir()]
    if not candidates:
        exts = " ".join(sorted(IMAGE_EXTENSIONS))
        nested = [s for s in subdirs if any(is_image_name(f.name) for f in (d / s).iterdir())]
        hint = (f"; the photos seem to be in subfolders ({', '.join(nested[:3])}): pass one of them"
                if nested else "")
        raise CiderError(f"{d}: no images in this folder (looked for {exts} at its top level){hint}")
    for s in subdirs:
        logger.warning("ignoring the subfolder %s (cider reads the photos at the top level of %s only)",
                       d / s, d)
    good, bad = [], []
    seen: dict[str, str] = {}
    for name in candidates:
        path = d / name
        if not path.exists():
            bad.append({"name": name, "reason": f"{path}: broken symbolic link"})
            continue
        try:
            h, w = read_image(path).shape[:2]  # decoded, not its header's size: a damaged file is skipped
        except CiderError as e:
            bad.append({"name": name, "reason": str(e)})
            continue
        if max(w, h) < MIN_IMAGE_SIDE:
            bad.append({"name": name, "reason": f"{path}: too small ({w}x{h}); SfM and depth need "
                                                f"at least {MIN_IMAGE_SIDE} pixels on the longer side"})
            continue
        key = Path(name).stem.casefold()
        if key in seen:
            bad.append({"name": name, "reason": f"{path}: same name as {seen[key]} but for case or "
                                                "extension (the same photo twice?); rename it to keep both"})
            continue
        seen[key] = name
        good.append(name)
    if len(good) < MIN_REGISTERED:
        raise CiderError(f"{d}: only {len(good)} usable image(s) of {len(candidates)}; structure from "
                         f"motion needs at least {MIN_REGISTERED} overlapping photos")
    for b in bad:
        logger.warning("skipping %s", b["reason"])
    return good, bad


def prepare_photos(image_dir, dest, names, max_side: int | None = MAX_IMAGE_SIDE) -> dict[str, str]:
    """The photos as COLMAP must see them: ``dest/NAME`` for each of ``names``, same names.

    COLMAP's image reader ignores EXIF orientation and may convert CMYK, 16-bit, palette or
    grayscale files differently from :func:`~cider_pipeline.io.images.read_image`, which the
    depth and fusion stages use.  A photo that every reader decodes alike (see
    :func:`~cider_pipeline.io.images.needs_normalising`) is linked (or copied where links are
    not possible); any other is written as the upright 8-bit RGB image ``read_image`` gives,
    so SfM, depth and colours see the same pixels.  With ``max_side``, larger photos are
    shrunk to it (the workspace is then at that size).  Returns ``{name: why it was rewritten}``.
    """
    src, dest = Path(image_dir), Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    rewritten = {}
    for name in names:
        path = src / name
        w, h = image_size(path)
        why = needs_normalising(path)
        scale = 1.0
        if max_side is not None and max(w, h) > max_side:
            scale = max_side / max(w, h)
            why = ", ".join(filter(None, [why, f"{w}x{h} is larger than {max_side} pixels"]))
        if why is None:
            try:
                os.symlink(path.resolve(), dest / name)
            except OSError:
                shutil.copy2(path, dest / name)
            continue
        img = read_image(path)
        if scale < 1.0:
            size = (max(1, round(w * scale)), max(1, round(h * scale)))
            img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
            logger.warning("sfm: %s is %dx%d; shrunk to %dx%d (at most %d pixels a side)",
                           path, w, h, size[0], size[1], max_side)
        write_normalised(dest / name, img)
        rewritten[name] = why
    if rewritten:
        logger.info("sfm: %d photo(s) rewritten upright as 8-bit RGB for COLMAP: %s", len(rewritten),
                    ", ".join(f"{k} ({v})" for k, v in list(rewritten.items())[:5])
                    + (" ..." if len(rewritten) > 5 else ""))
    return rewritten


def check_single_camera(image_dir, names) -> None:
    """``--single-camera`` needs photos of one size: a clear error naming two that differ."""
    sizes = {}
    for name in names:
        sizes.setdefault(image_size(Path(image_dir) / name), name)
    if len(sizes) > 1:
        (s1, n1), (s2, n2) = list(sizes.items())[:2]
        raise CiderError(f"{Path(image_dir) / n2}: is {s2[0]}x{s2[1]} but {n1} is {s1[0]}x{s1[1]}; "
                         "--single-camera needs photos of one size (drop the flag for mixed sizes)")
