"""The camera tags of a photo's EXIF: make, model, focal length, and what turns it into pixels.

:func:`read_camera_exif` reads the TIFF structure of a JPEG's APP1 ``Exif`` segment (or a
PNG's ``eXIf`` chunk) itself (opencv does not expose EXIF and Pillow is not a dependency):
IFD0's Make and Model, and the Exif IFD's FocalLength, FocalLengthIn35mmFilm,
FocalPlaneXResolution / ResolutionUnit and PixelXDimension.  :func:`focal_pixels` turns
them into a focal length in pixels for an image of a given size: from the sensor's pixel pitch
where the focal-plane resolution is given, else from the 35 mm-equivalent focal length (on the
diagonal, as CIPA DC-008 defines it), else None.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

_MAKE, _MODEL, _EXIF_IFD = 0x010F, 0x0110, 0x8769
_FOCAL, _FOCAL_35MM = 0x920A, 0xA405
_PLANE_X_RES, _PLANE_UNIT, _PIXEL_X = 0xA20E, 0xA210, 0xA002
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # FocalPlaneResolutionUnit: inch, cm, mm, um
_TYPE_SIZE = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 7: 1, 9: 4, 10: 8}
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)


@dataclass(frozen=True)
class CameraExif:
    """What a photo's EXIF says about its camera (None: not given)."""

    make: str | None = None
    model: str | None = None
    focal_mm: float | None = None
    focal_35mm: float | None = None
    plane_x_res_per_mm: float | None = None  # sensor pixels per mm along the stored image's width
    pixel_x_dimension: int | None = None  # the width the focal-plane resolution refers to
    orientation: int = 1


def read_camera_exif(path) -> CameraExif:
    """The camera tags of ``path`` (a JPEG or PNG); an empty :class:`CameraExif` when it has
    none or they cannot be read (a damaged EXIF is no error: the photo is still a photo)."""
    try:
        with open(Path(path), "rb") as f:
            head = f.read(1 << 18)
        tiff = _jpeg_exif(head) if head[:2] == b"\xff\xd8" else _png_exif(head)
        return _parse_tiff(tiff) if tiff else CameraExif()
    except (OSError, ValueError, struct.error, IndexError):
        return CameraExif()


def focal_pixels(exif: CameraExif, photo_size: tuple[int, int],
                 size: tuple[int, int] | None = None) -> tuple[float | None, str]:
    """(focal length in pixels, how it was found) of the photo read upright at ``size``
    (default: its own upright size ``photo_size``, both (width, height)).

    ``'exif sensor'``: FocalLength with the sensor's pixel pitch (the focal-plane resolution,
    for the width PixelXDimension, else the stored width); ``'exif 35mm'``: the 35 mm-equivalent
    focal length over the image diagonal; ``(None, 'none')`` without either.  A value outside
    0.3-20 x the longer side (a tag that does not fit the image) is passed over.
    """
    w, h = size or photo_size
    long_side = max(w, h)
    candidates = []
    if exif.focal_mm and exif.plane_x_res_per_mm:
        stored_width = photo_size[0] if exif.orientation <= 4 else photo_size[1]  # 5-8: rotated 90 deg
        ref = exif.pixel_x_dimension or stored_width
        f_photo = exif.focal_mm * exif.plane_x_res_per_mm * stored_width / ref
        candidates.append((f_photo * long_side / max(photo_size), "exif sensor"))
    if exif.focal_35mm:
        candidates.append((exif.focal_35mm * math.hypot(w, h) / FULL_FRAME_DIAGONAL_MM, "exif 35mm"))
    for f, how in candidates:
        if 0.3 * long_side <= f <= 20 * long_side:
            return float(f), how
    return None, "none"


# --- containers ------------------------------------------------------------------------------------

def _jpeg_exif(data: bytes) -> bytes | None:
    i = 2
    while i + 4 <= len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        if marker in (0xDA, 0xD9):
            return None
        seg_len = int.from_bytes(data[i + 2:i + 4], "big")
        seg = data[i + 4:i + 2 + seg_len]
        if marker == 0xE1 and seg.startswith(b"Exif\0\0"):
            return seg[6:]
        i += 2 + seg_len
    return None


def _png_exif(data: bytes) -> bytes | None:
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    i = 8
    while i + 8 <= len(data):
        n, kind = int.from_bytes(data[i:i + 4], "big"), data[i + 4:i + 8]
        if kind == b"eXIf":
            return data[i + 8:i + 8 + n]
        if kind in (b"IDAT", b"IEND"):
            return None
        i += 12 + n
    return None


# --- TIFF ------------------------------------------------------------------------------------------

def _parse_tiff(tiff: bytes) -> CameraExif:
    if tiff[:2] not in (b"II", b"MM"):
        return CameraExif()
    bo = "<" if tiff[:2] == b"II" else ">"
    ifd0 = _read_ifd(tiff, bo, struct.unpack(bo + "I", tiff[4:8])[0])
    exif = _read_ifd(tiff, bo, ifd0[_EXIF_IFD][0]) if _EXIF_IFD in ifd0 and ifd0[_EXIF_IFD] else {}

    def text(tags, tag):
        v = tags.get(tag)
        return v.strip() or None if isinstance(v, str) else None

    def number(tags, tag):
        v = tags.get(tag)
        if isinstance(v, tuple) and v and v[0] is not None and v[0] > 0:
            return float(v[0])
        return None

    unit = _UNIT_MM.get(int(number(exif, _PLANE_UNIT) or 2))
    x_res = number(exif, _PLANE_X_RES)
    pixel_x = number(exif, _PIXEL_X)
    orientation = number(ifd0, 0x0112)
    return CameraExif(make=text(ifd0, _MAKE), model=text(ifd0, _MODEL), focal_mm=number(exif, _FOCAL),
                      focal_35mm=number(exif, _FOCAL_35MM),
                      plane_x_res_per_mm=x_res / unit if x_res and unit else None,
                      pixel_x_dimension=int(pixel_x) if pixel_x else None,
                      orientation=int(orientation) if orientation else 1)


def _read_ifd(tiff: bytes, bo: str, offset: int) -> dict:
    """``{tag: value}`` of the IFD at ``offset``: ASCII as str, numbers as tuples (rationals
    as floats, None for a zero denominator)."""
    (count,) = struct.unpack(bo + "H", tiff[offset:offset + 2])
    tags = {}
    for k in range(count):
        e = offset + 2 + 12 * k
        tag, typ, n = struct.unpack(bo + "HHI", tiff[e:e + 8])
        size = _TYPE_SIZE.get(typ)
        if size is None:
            continue
        at = e + 8 if size * n <= 4 else struct.unpack(bo + "I", tiff[e + 8:e + 12])[0]  # inline or offset
        raw = tiff[at:at + size * n]
        if len(raw) < size * n:
            continue
        if typ == 2:
            tags[tag] = raw[:n].split(b"\0")[0].decode("latin-1")
        elif typ in (5, 10):
            vals = struct.unpack(bo + ("I" if typ == 5 else "i") * (2 * n), raw)
            tags[tag] = tuple(a / b if b else None for a, b in zip(vals[::2], vals[1::2]))
        else:
            fmt = {1: "B", 3: "H", 4: "I", 7: "B", 9: "i"}[typ]
            tags[tag] = struct.unpack(bo + fmt * n, raw)
    return tags
