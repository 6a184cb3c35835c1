"""Reading photos: any common format, EXIF orientation applied, 8-bit RGB out."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..utils import CiderError, atomic_path

IMAGE_EXTENSIONS = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp", ".ppm", ".pgm"}


def is_image_name(path) -> bool:
    return Path(path).suffix.lower() in IMAGE_EXTENSIONS


_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}


def read_image(path, reduce: int = 1) -> np.ndarray:
    """Read an image as HxWx3 uint8 RGB, upright (EXIF orientation applied).

    Grayscale, RGBA, palette and 16-bit files are converted.  Raises CiderError naming the
    file when it cannot be decoded.  ``reduce`` (2, 4 or 8; JPEG only, whose decoder scales
    in the DCT, much faster than decoding whole and resizing): the image at 1/reduce of its
    size, ``ceil(W / reduce)`` x ``ceil(H / reduce)``.
    """
    path = Path(path)
    try:
        buf = np.fromfile(str(path), dtype=np.uint8)
    except OSError as e:
        raise CiderError(f"{path}: cannot read ({e.strerror})") from None
    if buf.size == 0:
        raise CiderError(f"{path}: empty file")
    if reduce != 1 and buf[:2].tobytes() != b"\xff\xd8":
        raise ValueError(f"read_image: reduce={reduce} is for JPEG files only ({path})")
    img = cv2.imdecode(buf, _REDUCED[reduce])  # applies EXIF orientation, drops alpha
    if img is None:
        raise CiderError(f"{path}: not a readable image (corrupt or unsupported format)")
    if img.dtype != np.uint8:
        img = (img.astype(np.float32) / np.iinfo(img.dtype).max * 255 + 0.5).astype(np.uint8)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def write_image(path, rgb: np.ndarray) -> None:
    """Write an RGB (or single-channel) uint8 image atomically; format from the extension."""
    arr = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), arr):
            raise CiderError(f"{path}: cannot write image")


# --- what COLMAP reads as we do ----------------------------------------------------------------

def _jpeg_header(data: bytes) -> tuple[int | None, int | None, int, tuple[int, int] | None]:
    """(components, sample precision, EXIF orientation, (width, height) as stored) from a
    JPEG's markers (None if not found)."""
    comps = precision = size = None
    orientation = 1
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            break
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seg_len = int.from_bytes(data[i + 2:i + 4], "big")
        seg = data[i + 4:i + 2 + seg_len]
        if marker == 0xE1 and seg.startswith(b"Exif\0\0"):
            orientation = _exif_orientation(seg[6:]) or 1
        elif marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            if len(seg) >= 6:
                precision, comps = seg[0], seg[5]
                size = int.from_bytes(seg[3:5], "big"), int.from_bytes(seg[1:3], "big")
            break
        elif marker in (0xDA, 0xD9):
            break
        i += 2 + seg_len
    return comps, precision, orientation, size


def _exif_orientation(tiff: bytes) -> int | None:
    if len(tiff) < 8 or tiff[:2] not in (b"II", b"MM"):
        return None
    bo = "little" if tiff[:2] == b"II" else "big"
    ifd = int.from_bytes(tiff[4:8], bo)
    if ifd + 2 > len(tiff):
        return None
    for k in range(int.from_bytes(tiff[ifd:ifd + 2], bo)):
        e = ifd + 2 + 12 * k
        if e + 12 > len(tiff):
            return None
        if int.from_bytes(tiff[e:e + 2], bo) == 0x0112:
            return int.from_bytes(tiff[e + 8:e + 10], bo)
    return None


def _png_header(data: bytes) -> tuple[int | None, int | None, bool, tuple[int, int] | None]:
    """(bit depth, colour type, has an eXIf chunk, (width, height)) of a PNG."""
    if len(data) < 33 or data[12:16] != b"IHDR":
        return None, None, False, None
    depth, ctype = data[24], data[25]
    size = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    i, exif = 8, False
    while i + 8 <= len(data):
        n, kind = int.from_bytes(data[i:i + 4], "big"), data[i + 4:i + 8]
        if kind == b"eXIf":
            exif = True
        if kind in (b"IDAT", b"IEND"):
            break
        i += 12 + n
    return depth, ctype, exif, size


def needs_normalising(path) -> str | None:
    """Why COLMAP might read ``path`` differently from :func:`read_image` (None: it reads it the same).

    Only two kinds of file are read alike by every decoder: baseline 8-bit, 3-component JPEGs
    without an EXIF orientation (or with orientation 1), and 8-bit RGB PNGs without an EXIF
    chunk.  Everything else (an EXIF rotation, which COLMAP ignores, CMYK or grayscale JPEG,
    16-bit, grayscale, RGBA or palette PNG, other formats) gets a normalised copy for SfM.
    """
    return _inspect(path)[0]


def plain_image_size(path) -> tuple[int, int] | None:
    """(width, height) of a plain file (one :func:`needs_normalising` passes) from its header,
    without decoding it: what :func:`read_image` returns for it.  None for any other file."""
    why, size = _inspect(path)
    return size if why is None else None


def _inspect(path) -> tuple[str | None, tuple[int, int] | None]:
    """(:func:`needs_normalising`'s answer, the size in the header or None)."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(1 << 18)  # the frame header follows EXIF (with its thumbnail, up to 64 KiB)
    if head[:2] == b"\xff\xd8":
        comps, precision, orientation, size = _jpeg_header(head)
        if orientation != 1:
            return f"EXIF orientation {orientation}", size
        if comps != 3:
            return {1: "grayscale JPEG", 4: "CMYK JPEG"}.get(comps, f"JPEG with {comps} components"), size
        if precision != 8:
            return f"{precision}-bit JPEG", size
        return None, size
    if head[:8] == b"\x89PNG\r\n\x1a\n":
        depth, ctype, exif, size = _png_header(head)
        if exif:
            return "EXIF chunk in a PNG", size
        if depth != 8:
            return f"{depth}-bit PNG", size
        if ctype != 2:
            return {0: "grayscale PNG", 3: "palette PNG", 4: "grayscale+alpha PNG", 6: "RGBA PNG"}.get(
                ctype, f"PNG colour type {ctype}"), size
        return None, size
    return f"{path.suffix or 'unknown'} format", None


def write_normalised(path, rgb: np.ndarray) -> None:
    """Write an upright 8-bit RGB image atomically in the format of ``path``'s extension,
    losslessly where the format allows it (JPEG at quality 100; PGM as grayscale)."""
    path = Path(path)
    ext = path.suffix.lower()
    params: list[int] = []
    if ext in (".jpg", ".jpeg"):
        params = [cv2.IMWRITE_JPEG_QUALITY, 100]
    elif ext == ".webp":
        params = [cv2.IMWRITE_WEBP_QUALITY, 101]  # > 100: lossless
    arr = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY if ext == ".pgm" else cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(ext if ext in IMAGE_EXTENSIONS else ".png", arr, params)
    if not ok:
        raise CiderError(f"{path}: cannot encode image")
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())
