"""Point clouds as binary PLY: xyz float32, normals float32, rgb uint8.

What :func:`write_ply` writes (the layout of open3d's tensor writer, checked against open3d 0.20;
written directly with numpy, since importing open3d alone takes 1-3 s, more than fusing a small
scene)::

    ply
    format binary_little_endian 1.0
    comment Created by cider
    element vertex N
    property float x
    property float y
    property float z
    property float nx
    property float ny
    property float nz
    property uchar red
    property uchar green
    property uchar blue
    end_header
    <N records of 27 bytes>

This is what MeshLab, CloudCompare, COLMAP and the DTU/Tanks-and-Temples evaluation scripts
read.  An empty cloud has ``element vertex 0`` (still a valid PLY); :func:`read_ply` reads it
back as empty arrays.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..utils import CiderError, atomic_path

_EMPTY_HEADER = (
    "ply\n"
    "format binary_little_endian 1.0\n"
    "comment Created by cider\n"
    "element vertex 0\n"
    "property float x\nproperty float y\nproperty float z\n"
    "property float nx\nproperty float ny\nproperty float nz\n"
    "property uchar red\nproperty uchar green\nproperty uchar blue\n"
    "end_header\n"
)


def _as_n3(a, dtype, what: str, n: int | None) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2 or a.shape[1] != 3 or (n is not None and a.shape[0] != n):
        want = "(N, 3)" if n is None else f"({n}, 3)"
        raise ValueError(f"write_ply: {what} must have shape {want}, got {a.shape}")
    return np.ascontiguousarray(a, dtype=dtype)


def write_ply(path, points, colors=None, normals=None) -> None:
    """Write a binary little-endian PLY atomically (temporary ``.ply`` beside it, then rename).

    ``points`` (N, 3) are stored as float32, ``normals`` (N, 3) as float32 (zeros when None),
    ``colors`` (N, 3) as uint8 RGB (given as uint8; mid grey when None).  Colours are never
    rescaled: uint8 in, the same uint8 in the file.
    """
    points = _as_n3(points, np.float32, "points", None)
    n = points.shape[0]
    if colors is None:
        colors = np.full((n, 3), 128, np.uint8)
    elif np.asarray(colors).dtype != np.uint8:
        raise ValueError(f"write_ply: colors must be uint8, got {np.asarray(colors).dtype}")
    colors = _as_n3(colors, np.uint8, "colors", n)
    normals = np.zeros((n, 3), np.float32) if normals is None else _as_n3(normals, np.float32, "normals", n)

    write_ply_chunks(path, n, [(points, colors, normals)])


_RECORD = np.dtype([("p", "<f4", 3), ("n", "<f4", 3), ("c", "u1", 3)])


def write_ply_chunks(path, n: int, chunks) -> None:
    """:func:`write_ply` of a cloud given in pieces: ``chunks`` yields ``(points, colors,
    normals)`` (float32, uint8, float32, each (k, 3)), ``n`` points in all (checked), written as
    they come, so that the cloud need not be in memory at once.  The same bytes as
    :func:`write_ply` of the concatenation."""
    path = Path(path)
    written = 0
    with atomic_path(path, suffix=".ply") as tmp:
        with open(tmp, "wb") as f:
            f.write(_EMPTY_HEADER.replace("element vertex 0", f"element vertex {n}").encode("ascii"))
            for points, colors, normals in chunks:
                rec = np.empty(len(points), dtype=_RECORD)
                rec["p"], rec["n"], rec["c"] = points, normals, colors
                f.write(rec.tobytes())
                written += len(points)
            if written != n:
                raise ValueError(f"write_ply_chunks: {written} points given, {n} declared")


def _vertex_count(path: Path) -> int | None:
    """Number of vertices declared in a PLY header, or None if it is not a PLY file."""
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError as e:
        raise CiderError(f"{path}: cannot read ({e.strerror})") from None
    if not head.startswith(b"ply"):
        return None
    m = re.search(rb"element vertex (\d+)", head)
    return int(m.group(1)) if m else None


def read_ply(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a PLY point cloud: ``(points (N,3) float32, colors (N,3) uint8, normals (N,3) float32)``.

    Missing colours come back as zeros, missing normals as zeros.  Raises CiderError for a
    missing or unreadable file.
    """
    import open3d as o3d  # here: open3d takes a second to import, and only reading needs it

    path = Path(path)
    if not path.is_file():
        raise CiderError(f"{path}: no such PLY file")
    count = _vertex_count(path)
    if count is None:
        raise CiderError(f"{path}: not a PLY file")
    if count == 0:
        z = np.zeros((0, 3), np.float32)
        return z, np.zeros((0, 3), np.uint8), z.copy()
    pc = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pc.point or len(pc.point.positions) == 0:
        raise CiderError(f"{path}: cannot read PLY (no vertices read, {count} declared)")
    points = pc.point.positions.numpy().astype(np.float32)
    n = points.shape[0]
    if "colors" in pc.point:
        c = pc.point.colors.numpy()
        if c.dtype != np.uint8:  # float colours in [0, 1] from other writers
            c = np.clip(np.round(c.astype(np.float64) * 255), 0, 255).astype(np.uint8)
        colors = c
    else:
        colors = np.zeros((n, 3), np.uint8)
    normals = (pc.point.normals.numpy().astype(np.float32) if "normals" in pc.point
               else np.zeros((n, 3), np.float32))
    return points, colors, normals
