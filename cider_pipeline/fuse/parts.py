"""The tiles of ``cider fuse --tiles`` as files: what one tile task needs (:class:`TileJob`, the
same for every tile, small enough to send to a cluster), the task itself (:func:`run_tile`), and
its result on disk (:class:`PartFile`): ``records/fuse-tiles/KEY-NNNN.npy`` (the certain points,
one structured array), ``KEY-NNNN.doubt.npz`` (what settles the undecided pixels,
:func:`~cider_pipeline.fuse.tiles.resolve`) and ``KEY-NNNN.json`` (written after them: the tile
is done when it exists, with the other two's hashes), all written atomically, so that an interrupted run resumes with the tiles not done.
``KEY`` is a hash of the settings, the inputs' fingerprints and the tiles, so that parts of a
different run are never taken.

The workspace's views are read by :class:`WorkspaceMaps` (the stage's reader of depth,
confidence, camera, mask and colours), in the process that runs the tile: the local one, or a
cluster's worker reading the workspace from shared storage.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import workspace as ws
from ..geometry import camera_from_mvsnet
from ..io import mvsnet
from ..io.pfm import read_pfm
from ..raster import colors_of_view, read_mask
from ..utils import CiderError, atomic_path, content_fingerprint, read_json, write_json
from . import tiles
from .consistency import ViewMaps

#: where the tiles' parts wait for the merge (a subfolder of the workspace's records)
PARTS_DIR = f"{ws.RECORDS}/fuse-tiles"
#: one point of a part file
POINT = np.dtype([("p", "<f4", 3), ("c", "u1", 3), ("n", "<f4", 3), ("k", "<i4"), ("r", "<i4"), ("q", "<i8")])


class WorkspaceMaps:
    """``load(i)`` of fusion over a workspace's ``views`` (those with depth maps): view ``i``'s
    depth, confidence, camera (at the depth resolution), mask and (with ``colors``) colours."""

    def __init__(self, root, views: list, mask_files: dict, colors: bool = True):
        self.root, self.views, self.mask_files, self.colors = Path(root), views, dict(mask_files), colors

    def __call__(self, i: int) -> ViewMaps:
        v = self.views[i]
        p = ws.depth_paths(self.root, v.index)
        try:
            depth, conf_map = read_pfm(p["depth"]), read_pfm(p["conf"])
        except CiderError as e:
            raise CiderError(f"{e}; rerun 'cider depth {self.root}' to make it again") from None
        if depth.ndim != 2 or conf_map.shape != depth.shape:
            raise CiderError(f"{p['conf']}: confidence {conf_map.shape} does not match depth {depth.shape}")
        E, K, rng = mvsnet.read_cam(p["cam"])
        cam = camera_from_mvsnet(E, K, depth.shape[1], depth.shape[0], name=v.name, depth_range=rng)
        mask = read_mask(self.mask_files[v.name], v.camera, cam) if v.name in self.mask_files else None
        color = colors_of_view(v.image_path, v.camera, cam, p["color"]) if self.colors else None
        return ViewMaps(depth, conf_map, cam, color, mask)


@dataclass
class TileJob:
    """Everything a tile task needs: the workspace ``root``, its fused ``views`` and
    ``mask_files``, the depth ``shapes``, each view's ``sources`` (positions), ``resident`` views
    in memory, the fusion ``rules`` (keyword arguments of fuse_streamed), the ``survey`` and
    ``plan`` of :mod:`~cider_pipeline.fuse.tiles`, and ``key`` (the parts' file names)."""

    root: str
    views: list
    mask_files: dict
    shapes: list
    sources: list
    resident: int
    rules: dict
    survey: tiles.Survey
    plan: tiles.Plan
    key: str

    def part(self, index: int) -> PartFile:
        return PartFile(Path(self.root) / PARTS_DIR / f"{self.key}-{index:04d}")


def remove_parts(root) -> None:
    """Delete the parts folder of the workspace ``root`` (every run's: the workspace lock is held)."""
    d = Path(root) / PARTS_DIR
    if d.is_dir():
        for f in d.iterdir():
            if f.is_file():
                f.unlink(missing_ok=True)
        try:
            d.rmdir()
        except OSError:
            pass


def job_key(settings: dict, inputs: dict, grid: tuple) -> str:
    """The parts' key: a hash of what they are made from (16 hex digits)."""
    text = json.dumps({"settings": settings, "inputs": inputs, "grid": list(grid)}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def run_tile(job: TileJob, index: int) -> dict:
    """Fuse tile ``index`` of ``job`` and write its part (kept where it is done already); returns
    its meta: ``index``, ``points`` (certain), ``margin`` and ``tries`` (:func:`~cider_pipeline.fuse.tiles.fuse_tile`),
    ``undecided`` (pixels), ``whole_scene`` (its last run covered all of space), ``loads`` (views
    read), ``references`` (views with pixels of the tile), ``seconds``, ``per_view``,
    ``view_counts``, ``fingerprint`` (of the points file) and ``doubt_fingerprint``."""
    part = job.part(index)
    done = part.meta(verify=True)
    if done is not None:
        return done
    t0 = time.perf_counter()
    r = tiles.fuse_tile(job.plan, job.survey, job.plan.tiles[index], job.shapes,
                        WorkspaceMaps(job.root, job.views, job.mask_files), job.sources, job.resident, **job.rules)
    rec = np.empty(len(r.points), POINT)
    rec["p"], rec["c"], rec["n"], rec["k"], rec["r"], rec["q"] = (r.points, r.colors, r.normals, r.num_views,
                                                                  r.ref_views, r.ref_pixels)
    meta = {"index": index, "points": len(rec), "margin": r.margin, "tries": r.tries, "loads": r.loads,
            "undecided": r.undecided, "references": len(r.per_view), "whole_scene": r.whole,
            "seconds": round(time.perf_counter() - t0, 3),
            "per_view": {str(v): s for v, s in r.per_view.items()},
            "view_counts": r.view_counts(len(job.shapes)).tolist()}
    part.write(rec, r.doubt, meta)
    return part.meta()


class PartFile:
    """One tile's part: ``PATH.npy`` (its certain points, :data:`POINT`), ``PATH.doubt.npz`` and
    ``PATH.json`` (its meta)."""

    def __init__(self, path: Path):
        self.npy, self.json = path.with_name(path.name + ".npy"), path.with_name(path.name + ".json")
        self.doubt_npz = path.with_name(path.name + ".doubt.npz")

    def meta(self, verify: bool = False) -> dict | None:
        """The meta of a finished part, or None (not done, or damaged: to be done again).
        ``verify``: check the points file's content against the fingerprint in the meta
        (else only its header and size)."""
        if not (self.json.exists() and self.npy.exists() and self.doubt_npz.exists()):
            return None
        try:
            meta = read_json(self.json)
            with open(self.npy, "rb") as f:
                shape, dtype = _header(f)
                size = f.tell() + meta["points"] * POINT.itemsize
            if shape != (meta["points"],) or dtype != POINT or self.npy.stat().st_size != size:
                return None
            if verify and (content_fingerprint(self.npy) != meta["fingerprint"]
                           or content_fingerprint(self.doubt_npz) != meta["doubt_fingerprint"]):
                return None
        except (OSError, ValueError, KeyError):
            return None
        return meta

    def write(self, rec: np.ndarray, doubt: dict, meta: dict) -> None:
        with atomic_path(self.npy, suffix=".npy") as tmp:
            with open(tmp, "wb") as f:
                np.save(f, rec)
        with atomic_path(self.doubt_npz, suffix=".npz") as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **doubt)
        write_json(self.json, {**meta, "fingerprint": content_fingerprint(self.npy),
                               "doubt_fingerprint": content_fingerprint(self.doubt_npz)})

    def doubt(self) -> dict:
        """What settles the tile's undecided pixels (:func:`~cider_pipeline.fuse.tiles.resolve`)."""
        try:
            with np.load(self.doubt_npz) as z:
                return {k: z[k] for k in tiles.empty_doubt()}
        except (OSError, ValueError, KeyError) as e:
            raise CiderError(f"{self.doubt_npz}: unreadable ({e}); run again to fuse its tile again") from None

    # what tiles.merge reads: the points by reference view, read from the file a slice at a time
    def view_counts(self, n_views: int) -> np.ndarray:
        return np.asarray(self.meta()["view_counts"], np.int64)[:n_views]

    def rows(self, a: int, b: int) -> tuple:
        with open(self.npy, "rb") as f:
            _header(f)
            f.seek(f.tell() + a * POINT.itemsize)
            rec = np.fromfile(f, POINT, count=b - a)
        return rec["p"], rec["c"], rec["n"], rec["k"], rec["r"], rec["q"]


def _header(f) -> tuple:
    """(shape, dtype) of the .npy file open at its start, left at its data."""
    version = np.lib.format.read_magic(f)
    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, _, dtype = read(f)
    return shape, dtype
