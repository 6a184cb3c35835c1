"""Structure from motion: photos in, a cider workspace (COLMAP dense workspace + MVSNet files) out.

``main(image_dir, out_dir, conf)`` lists the photos (:func:`list_images`: unreadable, tiny and
duplicate ones skipped with a warning), gives COLMAP upright 8-bit RGB copies of those it would
read differently from the other stages (:func:`prepare_photos`: EXIF orientation, CMYK,
16-bit, palette, grayscale; same names), and runs, with pycolmap,

1. SIFT feature extraction (``confs[conf]['features']``),
2. matching (exhaustive by default; sequential for videos/ordered captures; spatial from GPS),
3. incremental (or global) mapping into ``OUT/sfm/`` (``database.db``, ``models/N``), keeping the
   model with most registered images and reporting the others,
4. undistortion to PINHOLE cameras,

and then :func:`write_workspace_from_cameras` writes ``images/``, ``sparse/``, ``cams/``,
``pair.txt`` and ``image_names.txt`` (see :mod:`cider_pipeline.workspace`), with source views
and depth ranges from :mod:`cider_pipeline.views`.  ``from_colmap=MODEL_DIR`` skips 1-3 and
imports an existing COLMAP model instead.  ``cameras=PATH`` (calibrated cameras, see
:func:`load_known_cameras`) keeps 1-2, replaces 3 by triangulation with the cameras held fixed
(``OUT/sfm/models/0``) and skips 4 (the cameras have no distortion; images are copied).

Resume: ``OUT/records/sfm.json`` holds the settings, the inputs' fingerprints and the summary;
a rerun with the same settings and inputs whose outputs exist returns the recorded summary
(``'skipped': True``) unless ``overwrite``.  Reruns build everything in staging folders and only
then replace the previous outputs, so a failed or interrupted run leaves the last good
workspace as it was.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import json
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from . import __version__
from .geometry import Camera
from .io import colmap as colmap_io
from .io import mvsnet
from .io.images import IMAGE_EXTENSIONS, is_image_name, read_image
from .utils import CiderError, file_fingerprint, import_pycolmap, settings_hash
from .views import depth_range, view_depths, view_selection
from .workspace import CAMS, IMAGES, NAMES, PAIR, SFM, SPARSE, read_record, record_path, write_record

logger = logging.getLogger("cider")

STAGE = "sfm"
MATCHERS = ("exhaustive", "sequential", "spatial")
MAPPERS = ("incremental", "global")
MIN_REGISTERED = 3
MIN_IMAGE_SIDE = 64  # photos whose longer side is smaller are skipped
MAX_IMAGE_SIDE = 8000  # larger photos are shrunk to this for SfM (and so for the workspace)

confs = {
    "fast": {
        "features": {"max_image_size": 1000, "max_num_features": 4096, "domain_size_pooling": False},
        "matching": {"matcher": "exhaustive", "guided_matching": False, "sequential_overlap": 10},
        "mapping": {"random_seed": 0},
    },
    "default": {
        "features": {"max_image_size": 1600, "max_num_features": 8192, "domain_size_pooling": False},
        "matching": {"matcher": "exhaustive", "guided_matching": False, "sequential_overlap": 10},
        "mapping": {"random_seed": 0},
    },
    "high": {
        "features": {"max_image_size": 3200, "max_num_features": 16384, "domain_size_pooling": True},
        "matching": {"matcher": "exhaustive", "guided_matching": True, "sequential_overlap": 20},
        "mapping": {"random_seed": 0},
    },
}


# --- small helpers ---------------------------------------------------------------------------

#: With the matcher left to the preset ("auto"), sets of more images than this are matched
#: sequentially (each image with the next ``sequential_overlap`` in name order) instead of
#: exhaustively: exhaustive matching grows with the square of the image count.  pycolmap 4.2.1's
#: other cheap matchers need a vocabulary tree (a download) or GPS positions.
AUTO_EXHAUSTIVE_MAX_IMAGES = 100


def auto_matcher(cfg: dict, num_images: int, explicit: str | None) -> dict:
    """``cfg`` with the preset's exhaustive matcher switched to sequential for large sets,
    unless the matcher was chosen explicitly (``explicit`` not None)."""
    if explicit is None and cfg["matching"]["matcher"] == "exhaustive" \
            and num_images > AUTO_EXHAUSTIVE_MAX_IMAGES:
        logger.info("sfm: %d images (> %d): sequential matching (--matcher exhaustive to override)",
                    num_images, AUTO_EXHAUSTIVE_MAX_IMAGES)
        cfg["matching"]["matcher"] = "sequential"
    return cfg


def resolve_conf(conf, matcher: str | None = None, max_image_size: int | None = None) -> dict:
    """The preset ``conf`` (a name of :data:`confs`, or a dict like them) with the overrides."""
    if isinstance(conf, str):
        if conf not in confs:
            raise CiderError(f"unknown sfm preset '{conf}' (choose one of {', '.join(confs)})")
        cfg = copy.deepcopy(confs[conf])
    else:
        cfg = copy.deepcopy(dict(conf))
        base = copy.deepcopy(confs["default"])
        for k, v in cfg.items():
            base.setdefault(k, {}).update(v)
        cfg = base
    if matcher is not None:
        cfg["matching"]["matcher"] = matcher
    if max_image_size is not None:
        cfg["features"]["max_image_size"] = int(max_image_size)
    if cfg["matching"]["matcher"] not in MATCHERS:
        raise CiderError(f"unknown matcher '{cfg['matching']['matcher']}' (choose one of {', '.join(MATCHERS)})")
    return cfg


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
        raise CiderError(f"{d}: not a folder (pass the folder that holds the photos)")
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
    import cv2

    from .io.images import needs_normalising, write_normalised
    from .workspace import image_size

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


def check_single_camera(image_dir, names) -> None:
    """``--single-camera`` needs photos of one size: a clear error naming two that differ."""
    from .workspace import image_size

    sizes = {}
    for name in names:
        sizes.setdefault(image_size(Path(image_dir) / name), name)
    if len(sizes) > 1:
        (s1, n1), (s2, n2) = list(sizes.items())[:2]
        raise CiderError(f"{Path(image_dir) / n2}: is {s2[0]}x{s2[1]} but {n1} is {s1[0]}x{s1[1]}; "
                         "--single-camera needs photos of one size (drop the flag for mixed sizes)")


@contextlib.contextmanager
def colmap_log(verbose: bool):
    """Hide COLMAP's INFO and WARNING log (glog) unless ``verbose``; errors still show."""
    pycolmap = import_pycolmap()

    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if verbose else 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def _pycolmap_error(what: str, e: Exception) -> CiderError:
    lines = str(e).strip().splitlines()
    return CiderError(f"{what} failed ({lines[-1] if lines else type(e).__name__})")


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


def _jsonable(obj):
    return json.loads(json.dumps(obj, default=str))


# --- the workspace writer shared by every way in -----------------------------------------------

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
    ``depth_ranges``.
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


# --- SfM with pycolmap --------------------------------------------------------------------------

def _extract(database: Path, image_dir: Path, names: list[str], cfg: dict, camera_model: str,
             single_camera: bool, num_threads: int, camera_mode=None) -> None:
    """SIFT features of ``names`` into ``database``; ``camera_mode`` (a pycolmap.CameraMode)
    overrides the one ``single_camera`` picks."""
    pycolmap = import_pycolmap()

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = int(cfg["max_image_size"])
    extraction.num_threads = int(num_threads)
    extraction.sift.max_num_features = int(cfg["max_num_features"])
    extraction.sift.domain_size_pooling = bool(cfg.get("domain_size_pooling", False))
    mode = pycolmap.CameraMode.PER_FOLDER if single_camera else pycolmap.CameraMode.AUTO
    if camera_mode is not None:
        mode = camera_mode
    pycolmap.extract_features(database, image_dir, image_names=names, camera_mode=mode,
                              reader_options=reader, extraction_options=extraction)


def _match(database: Path, cfg: dict, num_threads: int, spatial_pairing=None) -> None:
    """Match the features of ``database`` (``spatial_pairing``: pycolmap.SpatialPairingOptions
    for the spatial matcher, default COLMAP's)."""
    pycolmap = import_pycolmap()

    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = int(num_threads)
    options.guided_matching = bool(cfg.get("guided_matching", False))
    matcher = cfg["matcher"]
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=options)
    elif matcher == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = int(cfg.get("sequential_overlap", 10))
        pycolmap.match_sequential(database, matching_options=options, pairing_options=pairing)
    else:  # spatial: neighbours by the GPS positions COLMAP read from EXIF (pose priors)
        db = pycolmap.Database.open(database)
        try:
            num_priors = db.num_pose_priors()
        finally:
            db.close()
        if num_priors == 0:
            raise CiderError(f"{database}: spatial matching needs GPS positions in the photos' EXIF and "
                             "none were found; use --matcher exhaustive or sequential")
        if spatial_pairing is None:
            pycolmap.match_spatial(database, matching_options=options)
        else:
            pycolmap.match_spatial(database, matching_options=options, pairing_options=spatial_pairing)


def _map(database: Path, image_dir: Path, models_dir: Path, mapper: str, cfg: dict,
         num_threads: int, num_images: int, progress: bool) -> dict:
    pycolmap = import_pycolmap()

    models_dir.mkdir(parents=True, exist_ok=True)
    if mapper == "global":
        options = pycolmap.GlobalPipelineOptions()
        options.num_threads = int(num_threads)
        options.random_seed = int(cfg.get("random_seed", -1))
        return pycolmap.global_mapping(database, image_dir, models_dir, options)

    from tqdm import tqdm

    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = int(num_threads)
    options.random_seed = int(cfg.get("random_seed", -1))
    bars: list = []

    def new_model():  # hloc's pattern: one bar per model, started by its initial pair
        if bars:
            bars[-1].close()
        bars.append(tqdm(total=num_images, desc=f"SfM model {len(bars)}", unit="image",
                         disable=not progress, leave=False))
        bars[-1].update(2)

    def next_image():
        if bars:
            bars[-1].update(1)

    try:
        return pycolmap.incremental_mapping(database, image_dir, models_dir, options=options,
                                            initial_image_pair_callback=new_model,
                                            next_image_callback=next_image)
    finally:
        for b in bars:
            b.close()


def _undistort(model_dir: Path, image_dir: Path, dest: Path, num_threads: int):
    """Undistort a model to PINHOLE into ``dest`` (COLMAP layout); returns its SparseModel and paths."""
    pycolmap = import_pycolmap()

    try:
        pycolmap.undistort_images(str(dest), str(model_dir), str(image_dir), output_type="COLMAP",
                                  num_threads=int(num_threads))
    except Exception as e:
        raise _pycolmap_error(f"{model_dir}: undistortion", e) from None
    model = colmap_io.read_model(dest / SPARSE)
    return model, [dest / IMAGES / name for name in model.names]


def _model_stats(index, rec) -> dict:
    return {"index": int(index), "registered": int(rec.num_reg_images()),
            "points": int(rec.num_points3D()),
            "mean_reprojection_error": float(rec.compute_mean_reprojection_error())}


def pick_largest(recs: dict) -> tuple[int, dict, list[dict]]:
    """The model with most registered images (the first on ties), its stats and the others'."""
    best = max(recs, key=lambda k: (recs[k].num_reg_images(), -k))
    stats = {k: _model_stats(k, r) for k, r in recs.items()}
    return best, stats[best], [stats[k] for k in sorted(recs) if k != best]


# --- known cameras: calibrated poses and intrinsics, points by triangulation ----------------------

# COLMAP's triangulation options for known cameras.  Two-view tracks are kept (COLMAP's
# point_triangulator drops them by default): with fixed, calibrated poses they are as
# trustworthy as longer ones, and they are most of the points of views at the ends of a
# capture path, which need them for their depth ranges and source views.
TRIANGULATION = {"ignore_two_view_tracks": False}
# formats whose files do not store the image size (gtcams guesses it): the image's is taken
_SIZELESS_FORMATS = ("middlebury", "dtu")


def camera_file_format(path) -> str:
    """Which :func:`~cider_pipeline.io.gtcams.read_gt_cameras` format ``path`` is read as:
    ``'strecha'``, ``'dtu'``, ``'middlebury'`` or ``'colmap'`` (same precedence as the reader)."""
    path = Path(path)
    if not path.is_dir():
        if path.name.endswith(".camera"):
            return "strecha"
        return {".npz": "dtu", ".txt": "middlebury"}.get(path.suffix, "colmap")
    if any(p.name.endswith(".camera") and p.is_file() for p in path.iterdir()):
        return "strecha"
    if (path / "cameras.npz").is_file():
        return "dtu"
    if any(path.glob("*_par.txt")):
        return "middlebury"
    return "colmap"


def _camera_key(name: str) -> str:
    """A camera's name for matching by stem: without its image extension, if it has one."""
    return Path(name).stem if is_image_name(name) else name


def match_images_to_cameras(image_names, camera_names) -> tuple[dict[str, str], list[str], list[str]]:
    """Pair images with cameras by name: the same name, else the same stem (``0001.png`` with a
    camera named ``0001.jpg`` or ``0001``).  Returns ``({image: camera}, images without a
    camera, cameras without an image)``.  Two images that could take the same camera by stem
    (``a.png`` and ``a.jpg`` for camera ``a``), or two cameras with one stem, are an error."""
    from .utils import match_by_name

    image_names = sorted(image_names)
    camera_names = sorted(camera_names)

    def ambiguous(imgs, cams):
        raise CiderError(f"images {', '.join(imgs)} and cameras {', '.join(cams)} match only "
                         "by stem and not one to one; rename the images or the cameras so that "
                         "each image has its camera's name")
    pairs = match_by_name(image_names, camera_names, [(lambda s: Path(s).stem, _camera_key)], ambiguous)
    used = set(pairs.values())
    return (dict(sorted(pairs.items())), [s for s in image_names if s not in pairs],
            [c for c in camera_names if c not in used])


def load_known_cameras(cameras, image_dir, image_names) -> tuple[dict[str, Camera], list[str], list[str]]:
    """The calibrated cameras of the images ``image_names`` of ``image_dir`` from the camera
    file or folder ``cameras`` (any format of :func:`~cider_pipeline.io.gtcams.read_gt_cameras`).

    Returns ``({image name: Camera named like the image}, images without a camera, cameras
    without an image)``; both lists are also logged.  Raises CiderError when fewer than
    :data:`MIN_REGISTERED` images have a camera (naming ``cameras``) and when an image's size
    is not its camera's (naming the image).  Formats without image sizes (Middlebury, DTU)
    take the image's.
    """
    from dataclasses import replace

    from .io.gtcams import read_gt_cameras
    from .workspace import image_size

    cameras, image_dir = Path(cameras), Path(image_dir)
    gt = read_gt_cameras(cameras, image_dir)
    pairs, no_camera, no_image = match_images_to_cameras(image_names, gt)
    if len(pairs) < MIN_REGISTERED:
        eg_c = ", ".join(sorted(gt)[:3]) or "none"
        eg_i = ", ".join(sorted(image_names)[:3])
        raise CiderError(f"{cameras}: only {len(pairs)} of the {len(image_names)} images of {image_dir} "
                         f"have a camera in it (need {MIN_REGISTERED}); images and cameras are matched "
                         f"by name or stem (cameras: {eg_c}{' ...' if len(gt) > 3 else ''}; images: "
                         f"{eg_i}{' ...' if len(image_names) > 3 else ''})")
    if no_camera:
        logger.warning("sfm: skipping %d image(s) without a camera in %s: %s", len(no_camera), cameras,
                       ", ".join(no_camera[:10]) + (" ..." if len(no_camera) > 10 else ""))
    if no_image:
        logger.warning("sfm: %d camera(s) of %s have no image in %s: %s", len(no_image), cameras, image_dir,
                       ", ".join(no_image[:10]) + (" ..." if len(no_image) > 10 else ""))
    sizeless = camera_file_format(cameras) in _SIZELESS_FORMATS
    known = {}
    for name, cam_name in pairs.items():
        cam = gt[cam_name]
        w, h = image_size(image_dir / name)
        if sizeless:
            cam = replace(cam, width=w, height=h)
        elif (w, h) != (cam.width, cam.height):
            raise CiderError(f"{image_dir / name}: image is {w}x{h} (after EXIF orientation) but its camera "
                             f"'{cam_name}' in {cameras} is {cam.width}x{cam.height}; give the cameras of "
                             "the images as they are (cider does not resize or undistort them)")
        known[name] = replace(cam, name=name, depth_range=None)
    return known, no_camera, no_image


def _camera_inputs(cameras: Path) -> dict[str, str]:
    """Fingerprints of the files of a camera file or folder (for the record's inputs)."""
    if cameras.is_file():
        return {f"cameras/{cameras.name}": file_fingerprint(cameras)}
    out = {}
    for d in (cameras, cameras / "sparse", cameras / "sparse" / "0"):
        if d.is_dir():
            for p in sorted(d.iterdir()):
                if p.is_file() and not is_image_name(p.name):
                    out[f"cameras/{p.relative_to(cameras).as_posix()}"] = file_fingerprint(p)
    return out


def _cameras_hash(known: dict[str, Camera]) -> str:
    return settings_hash({name: [c.K.tolist(), c.R.tolist(), c.t.tolist(), c.width, c.height]
                          for name, c in sorted(known.items())})


def _pinhole_params(cam: Camera, skew_tol: float = 1e-3) -> list[float]:
    K = cam.K
    if abs(K[0, 1]) > skew_tol * abs(K[0, 0]) or abs(K[1, 0]) > 1e-9 or np.abs(K[2] - [0, 0, 1]).max() > 1e-9:
        raise CiderError(f"{cam.name}: intrinsic matrix {K.tolist()} is not a pinhole without skew")
    return [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]


def _prepare_database(database: Path, image_dir: Path, known: dict[str, Camera],
                      pose_priors: bool) -> tuple[dict[str, object], list[dict]]:
    """Give the database's cameras the known intrinsics (PINHOLE, prior focal length), check
    COLMAP read every image at its camera's size, and optionally write the camera centres as
    Cartesian pose priors (for the spatial matcher).  Returns ``({name: database Image},
    images COLMAP could not read)``."""
    pycolmap = import_pycolmap()

    db = pycolmap.Database.open(database)
    try:
        in_db = {im.name: im for im in db.read_all_images()}
        skipped = []
        for name, cam in known.items():
            im = in_db.get(name)
            if im is None:
                logger.warning("skipping %s: COLMAP could not read it", image_dir / name)
                skipped.append({"name": name, "reason": f"{image_dir / name}: COLMAP could not read it"})
                continue
            c = db.read_camera(im.camera_id)
            if (c.width, c.height) != (cam.width, cam.height):
                raise CiderError(f"{image_dir / name}: COLMAP reads the image as {c.width}x{c.height} but "
                                 f"its camera is {cam.width}x{cam.height} (EXIF orientation?); store the "
                                 "images upright, without an orientation tag")
            c.model = pycolmap.CameraModelId.PINHOLE
            c.params = _pinhole_params(cam)
            c.has_prior_focal_length = True
            db.update_camera(c)
            if pose_priors:
                db.write_pose_prior(pycolmap.PosePrior(
                    corr_data_id=pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, im.camera_id),
                                                 im.image_id),
                    position=cam.center, coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN))
    finally:
        db.close()
    return {s: im for s, im in in_db.items() if s in known}, skipped


def _known_reconstruction(known: dict[str, Camera], db_images: dict):
    """A pycolmap.Reconstruction of the known cameras with the database's ids (one camera, rig
    and frame per image, as CameraMode.PER_IMAGE makes them), every frame posed."""
    pycolmap = import_pycolmap()

    rec = pycolmap.Reconstruction()
    for name, im in sorted(db_images.items()):
        cam = known[name]
        if im.frame_id != im.image_id:  # PER_IMAGE extraction into a new database makes these equal
            raise CiderError(f"{name}: unexpected database layout (frame {im.frame_id} for image {im.image_id})")
        rec.add_camera_with_trivial_rig(pycolmap.Camera(
            camera_id=im.camera_id, model="PINHOLE", width=cam.width, height=cam.height,
            params=_pinhole_params(cam)))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=im.camera_id, image_id=im.image_id),
                                         pycolmap.Rigid3d(np.hstack([cam.R, cam.t[:, None]])))
    return rec


def _fixed_state(rec) -> dict:
    return {im.name: (np.asarray(im.cam_from_world().matrix(), dtype=np.float64).copy(),
                      np.asarray(rec.cameras[im.camera_id].params, dtype=np.float64).copy())
            for im in rec.images.values()}


def triangulate_known(run_dir: Path, image_dir: Path, known: dict[str, Camera], cfg: dict,
                      num_threads: int, times: dict, colmap_dir: Path | None = None) -> tuple:
    """Features, matches and triangulation with the poses and intrinsics of ``known`` held fixed.

    Writes ``run_dir/database.db`` and the triangulated model ``run_dir/models/0``.  Returns
    ``(SparseModel with the known cameras, pycolmap.Reconstruction, images COLMAP could not
    read)``; ``times`` gets ``extract``, ``match`` and ``triangulate``.  COLMAP reads the images
    from ``colmap_dir`` (default ``image_dir``; see :func:`prepare_photos`), messages name
    those of ``image_dir``.
    """
    pycolmap = import_pycolmap()

    colmap_dir = Path(image_dir if colmap_dir is None else colmap_dir)

    database = run_dir / "database.db"
    names = sorted(known)
    logger.info("sfm: extracting features from %d images with known cameras", len(names))
    t = time.perf_counter()
    try:
        _extract(database, colmap_dir, names, cfg["features"], "PINHOLE", False, num_threads,
                 camera_mode=pycolmap.CameraMode.PER_IMAGE)
    except Exception as e:
        raise _pycolmap_error(f"{image_dir}: feature extraction", e) from None
    spatial = cfg["matching"]["matcher"] == "spatial"
    db_images, skipped = _prepare_database(database, image_dir, known, pose_priors=spatial)
    times["extract"] = time.perf_counter() - t
    if len(db_images) < MIN_REGISTERED:
        raise CiderError(f"{image_dir}: COLMAP read only {len(db_images)} of the {len(names)} images with a "
                         f"camera (need {MIN_REGISTERED})")
    logger.info("sfm: matching (%s)", cfg["matching"]["matcher"])
    t = time.perf_counter()
    pairing = None
    if spatial:  # neighbours by the known camera centres, in all three dimensions
        pairing = pycolmap.SpatialPairingOptions()
        pairing.ignore_z = False
        pairing.max_distance = 1e30
    try:
        _match(database, cfg["matching"], num_threads, spatial_pairing=pairing)
    except CiderError:
        raise
    except Exception as e:
        raise _pycolmap_error(f"{database}: feature matching", e) from None
    times["match"] = time.perf_counter() - t

    logger.info("sfm: triangulating with the known cameras")
    t = time.perf_counter()
    rec = _known_reconstruction(known, db_images)
    before = _fixed_state(rec)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = int(num_threads)
    options.random_seed = int(cfg.get("mapping", {}).get("random_seed", -1))
    for k, v in TRIANGULATION.items():
        setattr(options.triangulation, k, v)
    model_dir = run_dir / "models" / "0"
    model_dir.mkdir(parents=True, exist_ok=True)
    try:
        rec = pycolmap.triangulate_points(rec, database, colmap_dir, model_dir, clear_points=True,
                                          options=options, refine_intrinsics=False)
    except Exception as e:
        raise _pycolmap_error(f"{image_dir}: triangulation with known cameras", e) from None
    times["triangulate"] = time.perf_counter() - t
    after = _fixed_state(rec)
    for name, (pose, params) in before.items():  # triangulation must not move the cameras
        if name not in after or np.abs(after[name][0] - pose).max() > 1e-9 or \
                np.abs(after[name][1] - params).max() > 1e-9 * max(1.0, np.abs(params).max()):
            raise CiderError(f"{name}: COLMAP's triangulation changed the fixed camera (pycolmap "
                             f"{pycolmap.__version__}); the workspace was not written")
    model = colmap_io.reconstruction_to_model(rec, source=str(model_dir))
    model.cameras = [known[s] for s in model.names]
    return model, rec, skipped


OTHER_MODELS = "other_models"


def _write_other_models(out: Path, run_dir: Path, recs: dict, others: list[dict], photos: Path,
                        num_threads: int, num_sources: int, min_points_per_view: int) -> None:
    """Write each model of ``others`` found in ``recs`` as a workspace ``OUT/other_models/INDEX``
    (``cider depth`` and ``cider fuse`` run on it as on OUT); earlier ones are replaced or removed."""
    staging = run_dir / "other"
    for m in others:
        k = m["index"]
        if k not in recs:
            continue
        m["workspace"] = None
        if m["registered"] < MIN_REGISTERED:
            logger.warning("sfm: model %d has %d images (need %d); not written", k, m["registered"], MIN_REGISTERED)
            continue
        kdir = run_dir / "models" / str(k)
        if not (kdir / "images.bin").is_file():
            kdir.mkdir(parents=True, exist_ok=True)
            recs[k].write(str(kdir))
        try:
            model, paths = _undistort(kdir, photos, run_dir / f"undistorted-{k}", num_threads)
            write_workspace_from_cameras(staging / OTHER_MODELS / str(k), paths, model.cameras, model.points,
                                         model.visibility, names=model.names, colors=model.colors,
                                         observations=model.observations, num_sources=num_sources,
                                         min_points_per_view=min_points_per_view, move_images=True)
        except CiderError as e:
            logger.warning("sfm: model %d not written: %s", k, e)
            continue
        m["workspace"] = str(out / OTHER_MODELS / str(k))
        logger.info("sfm: model %d (%d images) written to %s", k, m["registered"], m["workspace"])
    replace_outputs(staging, out, [OTHER_MODELS])


def _outputs_exist(out: Path, summary: dict) -> bool:
    views = summary.get("view_names") or []
    if not views:
        return False
    needed = [out / SPARSE / f"{f}.bin" for f in colmap_io.MODEL_FILES] + [out / PAIR, out / NAMES]
    needed += [out / IMAGES / name for name in views]
    needed += [out / CAMS / mvsnet.cam_filename(i) for i in summary.get("accepted", [])]
    if not all(p.exists() for p in needed):
        return False
    return [ln for ln in (out / NAMES).read_text().splitlines() if ln.strip()] == views


def main(image_dir, out_dir, conf="default", *, matcher: str | None = None,
         mapper: str = "incremental", camera_model: str = "SIMPLE_RADIAL",
         single_camera: bool = False, max_image_size: int | None = None, num_threads: int = -1,
         from_colmap=None, min_points_per_view: int = 10, num_sources: int = 10,
         overwrite: bool = False, verbose: bool = False, progress: bool = True,
         cameras=None, all_models: bool = False) -> dict:
    """Run SfM on the photos of ``image_dir`` (or import ``from_colmap``) into the workspace ``out_dir``.

    ``cameras`` (a camera file or folder in any format of
    :func:`~cider_pipeline.io.gtcams.read_gt_cameras`: Middlebury ``*_par.txt``, Strecha
    ``*.camera``, DTU ``cameras.npz``, a PINHOLE COLMAP model) replaces SfM by these calibrated
    cameras: images are matched to cameras by name (else stem; the others are reported and
    skipped), copied as they are (pinhole, no distortion; sizes must agree), and the sparse
    points come from SIFT features, matching (the preset's matcher; ``spatial`` pairs by the
    camera centres) and triangulation with the poses and intrinsics held fixed
    (``OUT/sfm/database.db``, ``OUT/sfm/models/0``).  ``camera_model``, ``single_camera``
    and ``mapper`` do not apply then.

    Returns a summary dict (also stored in ``OUT/records/sfm.json``): ``images`` (image files
    found), ``images_skipped`` (unreadable: name, reason), ``registered``, ``unregistered``
    (names), ``model`` and ``other_models`` (index, registered, points, reprojection error;
    with ``all_models``, ``workspace``: where the model was written as a workspace of its own,
    ``OUT/other_models/INDEX``, or None when it has too few images or views),
    ``views`` (number of accepted views), ``view_names`` (view i = line i of image_names.txt),
    ``accepted`` (indices), ``rejected`` (index, name, reason), ``num_points``,
    ``stage_times`` (seconds), ``skipped`` (True when the recorded result was up to date),
    ``cameras_from`` (the ``cameras`` path, or None) and ``cameras_unmatched`` (cameras of
    ``cameras`` without an image).  With ``cameras``, ``registered`` counts the images that have
    a camera and ``unregistered`` lists those without one.
    Raises CiderError for bad input (missing folder, too few images, failed reconstruction).
    """
    pycolmap = import_pycolmap()

    t_start = time.perf_counter()
    times: dict[str, float] = {}
    image_dir = Path(image_dir)
    out = Path(out_dir)
    if cameras is not None and from_colmap is not None:
        raise CiderError("give known cameras or a COLMAP model to import, not both")
    if mapper not in MAPPERS:
        raise CiderError(f"unknown mapper '{mapper}' (choose one of {', '.join(MAPPERS)})")
    if mapper == "global" and not hasattr(pycolmap, "global_mapping"):
        raise CiderError(f"this pycolmap ({pycolmap.__version__}) has no global mapper; use --mapper incremental")
    models = [m for m in pycolmap.CameraModelId.__members__ if m not in ("INVALID", "EQUIRECTANGULAR")]
    if camera_model not in models:
        raise CiderError(f"unknown camera model '{camera_model}' (choose one of {', '.join(models)})")
    if image_dir.exists() and (out / IMAGES).exists() and image_dir.resolve() == (out / IMAGES).resolve():
        raise CiderError(f"{image_dir}: the photos must not be in the workspace's own images/ folder "
                         "(it is replaced by the undistorted images); move them elsewhere")

    # inputs and settings
    t = time.perf_counter()
    skipped_images: list[dict] = []
    if from_colmap is not None:
        from_colmap = Path(from_colmap)
        rec = colmap_io.load_reconstruction(from_colmap)
        names = sorted(im.name for im in rec.images.values() if im.has_pose)
        if len(names) < MIN_REGISTERED:
            raise CiderError(f"{from_colmap}: the model has {len(names)} registered image(s); "
                             f"need at least {MIN_REGISTERED}")
        missing = [s for s in names if not (image_dir / s).is_file()]
        if missing:
            raise CiderError(f"{image_dir / missing[0]}: image of the COLMAP model is missing "
                             f"({len(missing)} of {len(names)} missing; pass the folder the model's "
                             "image names are relative to)")
        images_found = len(rec.images)
        inputs = {s: file_fingerprint(image_dir / s) for s in names}
        inputs.update({f"model/{p.name}": file_fingerprint(p) for p in sorted(from_colmap.iterdir())
                       if p.is_file() and p.suffix in (".bin", ".txt")})
        settings = {"mode": "colmap", "min_points_per_view": int(min_points_per_view),
                    "num_sources": int(num_sources)}
        cfg = None
    elif cameras is not None:
        cameras = Path(cameras)
        cfg = resolve_conf(conf, matcher, max_image_size)
        names, skipped_images = list_images(image_dir)
        images_found = len(names) + len(skipped_images)
        known, no_camera, cameras_unmatched = load_known_cameras(cameras, image_dir, names)
        names = sorted(known)
        cfg = auto_matcher(cfg, len(names), matcher)
        inputs = {s: file_fingerprint(image_dir / s) for s in names}
        inputs.update(_camera_inputs(cameras))
        settings = {"mode": "cameras", "cameras_from": str(cameras.resolve()),
                    "cameras_hash": _cameras_hash(known), "features": cfg["features"],
                    "matching": cfg["matching"], "triangulation": TRIANGULATION,
                    "random_seed": cfg["mapping"].get("random_seed", -1),
                    "min_points_per_view": int(min_points_per_view), "num_sources": int(num_sources)}
    else:
        cfg = resolve_conf(conf, matcher, max_image_size)
        names, skipped_images = list_images(image_dir)
        cfg = auto_matcher(cfg, len(names), matcher)
        images_found = len(names) + len(skipped_images)
        inputs = {s: file_fingerprint(image_dir / s) for s in names}
        settings = {"mode": "sfm", "conf": cfg, "mapper": mapper, "camera_model": camera_model,
                    "single_camera": bool(single_camera),
                    "min_points_per_view": int(min_points_per_view), "num_sources": int(num_sources)}
        if all_models:
            settings["all_models"] = True
    settings = _jsonable(settings)
    times["inputs"] = time.perf_counter() - t

    record = read_record(out, STAGE)
    if (not overwrite and record and record.get("settings") == settings
            and record.get("inputs") == inputs and _outputs_exist(out, record.get("summary", {}))):
        logger.info("sfm: %s is up to date (--overwrite to redo it)", out)
        return {**record["summary"], "skipped": True}

    sfm_dir = out / SFM
    sfm_dir.mkdir(parents=True, exist_ok=True)
    run_dir = Path(tempfile.mkdtemp(prefix=".run-", dir=sfm_dir))
    other_models: list[dict] = []
    recs: dict = {}
    model_stats: dict | None = None
    try:
        with colmap_log(verbose):
            if from_colmap is not None:
                t = time.perf_counter()
                if colmap_io.needs_undistortion(rec):
                    logger.info("sfm: undistorting the COLMAP model %s to PINHOLE", from_colmap)
                    model, paths = _undistort(from_colmap, image_dir, run_dir / "undistorted", num_threads)
                else:
                    model = colmap_io.reconstruction_to_model(rec, source=str(from_colmap))
                    paths = [image_dir / s for s in model.names]
                model_stats = _model_stats(0, rec)
                unregistered = sorted(im.name for im in rec.images.values() if not im.has_pose)
                times["undistort"] = time.perf_counter() - t
                move = False
            elif cameras is not None:
                photos = run_dir / "photos"
                prepare_photos(image_dir, photos, names, max_side=None)  # sizes fixed by the cameras
                model, tri_rec, unreadable = triangulate_known(run_dir, image_dir, known, cfg,
                                                               num_threads, times, colmap_dir=photos)
                skipped_images += unreadable
                model_stats = _model_stats(0, tri_rec)
                unregistered = no_camera
                paths = [photos / s for s in model.names]
                logger.info("sfm: %d points triangulated (mean reprojection error %.2f px)",
                            model_stats["points"], model_stats["mean_reprojection_error"])
                move = False
            else:
                database = run_dir / "database.db"
                photos = run_dir / "photos"  # what COLMAP reads: upright 8-bit RGB, same names
                if single_camera:
                    check_single_camera(image_dir, names)
                prepare_photos(image_dir, photos, names)
                logger.info("sfm: extracting features from %d images", len(names))
                t = time.perf_counter()
                try:
                    _extract(database, photos, names, cfg["features"], camera_model,
                             single_camera, num_threads)
                except Exception as e:
                    raise _pycolmap_error(f"{image_dir}: feature extraction", e) from None
                times["extract"] = time.perf_counter() - t
                db = pycolmap.Database.open(database)
                try:
                    in_db = {im.name for im in db.read_all_images()}
                finally:
                    db.close()
                for s in names:
                    if s not in in_db:
                        logger.warning("skipping %s: COLMAP could not read it", image_dir / s)
                        skipped_images.append({"name": s, "reason": f"{image_dir / s}: COLMAP could not read it"})
                logger.info("sfm: matching (%s)", cfg["matching"]["matcher"])
                t = time.perf_counter()
                try:
                    _match(database, cfg["matching"], num_threads)
                except CiderError:
                    raise
                except Exception as e:
                    raise _pycolmap_error(f"{database}: feature matching", e) from None
                times["match"] = time.perf_counter() - t
                logger.info("sfm: %s mapping", mapper)
                t = time.perf_counter()
                try:
                    recs = _map(database, photos, run_dir / "models", mapper, cfg["mapping"],
                                num_threads, len(in_db), progress)
                except Exception as e:
                    raise _pycolmap_error(f"{image_dir}: {mapper} mapping", e) from None
                times["map"] = time.perf_counter() - t
                if not recs:
                    raise CiderError(f"{image_dir}: SfM found no model (the photos may not overlap enough, "
                                     "or lack texture); try more photos, the 'high' preset or the exhaustive matcher")
                best, model_stats, other_models = pick_largest(recs)
                for m in other_models:
                    logger.warning("sfm: also found model %d with %d images (%d points); keeping model %d "
                                   "with %d images", m["index"], m["registered"], m["points"], best,
                                   model_stats["registered"])
                if model_stats["registered"] < MIN_REGISTERED:
                    raise CiderError(f"{image_dir}: SfM registered only {model_stats['registered']} of "
                                     f"{len(names)} images (need {MIN_REGISTERED}); the photos may not "
                                     "overlap enough: try more photos or the 'high' preset")
                best_rec = recs[best]
                registered = {im.name for im in best_rec.images.values() if im.has_pose}
                unregistered = [s for s in names if s in in_db and s not in registered]
                if unregistered:
                    logger.warning("sfm: %d image(s) not registered: %s", len(unregistered),
                                   ", ".join(unregistered[:10]) + (" ..." if len(unregistered) > 10 else ""))
                t = time.perf_counter()
                best_dir = run_dir / "models" / str(best)  # where pycolmap wrote model `best`
                if not (best_dir / "images.bin").is_file():
                    best_dir.mkdir(parents=True, exist_ok=True)
                    best_rec.write(str(best_dir))
                model, paths = _undistort(best_dir, photos, run_dir / "undistorted", num_threads)
                times["undistort"] = time.perf_counter() - t
                move = True

        t = time.perf_counter()
        ws = write_workspace_from_cameras(out, paths, model.cameras, model.points, model.visibility,
                                          names=model.names, colors=model.colors,
                                          observations=model.observations, num_sources=num_sources,
                                          min_points_per_view=min_points_per_view, move_images=move)
        times["write"] = time.perf_counter() - t
        if from_colmap is None and cameras is None:  # the other models: written, or old ones removed
            _write_other_models(out, run_dir, recs if all_models else {}, other_models, photos,
                                num_threads, num_sources, min_points_per_view)
        if from_colmap is None:  # keep the SfM intermediates of the run that made the workspace
            replace_outputs(run_dir, sfm_dir, ["database.db", "models"])
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)

    times["total"] = time.perf_counter() - t_start
    summary = {
        "out_dir": str(out),
        "image_dir": str(image_dir),
        "from_colmap": None if from_colmap is None else str(from_colmap),
        "cameras_from": None if cameras is None else str(cameras),
        "cameras_unmatched": cameras_unmatched if cameras is not None else [],
        "images": images_found,
        "images_skipped": skipped_images,
        "registered": len(model.names),
        "unregistered": unregistered,
        "model": model_stats,
        "other_models": other_models,
        "views": len(ws["accepted"]),
        "view_names": ws["view_names"],
        "accepted": ws["accepted"],
        "rejected": ws["rejected"],
        "num_points": ws["num_points"],
        "stage_times": {k: round(v, 3) for k, v in times.items()},
        "skipped": False,
    }
    write_record(out, STAGE, {"stage": STAGE, "version": __version__, "settings": settings,
                              "settings_hash": settings_hash(settings), "inputs": inputs,
                              "summary": summary})
    logger.info("sfm: %d of %d images registered, %d views accepted, %d points -> %s (%.1f s)",
                summary["registered"], summary["images"], len(ws["accepted"]), ws["num_points"],
                out, times["total"])
    return summary


if __name__ == "__main__":  # the click CLI is the real front end; this is for quick runs
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("image_dir", type=Path)
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--conf", default="default", choices=list(confs))
    parser.add_argument("--matcher", choices=MATCHERS)
    parser.add_argument("--mapper", default="incremental", choices=MAPPERS)
    parser.add_argument("--from_colmap", type=Path)
    parser.add_argument("--cameras", type=Path)
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        print(json.dumps(main(**vars(args)), indent=2))
    except CiderError as err:
        raise SystemExit(f"error: {err}")
