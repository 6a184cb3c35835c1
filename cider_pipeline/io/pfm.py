"""Portable float maps (PFM), the depth format of MVSNet-family tools.

``write_pfm`` stores the map top row first in the file's bottom-up convention (scale < 0:
little-endian), so MVSNet's readers and ours agree.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..utils import CiderError, atomic_path


def write_pfm(path, data: np.ndarray) -> None:
    data = np.asarray(data, dtype=np.float32)
    if data.ndim == 3 and data.shape[2] == 3:
        header = b"PF"
    elif data.ndim == 2:
        header = b"Pf"
    else:
        raise ValueError(f"PFM needs an HxW or HxWx3 array, got shape {data.shape}")
    h, w = data.shape[:2]
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header + b"\n")
            f.write(f"{w} {h}\n".encode())
            f.write(b"-1\n")
            f.write(np.ascontiguousarray(np.flipud(data)).astype("<f4").tobytes())


def read_pfm_shape(path) -> tuple[int, int]:
    """(height, width) of a PFM file, from its header alone."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            if f.readline().rstrip() not in (b"PF", b"Pf"):
                raise CiderError(f"{path}: not a PFM file")
            dims = re.match(rb"^\s*(\d+)\s+(\d+)\s*$", f.readline())
    except OSError as e:
        raise CiderError(f"{path}: cannot read PFM ({e})") from None
    if not dims:
        raise CiderError(f"{path}: malformed PFM header")
    w, h = map(int, dims.groups())
    return h, w


def read_pfm(path) -> np.ndarray:
    path = Path(path)
    try:
        with open(path, "rb") as f:
            header = f.readline().rstrip()
            if header not in (b"PF", b"Pf"):
                raise CiderError(f"{path}: not a PFM file")
            dims = re.match(rb"^\s*(\d+)\s+(\d+)\s*$", f.readline())
            if not dims:
                raise CiderError(f"{path}: malformed PFM header")
            w, h = map(int, dims.groups())
            scale = float(f.readline().rstrip())
            endian = "<" if scale < 0 else ">"
            channels = 3 if header == b"PF" else 1
            data = np.frombuffer(f.read(), dtype=endian + "f4")
    except (OSError, ValueError) as e:
        raise CiderError(f"{path}: cannot read PFM ({e})") from None
    if data.size != w * h * channels:
        raise CiderError(f"{path}: truncated PFM ({data.size} of {w * h * channels} values)")
    shape = (h, w, 3) if channels == 3 else (h, w)
    return np.flipud(data.reshape(shape)).astype(np.float32)
