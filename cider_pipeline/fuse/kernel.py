"""The compiled fusion kernels (``_fusekernel.c`` beside this file), loaded with ctypes, or None.

``setup.py`` builds ``cider_pipeline.fuse._fusekernel`` as an optional extension
(:mod:`cider_pipeline.ckernel`): where no C compiler is found the install still succeeds and
:mod:`cider_pipeline.fuse.consistency` runs its numpy code, which gives the same bytes, only
slower (``tests/fuse/test_fuse_kernel.py``).  ``CIDER_FUSION_KERNEL=0`` in the environment makes
fusion use numpy even where the kernel is built.

The functions take the arrays' data pointers (the arrays must be C-contiguous and of the dtypes
named below); ctypes releases the GIL for each call, so the views and blocks of a fusion run in
threads.
"""
from __future__ import annotations

import ctypes

import numpy as np

from .. import ckernel

_P, _I, _F = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double
VERSION = 3  # cider_fusekernel_version() of the source beside this file
ENV = "CIDER_FUSION_KERNEL"


def _ptr(a: np.ndarray, dtype) -> int:
    if a.dtype != dtype or not a.flags.c_contiguous:
        raise TypeError(f"fusekernel: expected a C-contiguous {np.dtype(dtype)} array, got {a.dtype}")
    return a.ctypes.data


class Kernel:
    """The functions of ``_fusekernel.c``, with numpy arrays in and out."""

    def __init__(self, lib: ctypes.CDLL):
        self._backproject = lib.cider_backproject
        self._backproject.argtypes = [_P, _P, _I, _I, _P, _P, _P, _P, _I]
        self._backproject.restype = None
        self._normals = lib.cider_normals
        self._normals.argtypes = [_P, _I, _I, _P, _F, _P, _I, _P, _P, _I]
        self._normals.restype = None
        self._pairs = lib.cider_consistent_pairs
        self._pairs.argtypes = [_P, _P, _I, _I, _P, _P, _P, _P, _P, _P, _I, _I, _I, _P, _F, _F,
                                ctypes.c_int, _F, _P, _P]
        self._pairs.restype = _I
        self._sums = lib.cider_point_sums
        self._sums.argtypes = [_P, _P, _I, _P, _P, _I, _I, _P]
        self._sums.restype = None
        self._collect = lib.cider_collect
        self._collect.argtypes = [_P, _P, _I, _I, _P, _I, _I, ctypes.c_int, _P, _P, _P, _P, _P, _P]
        self._collect.restype = _I
        self._finish = lib.cider_finish
        self._finish.argtypes = [_P, _P, _I, _P, _P, _P]
        self._finish.restype = None
        self._free_space = lib.cider_free_space
        self._free_space.argtypes = [_P, _I, _P, _P, _I, _I, _P]
        self._free_space.restype = _I

    def backproject(self, depth: np.ndarray, valid: np.ndarray, Ki: np.ndarray, R: np.ndarray,
                    t: np.ndarray, XN: np.ndarray, a: int) -> None:
        """Writes the world points of ``depth``'s (float32 HxW) ``valid`` pixels into columns
        0-2 of the (total, 6) float64 table ``XN`` at row ``a`` + flat pixel (``consistency._Views._fill``)."""
        h, w = depth.shape
        Ki, R, t = (np.ascontiguousarray(m, np.float64) for m in (Ki, R, t))
        self._backproject(_ptr(depth, np.float32), _ptr(valid, np.bool_), h, w, _ptr(Ki, np.float64),
                          _ptr(R, np.float64), _ptr(t, np.float64), _ptr(XN, np.float64), a)

    def normals(self, depth: np.ndarray, Ki: np.ndarray, edge_rel_depth: float, flat: np.ndarray,
                R: np.ndarray, XN: np.ndarray, a: int) -> None:
        """Writes the world normals of ``depth``'s pixels ``flat`` (int64 flat indices) into columns
        3-5 of the (total, 6) float64 table ``XN`` at rows ``a + flat``: ``normals_from_depth(depth, K,
        edge_rel_depth, fallback_to_ray=True)`` there, rotated by ``R`` (world to camera)."""
        h, w = depth.shape
        kin = np.array([Ki[0, 0], Ki[0, 1], Ki[0, 2], Ki[1, 1], Ki[1, 2]], np.float64)
        R = np.ascontiguousarray(R, np.float64)
        self._normals(_ptr(depth, np.float32), h, w, _ptr(kin, np.float64), float(edge_rel_depth),
                      _ptr(flat, np.int64), len(flat), _ptr(R, np.float64), _ptr(XN, np.float64), a)

    def consistent_pairs(self, XN, valid, P, Ws, Hs, offs, Pr, flat_r, a, W, depth_r,
                         max_reproj_error_sq, max_rel_depth_diff, min_cos_normal):
        """``consistency._consistent_pairs`` (see there; the same pairs in the same order: by source,
        then candidate), from the (total, 6) table ``XN``.  ``P`` (m, 3, 4), ``Ws``, ``Hs``, ``offs`` (m,) float64; the
        reprojection threshold squared; the normals are read only with ``min_cos_normal``."""
        m, n = len(Ws), len(flat_r)
        cand, g_s = np.empty(m * n, np.int64), np.empty(m * n, np.int64)
        k = self._pairs(_ptr(XN, np.float64), _ptr(valid, np.bool_), len(valid), m,
                        _ptr(P, np.float64), _ptr(Ws, np.float64), _ptr(Hs, np.float64), _ptr(offs, np.float64),
                        _ptr(Pr, np.float64), _ptr(flat_r, np.int64), n, a, W, _ptr(depth_r, np.float32),
                        float(max_reproj_error_sq), float(max_rel_depth_diff), int(min_cos_normal is not None),
                        -2.0 if min_cos_normal is None else float(min_cos_normal),
                        cand.ctypes.data, g_s.ctypes.data)
        if k < 0:
            raise MemoryError("fusekernel: out of memory in the consistency check")
        return cand[:k].copy(), g_s[:k].copy()

    def point_sums(self, pt: np.ndarray, pix: np.ndarray, XN: np.ndarray, colors: np.ndarray, num_points: int):
        """Per point, the sums of its contributions' positions, normals and colours ((P, 9)
        float64: x, y, z, nx, ny, nz, r, g, b): contribution ``i`` adds pixel ``pix[i]`` (row of ``XN``, column
        of the (3, total) uint8 ``colors``) to point ``pt[i]``, in order, as ``np.bincount`` does."""
        if colors.dtype != np.uint8 or colors.ndim != 2 or colors.shape[0] != 3:
            raise TypeError("fusekernel: colours must be a (3, total) uint8 table")
        sums = np.zeros((num_points, 9))
        self._sums(_ptr(pt, np.int64), _ptr(pix, np.int64), len(pt), _ptr(XN, np.float64), colors.ctypes.data,
                   colors.strides[1], colors.strides[0], sums.ctypes.data)
        return sums

    def collect(self, cand: np.ndarray, g_s: np.ndarray, N: int, g_r: np.ndarray, min_views: int,
                pt_base: int, dedup: bool, used: np.ndarray):
        """One reference's bookkeeping (see ``cider_collect``): the kept candidates' counts
        (int32), and the contributions' pixels and points (int64), the kept reference pixels
        first; marks the contributing pixels in ``used`` (bool, in place) with ``dedup``."""
        npairs = len(cand)
        rank = np.empty(max(N, 1), np.int64)
        counts = np.empty(max(N, 1), np.int32)
        pix, pt = np.empty(N + npairs, np.int64), np.empty(N + npairs, np.int64)
        nk = ctypes.c_int64()
        j = self._collect(_ptr(cand, np.int64), _ptr(g_s, np.int64), npairs, N, _ptr(g_r, np.int64),
                          int(min_views), int(pt_base), int(bool(dedup)), _ptr(used, np.bool_), rank.ctypes.data,
                          counts.ctypes.data, pix.ctypes.data, pt.ctypes.data, ctypes.byref(nk))
        return counts[:nk.value].copy(), pix[:j].copy(), pt[:j].copy()

    def free_space(self, X: np.ndarray, P: np.ndarray, limit: np.ndarray, w: int, h: int) -> np.ndarray:
        """``consistency._in_free_space`` (see there): the indices (int64, ascending) of the points
        ``X`` ((n, 3) float64) that project through ``P`` (3x4) onto a pixel of the ``w`` x ``h``
        image whose ``limit`` (flat float64; 0 = not valid) they are below."""
        P = np.ascontiguousarray(P, np.float64)
        out = np.empty(max(len(X), 1), np.int64)
        k = self._free_space(_ptr(X, np.float64), len(X), _ptr(P, np.float64), _ptr(limit, np.float64),
                             int(w), int(h), out.ctypes.data)
        return out[:k].copy()

    def finish(self, sums: np.ndarray, counts: np.ndarray):
        """Points (float32), normals (float32) and colours (uint8), each (P, 3), from the
        (P, 9) sums of :meth:`point_sums` and the int32 counts."""
        P = len(counts)
        points, normals = np.empty((P, 3), np.float32), np.empty((P, 3), np.float32)
        colors = np.empty((P, 3), np.uint8)
        self._finish(_ptr(sums, np.float64), _ptr(counts, np.int32), P, points.ctypes.data, normals.ctypes.data,
                     colors.ctypes.data)
        return points, normals, colors


def load() -> Kernel | None:
    """The built kernel, or None (not built, stale, or ``CIDER_FUSION_KERNEL=0``)."""
    lib = ckernel.load("cider_pipeline.fuse._fusekernel", "cider_fusekernel_version", VERSION, ENV)
    return None if lib is None else Kernel(lib)


KERNEL = load()
