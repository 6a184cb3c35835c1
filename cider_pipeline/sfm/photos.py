"""The photos SfM reads: which files of the folder are used, and the copies COLMAP is given.

:func:`list_images` picks the usable photos (unreadable, tiny and same-named ones are skipped
with a warning), :func:`skip_duplicates` drops byte-identical and near-identical copies before
SfM, :func:`prepare_photos` gives COLMAP upright 8-bit RGB copies of those it would read
differently from the other stages, :func:`check_single_camera` checks that ``--single-camera``
photos share one size, and :func:`camera_groups` says which photos share a camera.
"""
from __future__ import annotations

import hashlib
import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..io.exif import focal_pixels, read_camera_exif
from ..io.images import IMAGE_EXTENSIONS, is_image_name, needs_normalising, read_image, write_normalised
from ..utils import CiderError
from ..workspace import image_size

logger = logging.getLogger("cider")

MIN_REGISTERED = 3  # SfM needs at least this many photos (and registered images)
MIN_IMAGE_SIDE = 64  # photos whose longer side is smaller are skipped
MAX_IMAGE_SIDE = 8000  # larger photos are shrunk to this for SfM (and so for the workspace)

#: Near-duplicates: photos whose grey thumbnails (:data:`THUMBNAIL_SIDE` pixels square, area
#: averaged) differ by less than this mean absolute difference (of 255), at the same aspect
#: ratio.  A re-encoded or resized copy of a photo differs by under 1; neighbouring views of
#: the shared sets by 6 or more (docs/BENCHMARKS.md, "SfM registration").
NEAR_DUPLICATE_MAD = 2.0
THUMBNAIL_SIDE = 32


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
        raise CiderError(f"{d}: not a folder or a video (pass the folder that holds the photos, or a video file)")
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


def skip_duplicates(image_dir, names) -> tuple[list[str], list[dict]]:
    """The photos ``names`` of ``image_dir`` without duplicates, and the skipped ones.

    A photo is skipped with a warning naming it and the earlier photo (in name order) it
    repeats (``{'name', 'reason', 'duplicate_of'}``) when its bytes are those of an earlier one
    (a content hash), or when it is nearly identical to one: the same aspect ratio and grey
    thumbnails within :data:`NEAR_DUPLICATE_MAD` (a second shot of the same view, or a
    re-encoded copy; it adds no parallax, only a degenerate pair).  An error when fewer than
    :data:`MIN_REGISTERED` remain.
    """
    d = Path(image_dir)
    kept, skipped = [], []
    by_hash: dict[str, str] = {}
    thumbs, aspects = np.zeros((len(names), THUMBNAIL_SIDE ** 2), np.float32), np.zeros(len(names))
    for name in names:
        path = d / name
        digest = hashlib.blake2b(path.read_bytes(), digest_size=16).hexdigest()
        if digest in by_hash:
            skipped.append({"name": name, "duplicate_of": by_hash[digest],
                            "reason": f"{path}: byte-identical to {by_hash[digest]} (the same photo twice)"})
            continue
        by_hash[digest] = name
        img = read_image(path)
        thumb = _thumbnail(img)
        aspect = img.shape[1] / img.shape[0]
        k = len(kept)
        mad = np.abs(thumbs[:k] - thumb).mean(axis=1)
        near = np.flatnonzero((mad < NEAR_DUPLICATE_MAD) & (np.abs(aspects[:k] / aspect - 1) < 0.01))
        if near.size:
            other = kept[near[np.argmin(mad[near])]]
            skipped.append({"name": name, "duplicate_of": other,
                            "reason": f"{path}: nearly identical to {other} (mean difference "
                                      f"{mad[near].min():.2f} of 255 between {THUMBNAIL_SIDE}x{THUMBNAIL_SIDE} "
                                      "grey thumbnails; the same view twice adds nothing to SfM)"})
            continue
        thumbs[k], aspects[k] = thumb, aspect
        kept.append(name)
    for b in skipped:
        logger.warning("skipping %s", b["reason"])
    if len(kept) < MIN_REGISTERED:
        raise CiderError(f"{d}: only {len(kept)} distinct image(s) of {len(names)} (the others are "
                         f"duplicates); structure from motion needs at least {MIN_REGISTERED} overlapping photos")
    return kept, skipped


def _thumbnail(rgb: np.ndarray) -> np.ndarray:
    """The photo's grey thumbnail, :data:`THUMBNAIL_SIDE` square, area-averaged, flattened."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    side = THUMBNAIL_SIDE
    return cv2.resize(grey, (side, side), interpolation=cv2.INTER_AREA).astype(np.float32).ravel()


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


#: Tiles of the contrast enhancement (:func:`enhance_contrast`): the image is split into this many
#: tiles a side, each with its own histogram equalisation (clipped), blended between tiles.
CLAHE_TILES = 8


def enhance_contrast(grey: np.ndarray, clip_limit: float, tiles: int = CLAHE_TILES) -> np.ndarray:
    """``grey`` (8-bit, one channel) with its local contrast raised: OpenCV's contrast-limited
    adaptive histogram equalisation (CLAHE) over ``tiles`` x ``tiles`` tiles, each tile's
    histogram clipped at ``clip_limit`` times its mean bin before equalising."""
    if grey.ndim != 2 or grey.dtype != np.uint8:
        raise ValueError("enhance_contrast: needs an 8-bit grey image")
    return cv2.createCLAHE(clipLimit=float(clip_limit), tileGridSize=(int(tiles), int(tiles))).apply(grey)


def write_contrast_copies(photo_dir, dest, names, clip_limit: float) -> Path:
    """``dest/NAME`` for each of ``names``: the grey photo of ``photo_dir`` (the copies COLMAP
    reads) with :func:`enhance_contrast`, at the same size and under the same name, for feature
    extraction only (the model, the undistortion and the workspace keep ``photo_dir``'s)."""
    src, dest = Path(photo_dir), Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    for name in names:
        grey = cv2.cvtColor(read_image(src / name), cv2.COLOR_RGB2GRAY)
        params = [cv2.IMWRITE_JPEG_QUALITY, 100] if Path(name).suffix.lower() in (".jpg", ".jpeg") else []
        if not cv2.imwrite(str(dest / name), enhance_contrast(grey, clip_limit), params):
            raise CiderError(f"{dest / name}: could not write the contrast-enhanced copy")
    return dest


def check_single_camera(image_dir, names) -> None:
    """``--single-camera`` needs photos of one size: a clear error naming two that differ."""
    sizes = {}
    for name in names:
        sizes.setdefault(image_size(Path(image_dir) / name), name)
    if len(sizes) > 1:
        (s1, n1), (s2, n2) = list(sizes.items())[:2]
        raise CiderError(f"{Path(image_dir) / n2}: is {s2[0]}x{s2[1]} but {n1} is {s1[0]}x{s1[1]}; "
                         "--single-camera needs photos of one size (drop the flag for mixed sizes)")


# --- cameras ---------------------------------------------------------------------------------------

@dataclass
class CameraGroup:
    """Photos that share one camera in SfM."""

    names: list[str]
    size: tuple[int, int]  # (width, height) of the photos as COLMAP reads them
    focal: float | None = None  # focal-length prior in pixels (None: COLMAP's, 1.2 x the longer side)
    focal_from: str = "none"  # how the prior was found (see cider_pipeline.io.exif.focal_pixels)

    def record(self) -> dict:
        return {"images": len(self.names), "size": list(self.size),
                "focal": None if self.focal is None else round(self.focal, 2), "focal_from": self.focal_from,
                "names": self.names[:3] + (["..."] if len(self.names) > 3 else [])}


CAMERA_GROUPINGS = ("single", "agree", "exif")


def camera_groups(image_dir, photo_dir, names, how: str) -> list[CameraGroup]:
    """The cameras of the photos ``names`` (``image_dir``: the originals, whose EXIF is read;
    ``photo_dir``: the copies COLMAP reads, whose sizes count).

    Each photo's key is its size with its EXIF make, model and focal length
    (:func:`~cider_pipeline.io.exif.read_camera_exif`), and its focal-length prior comes from
    EXIF (:func:`~cider_pipeline.io.exif.focal_pixels`) where it can.  ``how``:

    * ``exif`` (the first pass): photos with an EXIF focal length share a camera with those of
      the same key; any other photo has a camera of its own;
    * ``agree`` (the second pass): photos of the same key share a camera, photos without EXIF
      included (one camera per size);
    * ``single`` (``--single-camera``; one size, see :func:`check_single_camera`): one camera.

    A group's prior is its photos' median; without one, COLMAP's default.
    """
    if how not in CAMERA_GROUPINGS:
        raise ValueError(f"camera_groups: unknown grouping {how!r}")
    src, copies = Path(image_dir), Path(photo_dir)
    keys, focals = {}, {}
    for name in names:
        size = image_size(copies / name)
        exif = read_camera_exif(src / name)
        focals[name] = focal_pixels(exif, image_size(src / name), size)
        keys[name] = (size, exif.make, exif.model, exif.focal_mm, exif.focal_35mm)
    if how == "single":
        members = [list(names)]
    else:
        by_key: dict = {}
        for name in names:
            shared = how == "agree" or focals[name][0] is not None
            by_key.setdefault(keys[name] if shared else (name,), []).append(name)
        members = list(by_key.values())
    groups = []
    for group in members:
        priors = [focals[n] for n in group if focals[n][0] is not None]
        focal = float(np.median([f for f, _ in priors])) if len(priors) == len(group) else None
        groups.append(CameraGroup(group, keys[group[0]][0], focal, priors[0][1] if focal is not None else "none"))
    return groups
