"""Structure from motion: photos in, a cider workspace (COLMAP dense workspace + MVSNet files) out.

:func:`main` is the stage, a short chain of steps: check the options, take one of three modes
(:mod:`.modes`), skip it if its record says the workspace is up to date, else run it and write
the workspace, keep the intermediates, write the record.

A video (:mod:`.video`) becomes its frames in ``OUT/sfm/frames`` first, then full SfM on them.

The modes, each a function that reads its inputs, says what its result depends on, and makes
a pinhole model with its images:

* **full SfM** (the default, :func:`.modes.full_sfm`): the usable photos (:mod:`.photos`:
  unreadable, tiny and duplicate ones skipped with a warning; upright 8-bit RGB copies for
  COLMAP), then with pycolmap (:mod:`.colmap_steps`) SIFT features, matching (exhaustive,
  sequential or spatial), incremental or global mapping, and when that leaves photos
  unregistered a second pass with stronger settings, the pass that registers more kept in
  ``OUT/sfm/`` (``database.db``,
  ``models/N``: the model with most registered images is kept, the others are reported, and
  with ``all_models`` written as workspaces ``OUT/other_models/N``), undistortion to PINHOLE;
* **known cameras** (``cameras=PATH``, :mod:`.known_cameras`): calibrated cameras matched to the
  photos by name, the points triangulated with the cameras held fixed (``OUT/sfm/models/0``),
  the photos copied as they are (no distortion);
* **an imported COLMAP model** (``from_colmap=MODEL_DIR``, :func:`.modes.import_colmap_model`):
  undistorted to PINHOLE if its cameras have distortion.

All three end in the same tail: :func:`.workspace_writer.write_workspace_from_cameras` writes
``images/``, ``sparse/``, ``cams/``, ``pair.txt`` and ``image_names.txt`` (the layout of
:mod:`cider_pipeline.workspace`), with source views and depth ranges from
:mod:`cider_pipeline.views`.

**Where SfM chooses its matcher:** :mod:`.colmap_steps`.  The preset's matcher
(:data:`~.colmap_steps.confs`, exhaustive in every preset), ``--matcher`` over it
(:func:`~.colmap_steps.resolve_conf`), and, when none was chosen, sequential instead of
exhaustive above :data:`~.colmap_steps.AUTO_EXHAUSTIVE_MAX_IMAGES` images
(:func:`~.colmap_steps.auto_matcher`); :func:`~.colmap_steps.match_features` runs it.

Resume: ``OUT/records/sfm.json`` holds the settings, the inputs' fingerprints and the summary;
a rerun with the same settings and inputs whose outputs exist returns the recorded summary
(``'skipped': True``) unless ``overwrite``.  Reruns build everything in staging folders and only
then replace the previous outputs, so a failed or interrupted run leaves the last good
workspace as it was.  The stage holds the workspace lock (:func:`cider_pipeline.stage.running`;
a caller that holds it already, as the CLI does, goes straight in).
"""
from __future__ import annotations

import contextlib
import json
import logging
import shutil
import tempfile
import time
from pathlib import Path

from .. import stage
from ..utils import CiderError, import_pycolmap, settings_hash
from ..workspace import IMAGES, SFM
from .colmap_steps import colmap_log, confs, resolve_conf
from .modes import Mode, Reconstructed, full_sfm, import_colmap_model, with_known_cameras
from .photos import list_images, prepare_photos
from .video import VIDEO_EXTENSIONS, extract_frames, is_video
from .workspace_writer import (STAGE, replace_outputs, workspace_complete, workspace_files,
                               write_workspace_from_cameras)

# the stage and the names other code reaches through ``sfm.``: its presets, the photo listing
# and normalising every stage relies on, the workspace writer
__all__ = ["main", "confs", "resolve_conf", "list_images", "prepare_photos", "write_workspace_from_cameras"]

logger = logging.getLogger("cider")

MAPPERS = ("incremental", "global")


def main(image_dir, out_dir, conf="default", *, matcher: str | None = None,
         mapper: str | None = None, camera_model: str = "SIMPLE_RADIAL",
         single_camera: bool = False, max_image_size: int | None = None, num_threads: int = -1,
         from_colmap=None, min_points_per_view: int = 10, num_sources: int = 10,
         overwrite: bool = False, verbose: bool = False, progress: bool = True,
         cameras=None, all_models: bool = False, second_pass: bool = True,
         frames: int | None = None) -> dict:
    """Run SfM on the photos of ``image_dir`` (or import ``from_colmap``) into the workspace ``out_dir``.

    ``conf`` is a preset of :data:`confs` (``matcher`` and ``max_image_size`` override it).
    ``cameras`` (a camera file or folder in any format of
    :func:`~cider_pipeline.io.gtcams.read_gt_cameras`: Middlebury ``*_par.txt``, Strecha
    ``*.camera``, DTU ``cameras.npz``, a PINHOLE COLMAP model) replaces SfM by these calibrated
    cameras: images are matched to cameras by name (else stem; the others are reported and
    skipped), copied as they are (pinhole, no distortion; sizes must agree), and the sparse
    points come from SIFT features, matching (the preset's matcher; ``spatial`` pairs by the
    camera centres) and triangulation with the poses and intrinsics held fixed
    (``OUT/sfm/database.db``, ``OUT/sfm/models/0``).  ``camera_model``, ``single_camera``
    and ``mapper`` do not apply then.  ``mapper`` None: incremental, global above
    :data:`~.colmap_steps.AUTO_INCREMENTAL_MAX_IMAGES` images (:func:`~.colmap_steps.auto_mapper`).

    ``image_dir`` may be a video file (:data:`.video.VIDEO_EXTENSIONS`): its frames, chosen by
    camera motion and sharpness (``frames``: how many), are written to ``OUT/sfm/frames`` and
    taken as the photos, matched sequentially unless ``matcher`` says otherwise.

    Full SfM makes a second pass with stronger settings when the first leaves photos
    unregistered (``second_pass``; see :func:`.modes.full_sfm`) and keeps the pass that
    registers more.

    Returns a summary dict (also stored in ``OUT/records/sfm.json``): ``images`` (image files
    found), ``images_skipped`` (unreadable: name, reason), ``registered``, ``unregistered``
    (names), ``model`` and ``other_models`` (index, registered, points, reprojection error;
    with ``all_models``, ``workspace``: where the model was written as a workspace of its own,
    ``OUT/other_models/INDEX``, or None when it has too few images or views),
    ``views`` (number of accepted views), ``view_names`` (view i = line i of image_names.txt),
    ``accepted`` (indices), ``rejected`` (index, name, reason), ``num_points``,
    ``stage_times`` (seconds), ``skipped`` (True when the recorded result was up to date),
    ``cameras_from`` (the ``cameras`` path, or None) and ``cameras_unmatched`` (cameras of
    ``cameras`` without an image), ``passes`` (full SfM: each pass's number, ``registered``,
    ``images`` COLMAP read, ``mean_reprojection_error``, ``cameras``, ``shared_cameras``,
    ``focal_priors`` (cameras with an EXIF focal length), ``seconds`` and whether it was
    ``kept``; None in the other modes), ``video`` (when ``image_dir`` is a video: its frames'
    record, see :func:`.video.extract_frames`; else None), ``camera_groups`` (full SfM: the kept pass's cameras:
    ``images``, ``size``, ``focal`` prior in pixels or None, ``focal_from``, the first
    ``names``).  With ``cameras``, ``registered`` counts the images that have
    a camera and ``unregistered`` lists those without one.
    Raises CiderError for bad input (missing folder, too few images, failed reconstruction).
    """
    t_start = time.perf_counter()
    image_dir, out = Path(image_dir), Path(out_dir)
    check_options(image_dir, out, from_colmap=from_colmap, cameras=cameras, mapper=mapper,
                  camera_model=camera_model, frames=frames)
    video = None
    if is_video(image_dir):  # its frames are the photos, matched in time order
        with stage.running(out):
            image_dir, video = extract_frames(image_dir, out, max_frames=frames, progress=progress)
        matcher = matcher or "sequential"

    t = time.perf_counter()
    if from_colmap is not None:
        mode = import_colmap_model(image_dir, Path(from_colmap), num_threads=num_threads)
    elif cameras is not None:
        mode = with_known_cameras(image_dir, Path(cameras), resolve_conf(conf, matcher, max_image_size),
                                  matcher, num_threads=num_threads)
    else:
        mode = full_sfm(image_dir, resolve_conf(conf, matcher, max_image_size), matcher, mapper=mapper,
                        camera_model=camera_model, single_camera=single_camera, all_models=all_models,
                        num_threads=num_threads, progress=progress, num_sources=num_sources,
                        min_points_per_view=min_points_per_view, second_pass=second_pass)
    settings = _jsonable({**mode.settings,  # and the writer's, the same in every mode
                          "min_points_per_view": int(min_points_per_view), "num_sources": int(num_sources)})
    times = {"inputs": time.perf_counter() - t}

    with stage.running(out):
        run = stage.Stage(out, STAGE, settings=settings, inputs=mode.inputs, overwrite=overwrite)
        done = run.up_to_date(check=lambda record: workspace_complete(out, record.get("summary", {}))
                              and not run.damaged(record.get("outputs")))
        if done:
            return {**done["summary"], "skipped": True}
        with run_folder(out) as run_dir:
            with colmap_log(verbose):
                result = mode.reconstruct(run_dir, times)
            views = write_results(out, run_dir, result, times, num_sources=num_sources,
                                  min_points_per_view=min_points_per_view)
        times["total"] = time.perf_counter() - t_start
        summary = summarise(image_dir, out, mode, result, views, times, from_colmap=from_colmap,
                            cameras=cameras, video=video)
        run.write_record(settings=settings, settings_hash=settings_hash(settings), inputs=mode.inputs,
                         summary=summary, outputs=run.fingerprints(workspace_files(out, summary)))
    logger.info("sfm: %d of %d images registered, %d views accepted, %d points -> %s (%.1f s)",
                summary["registered"], summary["images"], summary["views"], summary["num_points"],
                out, times["total"])
    return summary


# --- the steps of main -----------------------------------------------------------------------------

def check_options(image_dir: Path, out: Path, *, from_colmap, cameras, mapper: str, camera_model: str,
                  frames: int | None = None) -> None:
    """One-line errors for options that contradict each other or that pycolmap does not know,
    before anything is read."""
    pycolmap = import_pycolmap()  # on use, and through import_pycolmap: see .colmap_steps

    if cameras is not None and from_colmap is not None:
        raise CiderError("give known cameras or a COLMAP model to import, not both")
    if is_video(image_dir) and (cameras is not None or from_colmap is not None):
        raise CiderError(f"{image_dir}: a video takes full SfM only (not --cameras or --from-colmap)")
    if frames is not None and not is_video(image_dir):
        raise CiderError(f"{image_dir}: --frames is for a video; this is not one "
                         f"(video files: {', '.join(sorted(VIDEO_EXTENSIONS))})")
    if mapper is not None and mapper not in MAPPERS:
        raise CiderError(f"unknown mapper '{mapper}' (choose one of {', '.join(MAPPERS)})")
    if mapper == "global" and not hasattr(pycolmap, "global_mapping"):
        raise CiderError(f"this pycolmap ({pycolmap.__version__}) has no global mapper; use --mapper incremental")
    models = [m for m in pycolmap.CameraModelId.__members__ if m not in ("INVALID", "EQUIRECTANGULAR")]
    if camera_model not in models:
        raise CiderError(f"unknown camera model '{camera_model}' (choose one of {', '.join(models)})")
    if image_dir.exists() and (out / IMAGES).exists() and image_dir.resolve() == (out / IMAGES).resolve():
        raise CiderError(f"{image_dir}: the photos must not be in the workspace's own images/ folder "
                         "(it is replaced by the undistorted images); move them elsewhere")


@contextlib.contextmanager
def run_folder(out: Path):
    """A fresh ``OUT/sfm/.run-XXXX`` for the run's files, removed at the end whatever happens
    (what is kept was moved out of it before)."""
    sfm_dir = out / SFM
    sfm_dir.mkdir(parents=True, exist_ok=True)
    run_dir = Path(tempfile.mkdtemp(prefix=".run-", dir=sfm_dir))
    try:
        yield run_dir
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


def write_results(out: Path, run_dir: Path, result: Reconstructed, times: dict, *, num_sources: int,
                  min_points_per_view: int) -> dict:
    """The tail every mode shares: the workspace from the mode's model (the writer's summary is
    returned), the other models' workspaces (full SfM), and the run's database and models kept
    in ``OUT/sfm``."""
    t = time.perf_counter()
    m = result.model
    views = write_workspace_from_cameras(out, result.image_paths, m.cameras, m.points, m.visibility,
                                         names=m.names, colors=m.colors, observations=m.observations,
                                         num_sources=num_sources, min_points_per_view=min_points_per_view,
                                         move_images=result.move_images)
    times["write"] = time.perf_counter() - t
    if result.write_others is not None:
        result.write_others(out)
    if result.keep_intermediates:
        replace_outputs(run_dir, out / SFM, ["database.db", "models"])
    return views


def summarise(image_dir: Path, out: Path, mode: Mode, result: Reconstructed, views: dict, times: dict, *,
              from_colmap, cameras, video=None) -> dict:
    """The stage's summary (see :func:`main`)."""
    return {
        "out_dir": str(out),
        "image_dir": str(image_dir),
        "from_colmap": None if from_colmap is None else str(from_colmap),
        "cameras_from": None if cameras is None else str(cameras),
        "cameras_unmatched": mode.cameras_unmatched,
        "images": mode.images_found,
        "images_skipped": mode.skipped_images + result.skipped_images,
        "registered": len(result.model.names),
        "unregistered": result.unregistered,
        "model": result.stats,
        "other_models": result.other_models,
        "passes": result.passes,
        "video": video,
        "camera_groups": result.camera_groups,
        "views": len(views["accepted"]),
        "view_names": views["view_names"],
        "accepted": views["accepted"],
        "rejected": views["rejected"],
        "num_points": views["num_points"],
        "stage_times": {k: round(v, 3) for k, v in times.items()},
        "skipped": False,
    }


def _jsonable(obj):
    return json.loads(json.dumps(obj, default=str))
