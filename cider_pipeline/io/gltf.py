"""A coloured triangle mesh as binary glTF 2.0 (``.glb``), written with numpy.

One mesh of one triangle primitive: ``POSITION`` and ``NORMAL`` (float32), ``COLOR_0``
(float32 RGB, linear as glTF defines it: the sRGB colours given are converted) and uint32
indices, in the GLB's binary chunk.  (open3d's own GLB writer puts the data in a base64 string
of the JSON chunk, which its own reader, assimp, does not read back.)
"""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from ..utils import atomic_path

_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_FLOAT, _UNSIGNED_INT = 5126, 5125


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB values in [0, 1] to linear ones (the sRGB transfer function inverted)."""
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def write_glb(path, vertices, triangles, colors, normals) -> None:
    """Write ``path`` atomically: ``vertices`` (N, 3), ``triangles`` (M, 3) vertex indices,
    ``colors`` (N, 3) uint8 sRGB, ``normals`` (N, 3)."""
    vertices = np.ascontiguousarray(vertices, np.float32)
    arrays = [vertices, np.ascontiguousarray(normals, np.float32),
              srgb_to_linear(np.asarray(colors) / 255.0).astype(np.float32),
              np.ascontiguousarray(triangles, np.uint32).ravel()]
    views, offset = [], 0
    for a, target in zip(arrays, (_ARRAY_BUFFER,) * 3 + (_ELEMENT_ARRAY_BUFFER,)):
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": a.nbytes, "target": target})
        offset += a.nbytes  # every array is of 4-byte values: the next one stays aligned
    n = len(vertices)
    accessors = [
        {"bufferView": 0, "componentType": _FLOAT, "count": n, "type": "VEC3",
         "min": vertices.min(axis=0).tolist(), "max": vertices.max(axis=0).tolist()},
        {"bufferView": 1, "componentType": _FLOAT, "count": n, "type": "VEC3"},
        {"bufferView": 2, "componentType": _FLOAT, "count": n, "type": "VEC3"},
        {"bufferView": 3, "componentType": _UNSIGNED_INT, "count": int(arrays[3].size), "type": "SCALAR"},
    ]
    doc = {"asset": {"version": "2.0", "generator": "cider"}, "scene": 0, "scenes": [{"nodes": [0]}],
           "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1, "COLOR_0": 2},
                                       "indices": 3, "mode": 4}]}],
           "buffers": [{"byteLength": offset}], "bufferViews": views, "accessors": accessors}
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    total = 12 + 8 + len(text) + 8 + offset
    with atomic_path(Path(path)) as tmp, open(tmp, "wb") as f:
        f.write(struct.pack("<4sII", b"glTF", 2, total))
        f.write(struct.pack("<I4s", len(text), b"JSON") + text)
        f.write(struct.pack("<I4s", offset, b"BIN\0"))
        for a in arrays:
            f.write(a.tobytes())
