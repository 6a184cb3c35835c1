"""The workspace: one folder per reconstruction, with a documented, stable layout.

It is a COLMAP dense workspace (what ``colmap image_undistorter`` writes) that is also an
MVSNet test folder, so COLMAP and MVSNet-family tools can read it::

    OUT/
      images/                     undistorted PINHOLE images (COLMAP names = the photos' names),
                                  upright 8-bit RGB: SfM reads normalised copies of the photos
                                  (EXIF orientation applied, see sfm.prepare_photos)
      sparse/                     COLMAP model of those images: cameras.bin, images.bin, points3D.bin
      stereo/depth_maps/          COLMAP-format depth maps  NAME.geometric.bin
      stereo/normal_maps/         COLMAP-format normal maps NAME.geometric.bin
      stereo/fusion.cfg           the views COLMAP's fusion should use
      cams/NNNNNNNN_cam.txt       MVSNet cameras of view N (full image resolution, with depth range)
      pair.txt                    MVSNet view selection: best source views of every view
      image_names.txt             line N: the file name in images/ of view N
      depth/NNNNNNNN_depth.pfm    depth of view N (float32, 0 = no depth), at 1/4 of the network input
      depth/NNNNNNNN_conf.pfm     confidence of view N (float32 in [0, 1])
      depth/NNNNNNNN_cam.txt      the camera of the depth map's own resolution
      depth/NNNNNNNN_depth.png    preview: coloured depth;  NNNNNNNN_conf.png: preview of confidence
      depth/NNNNNNNN_color.png    the view's image at the depth map's resolution (the fused colours)
      fused.ply                   fused, coloured point cloud with normals (binary PLY)
      mesh.ply                    coloured triangle mesh of fused.ply (`cider mesh`; or mesh.obj, mesh.glb)
      report.html                 the run's report, one self-contained page (`cider report`)
      adapt/cider.pt              network weights adapted to this workspace (`cider adapt`), used by depth
      adapt/log.jsonl             the adaptation's log (adapt/state.pt while it runs: resume)
      sfm/                        SfM intermediates: database.db, models/ (and .run-* while it runs)
      other_models/N/             with `cider sfm --all-models`: each other disconnected model, a workspace
      records/STAGE.json          each stage's settings, input fingerprints and the size and content
                                  hash of each file it wrote (resume, staleness, damage: stage.py)

A plain MVSNet folder (``images/00000000.jpg``, ``cams/``, ``pair.txt``, e.g. preprocessed
DTU) is read the same way: without ``image_names.txt``, view N is the N-th image of
``images/`` in name order.
"""
from __future__ import annotations

import functools
import logging
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from .geometry import Camera, camera_from_mvsnet
from .io import mvsnet
from .io.images import is_image_name, plain_image_size, read_image
from .utils import CiderError, read_json, write_json

IMAGES = "images"
SPARSE = "sparse"
CAMS = "cams"
PAIR = "pair.txt"
NAMES = "image_names.txt"
DEPTH = "depth"
STEREO = "stereo"
FUSED = "fused.ply"
RECORDS = "records"
SFM = "sfm"
ADAPT = "adapt"
ADAPTED_WEIGHTS = "adapt/cider.pt"


@dataclass
class View:
    index: int
    name: str
    image_path: Path
    camera: Camera  # at the resolution of image_path, with depth_range
    sources: list[tuple[int, float]] = field(default_factory=list)


def depth_paths(root, index: int) -> dict[str, Path]:
    d = Path(root) / DEPTH
    stem = f"{index:08d}"
    return {
        "depth": d / f"{stem}_depth.pfm",
        "conf": d / f"{stem}_conf.pfm",
        "cam": d / f"{stem}_cam.txt",
        "depth_png": d / f"{stem}_depth.png",
        "conf_png": d / f"{stem}_conf.png",
        "color": d / f"{stem}_color.png",
    }


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file, as read by :func:`cider_pipeline.io.images.read_image`.

    Plain JPEGs and PNGs (:func:`~cider_pipeline.io.images.plain_image_size`) from their header;
    other files are decoded, remembered per file (path, size, modification time) for the life
    of the process, so the stages of one ``cider reconstruct`` or ``cider eval`` decode each
    such image for its size once.
    """
    st = Path(path).stat()
    return _image_size(str(path), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=4096)
def _image_size(path: str, _size: int, _mtime_ns: int) -> tuple[int, int]:
    size = plain_image_size(path)
    if size is not None:
        return size
    img = read_image(path)
    return img.shape[1], img.shape[0]


def list_view_names(root: Path) -> list[str]:
    names_file = root / NAMES
    if names_file.exists():
        return [ln for ln in names_file.read_text().splitlines() if ln.strip()]
    img_dir = root / IMAGES
    return sorted(p.name for p in img_dir.iterdir() if is_image_name(p.name))


def load_views(root, num_depths: int = mvsnet.DEFAULT_NUM_DEPTHS) -> list[View]:
    """Read the views of a workspace (ours or an MVSNet folder): cameras, ranges and sources.

    Raises CiderError with a one-line message when a stage's inputs are missing.
    """
    root = Path(root)
    if not root.is_dir():
        raise CiderError(f"{root}: workspace folder does not exist")
    for needed in (IMAGES, CAMS, PAIR):
        if not (root / needed).exists():
            raise CiderError(f"{root}: not a workspace ({needed} is missing; run 'cider sfm' first)")
    names = list_view_names(root)
    if not names:
        raise CiderError(f"{root / IMAGES}: no images")
    pairs = mvsnet.read_pair(root / PAIR)
    views = []
    for i, name in enumerate(names):
        cam_path = root / CAMS / mvsnet.cam_filename(i)
        if not cam_path.exists():
            continue  # a view without camera (rejected by view selection) is not a view
        img_path = root / IMAGES / name
        if not img_path.exists():
            raise CiderError(f"{img_path}: image of view {i} is missing")
        E, K, rng = mvsnet.read_cam(cam_path, num_depths)
        w, h = image_size(img_path)
        cam = camera_from_mvsnet(E, K, w, h, name=name, depth_range=rng)
        views.append(View(i, name, img_path, cam, list(pairs.get(i, []))))
    if not views:
        raise CiderError(f"{root / CAMS}: no camera files")
    known = {v.index for v in views}
    for v in views:
        v.sources = [(s, sc) for s, sc in v.sources if s in known]
    return views


logger = logging.getLogger("cider")

# a temporary file of utils.atomic_path: .STEM.XXXXXXXX.tmpSUFFIX (mkstemp's 8 random characters)
_TEMP_FILE = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp")
_TEMP_DIRS = {".": (".staging-", ".old-"), SFM: (".run-", ".old-")}  # folder: prefixes of temporary folders
_WORKSPACE_FILES = {"fused", "mesh", "pair", "image_names", "report"}  # stems of the files at the top of a workspace
_WORKSPACE_DIRS = (DEPTH, CAMS, RECORDS, STEREO, SPARSE, SFM)


def remove_leftovers(root) -> list[Path]:
    """Delete what a run killed without a chance to clean up (``kill -9``, a power cut) left.

    Call it only while holding the workspace lock (:func:`cider_pipeline.lock.workspace_lock`
    does), so no other run is writing.  Removed: temporary files of atomic writes in the
    workspace's folders (at the top only those of its own files) and the staging folders of
    SfM.  Finished files are never touched: an interrupted write never reaches its final name.
    Returns what was removed.
    """
    root = Path(root)
    removed: list[Path] = []
    for d in [root] + [root / s for s in _WORKSPACE_DIRS]:
        if not d.is_dir():
            continue
        walk = [(d, [], [f.name for f in d.iterdir() if f.is_file()])] if d == root else os.walk(d)
        for folder, _, files in walk:
            for f in files:
                m = _TEMP_FILE.match(f)
                if m and (d != root or f[1:].split(".")[0] in _WORKSPACE_FILES):
                    Path(folder, f).unlink(missing_ok=True)
                    removed.append(Path(folder, f))
    for sub, prefixes in _TEMP_DIRS.items():
        d = root / sub
        if d.is_dir():
            for f in d.iterdir():
                if f.is_dir() and not f.is_symlink() and f.name.startswith(prefixes):
                    shutil.rmtree(f, ignore_errors=True)
                    removed.append(f)
    if removed:
        logger.info("removed %d leftover temporary file(s) of an interrupted run in %s", len(removed), root)
    return removed


def adapted_weights_path(root) -> Path:
    """``OUT/adapt/cider.pt``: the weights ``cider adapt`` adapted to this workspace."""
    return Path(root) / ADAPTED_WEIGHTS


def record_path(root, stage: str) -> Path:
    return Path(root) / RECORDS / f"{stage}.json"


def read_record(root, stage: str) -> dict | None:
    p = record_path(root, stage)
    if not p.exists():
        return None
    try:
        return read_json(p)
    except ValueError:
        return None


def write_record(root, stage: str, record: dict) -> None:
    write_json(record_path(root, stage), record)


def record_settings(settings: dict, added: dict) -> dict:
    """``settings`` as a stage's record keeps them, so that records from before a setting existed
    stay up to date: each key of ``added`` (a setting added later -> the value that gives the
    earlier behaviour) is left out while it has that value."""
    return {k: v for k, v in settings.items() if not (k in added and v == added[k])}
