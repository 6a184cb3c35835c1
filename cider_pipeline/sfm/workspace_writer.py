"""The workspace writer every way into a workspace ends with: undistorted images and their
pinhole cameras in, the workspace layout of :mod:`cider_pipeline.workspace` out.

:func:`write_workspace_from_cameras` gives each view its depth range and source views
(:mod:`cider_pipeline.views`), rejects the views that get neither, and writes ``images/``,
``sparse/``, ``cams/``, ``pair.txt`` and ``image_names.txt`` in a staging folder that then
replaces the previous ones (:func:`replace_outputs`), with SfM's record removed meanwhile so a
half-swapped workspace never passes for an up-to-date one.  :func:`workspace_complete` is the
matching check of a recorded result.  SfM's three modes, ``--all-models``' other models and
the tests' scenes all write through it.
"""
from __future__ import annotations

import logging
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ..geometry import Camera
from ..io import colmap as colmap_io
from ..io import mvsnet
from ..io.images import read_image
from ..utils import CiderError
from ..views import depth_range, view_depths, view_selection
from ..workspace import CAMS, IMAGES, NAMES, PAIR, SPARSE, record_path

logger = logging.getLogger("cider")

STAGE = "sfm"  # the stage whose record (OUT/records/sfm.json) describes what this writes


def write_workspace_from_cameras(out_dir, image_paths, cameras: list[Camera], points, visibility, *,
                                 names: list[str] | None = None, colors=None, observations=None,
                                 num_sources: int = 10, min_points_per_view: int = 10,
                                 move_images: bool = False,
                                 num_depths: int = mvsnet.DEFAULT_NUM_DEPTHS) -> dict:
    """Write a workspace from undistorted images and their pinhole cameras.

    ``image_paths[i]`` is the image of ``cameras[i]`` (already undistorted, same size as the
    camera), ``points`` the (P, 3) sparse points and ``visibility[i]`` the indices of the points
    view i sees (``observations[i]`` their pixels, if known; else projections are stored).
    ``names`` are the file names in ``OUT/images`` (default: the images' file names).

    Views are numbered in name order.  A view is rejected (no cam file, no sources, but it stays
    in images/, sparse/ and image_names.txt) when it sees fewer than ``min_points_per_view``
    points in front of it or shares no points with any other accepted view.  Outputs are built
    in a staging folder and then replace the previous ones.  Returns a summary: ``view_names``
    (names), ``accepted`` (indices), ``rejected`` (index, name, reason), ``pairs``,
    ``depth_ranges`` and ``num_points``.
    """
    out = Path(out_dir)
    image_paths = [Path(p) for p in image_paths]
    n = len(image_paths)
    names = [p.name for p in image_paths] if names is None else [str(s) for s in names]
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not (len(cameras) == len(names) == len(visibility) == n) or \
            (observations is not None and len(observations) != n):
        raise ValueError("image_paths, cameras, names, visibility (and observations) must have one entry per view")
    if len(set(names)) != n:
        dup = sorted({s for s in names if names.count(s) > 1})
        raise CiderError(f"image names must be unique (repeated: {', '.join(dup[:5])})")
    if n == 0:
        raise CiderError(f"{out}: no views to write")
    order = sorted(range(n), key=lambda i: names[i])
    image_paths = [image_paths[i] for i in order]
    cameras = [cameras[i] for i in order]
    names = [names[i] for i in order]
    visibility = [np.asarray(visibility[i], dtype=np.int64).reshape(-1) for i in order]
    if observations is not None:
        observations = [np.asarray(observations[i], dtype=np.float64).reshape(-1, 2) for i in order]
    for v in visibility:
        if len(v) and (v.min() < 0 or v.max() >= len(points)):
            raise ValueError("visibility refers to points that do not exist")

    for path, cam in zip(image_paths, cameras):
        if not path.is_file():
            raise CiderError(f"{path}: image does not exist")
        h, w = read_image(path).shape[:2]
        if (w, h) != (cam.width, cam.height):
            raise CiderError(f"{path}: image is {w}x{h} (after EXIF orientation) but its camera is "
                             f"{cam.width}x{cam.height}; give the cameras of the images as stored")

    # depth ranges, then sources among the accepted views (a view left without sources is rejected)
    rejected: dict[int, str] = {}
    ranges: dict[int, tuple[float, float]] = {}
    for i, cam in enumerate(cameras):
        z = view_depths(cam, points, visibility[i])
        rng = depth_range(z, min_points=min_points_per_view)
        if rng is None:
            good = int(np.sum(np.isfinite(z) & (z > 0)))
            rejected[i] = (f"sees {good} sparse point(s) in front of the camera, "
                           f"needs {min_points_per_view} for a depth range")
        else:
            ranges[i] = rng
    all_sources = view_selection(cameras, points, visibility, num_sources=None)
    while True:
        pairs = [[] if i in rejected else
                 [(s, sc) for s, sc in all_sources[i] if s not in rejected][:num_sources]
                 for i in range(n)]
        lonely = [i for i in range(n) if i not in rejected and not pairs[i]]
        if not lonely:
            break
        for i in lonely:
            rejected[i] = "shares no sparse points with any other accepted view"
    accepted = [i for i in range(n) if i not in rejected]
    if not accepted:
        raise CiderError(f"{out}: no view has a depth range and a source view ({len(points)} sparse "
                         f"points; each view needs {min_points_per_view} in front of it, shared with "
                         "another view); the previous workspace, if any, is unchanged")

    out.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=out))
    try:
        for path, name in zip(image_paths, names):
            dst = staging / IMAGES / name
            dst.parent.mkdir(parents=True, exist_ok=True)
            if move_images:
                shutil.move(str(path), str(dst))
            else:
                shutil.copy2(path, dst)
        colmap_io.write_model(staging / SPARSE, cameras, points, visibility, names, colors, observations)
        (staging / CAMS).mkdir()
        for i in accepted:
            cam = cameras[i]
            mvsnet.write_cam(staging / CAMS / mvsnet.cam_filename(i), cam.extrinsic, cam.K,
                             ranges[i][0], ranges[i][1], num_depths)
        mvsnet.write_pair(staging / PAIR, pairs)
        (staging / NAMES).write_text("".join(f"{s}\n" for s in names))
        # the outputs are swapped one by one: without its record, a workspace interrupted
        # half-way is never taken for an up-to-date one (the next run redoes SfM)
        record_path(out, STAGE).unlink(missing_ok=True)
        replace_outputs(staging, out, [IMAGES, SPARSE, CAMS, PAIR, NAMES])
    finally:
        shutil.rmtree(staging, ignore_errors=True)

    for i, why in sorted(rejected.items()):
        logger.warning("view %d (%s) rejected: %s", i, names[i], why)
    return {
        "view_names": names,
        "accepted": accepted,
        "rejected": [{"index": i, "name": names[i], "reason": why} for i, why in sorted(rejected.items())],
        "pairs": [[[int(s), float(sc)] for s, sc in p] for p in pairs],
        "depth_ranges": {str(i): list(r) for i, r in sorted(ranges.items())},
        "num_points": int(len(points)),
    }


def replace_outputs(staging: Path, dest: Path, entries) -> None:
    """Move ``staging/E`` onto ``dest/E`` for each entry; the old ``dest/E`` is deleted last.

    Each entry is swapped by renames, so at any moment every output is either the complete
    old one or the complete new one.  An entry missing from ``staging`` is just removed.
    """
    dest.mkdir(parents=True, exist_ok=True)
    trash = Path(tempfile.mkdtemp(prefix=".old-", dir=dest))
    try:
        for e in entries:
            if (dest / e).exists() or (dest / e).is_symlink():
                (trash / e).parent.mkdir(parents=True, exist_ok=True)
                os.replace(dest / e, trash / e)
            if (staging / e).exists():
                os.replace(staging / e, dest / e)
    finally:
        shutil.rmtree(trash, ignore_errors=True)


def workspace_complete(out: Path, summary: dict) -> bool:
    """Whether every output of the recorded ``summary`` (its views' images, cam files, the
    sparse model, ``pair.txt``, ``image_names.txt`` naming the same views) is in ``out``."""
    views = summary.get("view_names") or []
    if not views or not all(p.exists() for p in workspace_files(out, summary)):
        return False
    return [ln for ln in (out / NAMES).read_text().splitlines() if ln.strip()] == views


def workspace_files(out: Path, summary: dict) -> list[Path]:
    """The files of the workspace that the SfM ``summary`` describes: the sparse model,
    ``pair.txt``, ``image_names.txt``, its views' images and cam files."""
    needed = [out / SPARSE / f"{f}.bin" for f in colmap_io.MODEL_FILES] + [out / PAIR, out / NAMES]
    needed += [out / IMAGES / name for name in summary.get("view_names") or []]
    needed += [out / CAMS / mvsnet.cam_filename(i) for i in summary.get("accepted", [])]
    return needed
