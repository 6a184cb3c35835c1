"""The COLMAP steps of SfM, in the order they run, and the presets they read.

* **Presets and the matcher.**  :data:`confs` holds the named presets (``fast``, ``default``,
  ``high``: feature, matching and mapping options); :func:`resolve_conf` applies ``--matcher``
  and ``--max-image-size``; :func:`auto_matcher` switches the presets' exhaustive matcher to
  sequential above :data:`AUTO_EXHAUSTIVE_MAX_IMAGES` images when no matcher was chosen, and
  :func:`auto_mapper` picks the global mapper above :data:`AUTO_INCREMENTAL_MAX_IMAGES` when no
  mapper was chosen.
* **Steps.**  :func:`extract_features` (SIFT into ``database.db``; by camera group:
  :func:`extract_features_by_camera`), :func:`match_features`
  (exhaustive, sequential or spatial), :func:`map_images` (incremental or global mapping into
  ``models/N``, a progress bar per model), :func:`undistort` (to PINHOLE).
* **Models.**  :func:`pick_largest` keeps the model with most registered images and reports the
  others (:func:`model_stats`); :func:`write_other_models` writes those as workspaces of their
  own (``--all-models``).
* **Log.**  :func:`colmap_log` hides COLMAP's log unless ``--verbose``; :func:`pycolmap_error`
  (and :func:`reported_as` around a step) turns a pycolmap exception into a one-line
  :class:`~cider_pipeline.utils.CiderError`.

pycolmap is imported where a step runs, through :func:`~cider_pipeline.utils.import_pycolmap`:
its import installs glog's failure-signal handler over SIGTERM and SIGINT, and
``import_pycolmap`` puts cider's handlers back (so an interrupted run still cleans up and
releases its lock); importing it only when COLMAP runs also keeps the slow import of the whole
COLMAP library away from the users of :mod:`.workspace_writer` and :mod:`.photos`.
"""
from __future__ import annotations

import contextlib
import copy
import logging
from pathlib import Path

from tqdm import tqdm

from ..io import colmap as colmap_io
from ..stage import resolve_preset
from ..utils import CiderError, import_pycolmap
from ..workspace import IMAGES, SPARSE
from .photos import MIN_REGISTERED
from .workspace_writer import STAGE, replace_outputs, write_workspace_from_cameras

logger = logging.getLogger("cider")

MATCHERS = ("exhaustive", "sequential", "spatial")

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

#: What the second pass changes over the preset when the first one leaves photos unregistered
#: (:func:`second_pass_conf`; the photos also share one camera then where they agree, see
#: :func:`.photos.camera_groups`): DSP-SIFT features with affine shapes.  Guided matching and
#: a relaxed mapper (smaller initial pairs, fewer 2D-3D inliers) registered no more photos on
#: the shared sets, and with them the second pass built a wrong model of the dino
#: (docs/BENCHMARKS.md, "SfM registration"); the preset's own ``matching`` and ``mapping`` stay.
SECOND_PASS = {
    "features": {"domain_size_pooling": True, "estimate_affine_shape": True},
}

#: What the third pass changes over the preset when the first two leave photos unregistered
#: (:func:`third_pass_conf`; shared cameras as in the second pass).  Made for nearly
#: textureless objects seen through a long lens (the dino: a 3310 px focal length on 640 px
#: photos, 150-370 SIFT keypoints a photo): more keypoints (a lower SIFT peak threshold), more
#: matches on the weak links of the view graph (guided matching), photos registered from fewer
#: 2D-3D inliers, and pinhole cameras (:func:`third_pass_camera_model`).  Lowe's ratio at 0.9
#: registered more but once built a wrong model and made matching 20x slower; contrast-enhanced
#: extraction images (``contrast_clip_limit``) doubled the keypoints but not the registrations.
#: docs/BENCHMARKS.md, "SfM registration".
THIRD_PASS = {
    "features": {"peak_threshold": 0.002},
    "matching": {"guided_matching": True},
    "mapping": {"abs_pose_min_num_inliers": 12, "abs_pose_min_inlier_ratio": 0.1},
}

#: SIFT options a preset's ``features`` may set (pycolmap's ``SiftExtractionOptions``; COLMAP's
#: defaults where absent)
SIFT_OPTIONS = ("peak_threshold", "edge_threshold", "first_octave", "num_octaves", "octave_resolution",
                "max_num_orientations")

#: The incremental mapper's thresholds a preset's ``mapping`` may set (pycolmap's
#: ``IncrementalPipelineOptions.mapper``; COLMAP's defaults where absent).
MAPPER_THRESHOLDS = ("init_min_num_inliers", "init_max_error", "init_min_tri_angle", "abs_pose_min_num_inliers",
                     "abs_pose_min_inlier_ratio", "abs_pose_max_error", "max_reg_trials")

#: With the matcher left to the preset ("auto"), sets of more images than this are matched
#: sequentially (each image with those 1, 2, 4, ... 2^(``sequential_overlap`` - 1) places after it in
#: name order: pycolmap's quadratic overlap) instead of
#: exhaustively: exhaustive matching grows with the square of the image count.  pycolmap 4.2.1's
#: other cheap matchers need a vocabulary tree (a download) or GPS positions.
AUTO_EXHAUSTIVE_MAX_IMAGES = 100

#: With the mapper left to cider ("auto"), sets of more images than this are mapped by COLMAP's
#: global mapper instead of the incremental one: on a 200-frame sequence the incremental mapper
#: took 83 % of SfM's time and the global one a fraction of that at the same pose error
#: (docs/BENCHMARKS.md, "SfM at scale").  Smaller sets keep the incremental mapper (not measured
#: better there).
AUTO_INCREMENTAL_MAX_IMAGES = 100


# --- the preset and the matcher ------------------------------------------------------------------

def resolve_conf(conf, matcher: str | None = None, max_image_size: int | None = None) -> dict:
    """The preset ``conf`` (a name of :data:`confs`, or a dict like them whose sections update
    the ``default`` preset's) with the overrides that are not None."""
    if isinstance(conf, str):
        cfg = copy.deepcopy(resolve_preset(STAGE, confs, conf))
    else:
        cfg = copy.deepcopy(confs["default"])
        for k, v in copy.deepcopy(dict(conf)).items():
            cfg.setdefault(k, {}).update(v)
    if matcher is not None:
        cfg["matching"]["matcher"] = matcher
    if max_image_size is not None:
        cfg["features"]["max_image_size"] = int(max_image_size)
    if cfg["matching"]["matcher"] not in MATCHERS:
        raise CiderError(f"unknown matcher '{cfg['matching']['matcher']}' (choose one of {', '.join(MATCHERS)})")
    return cfg


def auto_matcher(cfg: dict, num_images: int, explicit: str | None) -> dict:
    """``cfg`` with the preset's exhaustive matcher switched to sequential for large sets,
    unless the matcher was chosen explicitly (``explicit`` not None)."""
    if explicit is None and cfg["matching"]["matcher"] == "exhaustive" \
            and num_images > AUTO_EXHAUSTIVE_MAX_IMAGES:
        logger.info("sfm: %d images (> %d): sequential matching (--matcher exhaustive to override)",
                    num_images, AUTO_EXHAUSTIVE_MAX_IMAGES)
        cfg["matching"]["matcher"] = "sequential"
    return cfg


def auto_mapper(num_images: int, explicit: str | None) -> str:
    """The mapper: ``explicit`` when one was chosen (not None), else global for sets of more than
    :data:`AUTO_INCREMENTAL_MAX_IMAGES` images (when this pycolmap has it) and incremental below."""
    if explicit is not None:
        return explicit
    if num_images > AUTO_INCREMENTAL_MAX_IMAGES and hasattr(import_pycolmap(), "global_mapping"):
        logger.info("sfm: %d images (> %d): global mapping (--mapper incremental to override)",
                    num_images, AUTO_INCREMENTAL_MAX_IMAGES)
        return "global"
    return "incremental"


def second_pass_conf(cfg: dict) -> dict:
    """``cfg`` (a resolved preset) with :data:`SECOND_PASS`'s options over its sections."""
    return _over(cfg, SECOND_PASS)


def third_pass_conf(cfg: dict) -> dict:
    """``cfg`` (a resolved preset) with :data:`THIRD_PASS`'s options over its sections."""
    return _over(cfg, THIRD_PASS)


def third_pass_camera_model(camera_model: str) -> str:
    """The third pass's camera model: ``camera_model`` if it is a pinhole, else SIMPLE_PINHOLE.
    With a narrow field of view bundle adjustment cannot pin lens distortion down: on the dino
    (a 3310 px focal length on 640 px photos) it drove SIMPLE_RADIAL's k to -9 on the first
    pair, a camera the mapper then rejects as bogus, and registration stopped at 3 photos."""
    return camera_model if camera_model in colmap_io.PINHOLE_MODELS else "SIMPLE_PINHOLE"


def _over(cfg: dict, changes: dict) -> dict:
    out = copy.deepcopy(cfg)
    for section, options in changes.items():
        out.setdefault(section, {}).update(options)
    return out


# --- COLMAP's log and errors -----------------------------------------------------------------------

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


def pycolmap_error(what: str, e: Exception) -> CiderError:
    """``WHAT failed (the last line of pycolmap's message)``."""
    lines = str(e).strip().splitlines()
    return CiderError(f"{what} failed ({lines[-1] if lines else type(e).__name__})")


@contextlib.contextmanager
def reported_as(what: str):
    """A pycolmap exception inside the block becomes :func:`pycolmap_error` ``(what, e)``;
    a CiderError passes as it is."""
    try:
        yield
    except CiderError:
        raise
    except Exception as e:
        raise pycolmap_error(what, e) from None


# --- the steps -------------------------------------------------------------------------------------

def extract_features(database: Path, image_dir: Path, names: list[str], cfg: dict, camera_model: str,
                     single_camera: bool, num_threads: int, camera_mode=None, camera_params: str = "") -> None:
    """SIFT features of ``names`` into ``database`` (``cfg``: a preset's ``features``);
    ``camera_mode`` (a pycolmap.CameraMode) overrides the one ``single_camera`` picks;
    ``camera_params`` (COLMAP's comma-separated parameters of ``camera_model``) fixes the
    cameras' starting parameters, a focal-length prior."""
    pycolmap = import_pycolmap()

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    reader.camera_params = camera_params
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = int(cfg["max_image_size"])
    extraction.num_threads = int(num_threads)
    extraction.sift.max_num_features = int(cfg["max_num_features"])
    extraction.sift.domain_size_pooling = bool(cfg.get("domain_size_pooling", False))
    extraction.sift.estimate_affine_shape = bool(cfg.get("estimate_affine_shape", False))
    for key in SIFT_OPTIONS:
        if key in cfg:
            setattr(extraction.sift, key, type(getattr(extraction.sift, key))(cfg[key]))
    mode = pycolmap.CameraMode.PER_FOLDER if single_camera else pycolmap.CameraMode.AUTO
    if camera_mode is not None:
        mode = camera_mode
    pycolmap.extract_features(database, image_dir, image_names=names, camera_mode=mode,
                              reader_options=reader, extraction_options=extraction)


def extract_features_by_camera(database: Path, image_dir: Path, groups, cfg: dict, camera_model: str,
                               num_threads: int) -> None:
    """:func:`extract_features` with the cameras of ``groups`` (:class:`.photos.CameraGroup`):
    the photos of a group of several share one camera, and a group's ``focal`` (pixels) is its
    camera's focal-length prior (else COLMAP's, 1.2 x the longer side).  The photos of
    one-photo groups without a focal go in one call (one camera each), each other group in
    one of its own."""
    pycolmap = import_pycolmap()

    plain = [g.names[0] for g in groups if len(g.names) == 1 and g.focal is None]
    if plain:
        extract_features(database, image_dir, plain, cfg, camera_model, False, num_threads,
                         camera_mode=pycolmap.CameraMode.PER_IMAGE)
    for g in groups:
        if len(g.names) == 1 and g.focal is None:
            continue
        params = ""
        if g.focal is not None:
            w, h = g.size
            params = pycolmap.Camera.create_from_model_name(0, camera_model, float(g.focal), w, h).params_to_string()
        extract_features(database, image_dir, g.names, cfg, camera_model, False, num_threads,
                         camera_mode=pycolmap.CameraMode.SINGLE, camera_params=params)


def match_features(database: Path, cfg: dict, num_threads: int, spatial_pairing=None) -> None:
    """Match the features of ``database`` with ``cfg['matcher']`` (``cfg``: a preset's
    ``matching``; ``spatial_pairing``: pycolmap.SpatialPairingOptions for the spatial matcher,
    default COLMAP's)."""
    pycolmap = import_pycolmap()

    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = int(num_threads)
    options.guided_matching = bool(cfg.get("guided_matching", False))
    if "max_ratio" in cfg:  # Lowe's ratio test (COLMAP's default 0.8)
        options.sift.max_ratio = float(cfg["max_ratio"])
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


def map_images(database: Path, image_dir: Path, models_dir: Path, mapper: str, cfg: dict,
               num_threads: int, num_images: int, progress: bool) -> dict:
    """Incremental or global mapping into ``models_dir/N``; returns ``{N: pycolmap.Reconstruction}``
    (``cfg``: a preset's ``mapping``).  The incremental mapper shows a progress bar per model."""
    pycolmap = import_pycolmap()

    models_dir.mkdir(parents=True, exist_ok=True)
    if mapper == "global":
        options = pycolmap.GlobalPipelineOptions()
        options.num_threads = int(num_threads)
        options.random_seed = int(cfg.get("random_seed", -1))
        return pycolmap.global_mapping(database, image_dir, models_dir, options)

    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = int(num_threads)
    options.random_seed = int(cfg.get("random_seed", -1))
    for key in MAPPER_THRESHOLDS:
        if key in cfg:
            setattr(options.mapper, key, type(getattr(options.mapper, key))(cfg[key]))
    if "init_num_trials" in cfg:
        options.init_num_trials = int(cfg["init_num_trials"])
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


def undistort(model_dir: Path, image_dir: Path, dest: Path, num_threads: int):
    """Undistort a model to PINHOLE into ``dest`` (COLMAP layout); returns its SparseModel and
    the undistorted images' paths."""
    pycolmap = import_pycolmap()

    try:
        pycolmap.undistort_images(str(dest), str(model_dir), str(image_dir), output_type="COLMAP",
                                  num_threads=int(num_threads))
    except Exception as e:
        raise pycolmap_error(f"{model_dir}: undistortion", e) from None
    model = colmap_io.read_model(dest / SPARSE)
    return model, [dest / IMAGES / name for name in model.names]


# --- the models found ------------------------------------------------------------------------------

def model_stats(index, rec) -> dict:
    """``index``, ``registered`` images, ``points`` and ``mean_reprojection_error`` of a model."""
    return {"index": int(index), "registered": int(rec.num_reg_images()),
            "points": int(rec.num_points3D()),
            "mean_reprojection_error": float(rec.compute_mean_reprojection_error())}


def pick_largest(recs: dict) -> tuple[int, dict, list[dict]]:
    """The model with most registered images (the first on ties), its stats and the others'."""
    best = max(recs, key=lambda k: (recs[k].num_reg_images(), -k))
    stats = {k: model_stats(k, r) for k, r in recs.items()}
    return best, stats[best], [stats[k] for k in sorted(recs) if k != best]


OTHER_MODELS = "other_models"


def write_other_models(out: Path, run_dir: Path, recs: dict, others: list[dict], photos: Path,
                       num_threads: int, num_sources: int, min_points_per_view: int) -> None:
    """Write each model of ``others`` found in ``recs`` as a workspace ``OUT/other_models/INDEX``
    (``cider depth`` and ``cider fuse`` run on it as on OUT); earlier ones are replaced or removed.
    Each written model's entry of ``others`` gets ``workspace``: its folder, or None."""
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
            model, paths = undistort(kdir, photos, run_dir / f"undistorted-{k}", num_threads)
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
