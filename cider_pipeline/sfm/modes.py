"""SfM's three ways into a workspace, each one function returning a :class:`Mode`.

A mode reads its inputs and says, before any work, what its result depends on (``settings``
and ``inputs``: what the record compares) and how to make it (``reconstruct(run_dir, times)``,
which returns a :class:`Reconstructed`: a pinhole model and its images).  So the stage checks
its record once and writes its workspace once, whatever the mode:

* :func:`full_sfm`: the usable photos less duplicates, SIFT features, matching, mapping (a second and a
  third pass with stronger settings while photos stay unregistered), the largest model undistorted
  to PINHOLE;
* :func:`with_known_cameras` (``--cameras``): calibrated cameras, points by triangulation;
* :func:`import_colmap_model` (``--from-colmap``): an existing model, undistorted if needed.

pycolmap is imported through :func:`~cider_pipeline.utils.import_pycolmap` where it runs (the
reason is in :mod:`.colmap_steps`).
"""
from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..io import colmap as colmap_io
from ..utils import CiderError, file_fingerprint, import_pycolmap
from .colmap_steps import (auto_mapper, auto_matcher, extract_features_by_camera, map_images, match_features,
                           model_stats, pick_largest, reported_as, second_pass_conf, third_pass_camera_model,
                           third_pass_conf, undistort, write_other_models)
from .known_cameras import (TRIANGULATION, camera_inputs, cameras_hash, load_known_cameras,
                            triangulate_known)
from .photos import (MIN_REGISTERED, NEAR_DUPLICATE_MAD, camera_groups, check_single_camera, list_images,
                     prepare_photos, skip_duplicates, write_contrast_copies)

logger = logging.getLogger("cider")


@dataclass
class Reconstructed:
    """What a mode made: the pinhole model the workspace is written from, and what it found."""

    model: colmap_io.SparseModel  # PINHOLE cameras (no distortion), points, visibility, names
    image_paths: list[Path]  # the image of each of model.names, at its camera's size
    stats: dict  # model_stats of the model kept
    unregistered: list[str]  # photos without a pose (or, with known cameras, without a camera)
    skipped_images: list[dict] = field(default_factory=list)  # photos COLMAP could not read
    other_models: list[dict] = field(default_factory=list)  # model_stats of the models not kept
    move_images: bool = False  # the images are this run's own copies: moved into the workspace
    keep_intermediates: bool = True  # keep the run's database.db and models/ in OUT/sfm
    write_others: Callable[[Path], None] | None = None  # writes (or removes) OUT/other_models
    passes: list[dict] | None = None  # full SfM: each pass's SfmPass.record
    camera_groups: list[dict] | None = None  # full SfM: the kept pass's cameras (CameraGroup.record)


@dataclass
class Mode:
    """A way into a workspace: what its result depends on, and how to make it."""

    settings: dict  # the mode's settings, for the record
    inputs: dict  # fingerprints of the files it reads, for the record
    images_found: int  # image files found (usable or not)
    reconstruct: Callable[[Path, dict], Reconstructed]  # (run folder, stage times) -> result
    skipped_images: list[dict] = field(default_factory=list)  # unusable photos: name, reason
    cameras_unmatched: list[str] = field(default_factory=list)  # known cameras without a photo


@contextlib.contextmanager
def timed(times: dict, key: str):
    """``times[key]``: the seconds the block took."""
    t = time.perf_counter()
    yield
    times[key] = time.perf_counter() - t


# --- full SfM --------------------------------------------------------------------------------------

@dataclass
class SfmPass:
    """One pass of feature extraction, matching and mapping in its own folder."""

    number: int  # 1: the preset's settings; 2, 3: the stronger ones of .colmap_steps.SECOND_PASS, THIRD_PASS
    folder: Path  # holds database.db and models/N
    recs: dict  # {N: pycolmap.Reconstruction}
    in_db: set[str]  # the photos COLMAP read
    unreadable: list[dict]  # the photos it could not read (name, reason)
    cameras: list[dict]  # the photos' cameras (CameraGroup.record), as extraction made them
    seconds: float

    @property
    def registered(self) -> int:
        return max((r.num_reg_images() for r in self.recs.values()), default=0)

    @property
    def reprojection_error(self) -> float:
        """Mean reprojection error of the largest model (inf without one)."""
        if not self.recs:
            return float("inf")
        best = max(self.recs, key=lambda k: (self.recs[k].num_reg_images(), -k))  # as pick_largest
        return float(self.recs[best].compute_mean_reprojection_error())

    def record(self, kept: bool) -> dict:
        """The pass as the summary's ``passes`` reports it."""
        err = self.reprojection_error
        return {"pass": self.number, "registered": self.registered, "images": len(self.in_db),
                "mean_reprojection_error": None if err == float("inf") else round(err, 4),
                "cameras": len(self.cameras), "shared_cameras": sum(c["images"] > 1 for c in self.cameras),
                "focal_priors": sum(c["focal"] is not None for c in self.cameras),
                "seconds": round(self.seconds, 3), "kept": kept}


def full_sfm(image_dir: Path, cfg: dict, matcher: str | None, *, mapper: str | None, camera_model: str,
             single_camera: bool, all_models: bool, num_threads: int, progress: bool,
             num_sources: int, min_points_per_view: int, second_pass: bool = True) -> Mode:
    """SfM on the photos of ``image_dir`` with the resolved preset ``cfg`` (``matcher``: the
    one chosen explicitly, else None: see :func:`.colmap_steps.auto_matcher`; ``mapper`` the same,
    :func:`.colmap_steps.auto_mapper`).

    Its run makes a first pass with ``cfg`` in ``RUN/pass1`` (``database.db``, ``models/N``);
    when that leaves photos unregistered and ``second_pass`` is on, a second pass in
    ``RUN/pass2`` with :func:`.colmap_steps.second_pass_conf` and one camera per group of
    photos that agree (:func:`.photos.camera_groups`); when both leave photos unregistered, a
    third in ``RUN/pass3`` with :func:`.colmap_steps.third_pass_conf`, the same cameras, and
    :func:`.colmap_steps.third_pass_camera_model` (see :func:`run_passes`).  The pass whose
    largest model registers more photos is kept (ties: the lower mean reprojection error; an error below
    :data:`.photos.MIN_REGISTERED`), its database and models moved to ``RUN/``, its largest
    model undistorted; its other models are reported, and with ``all_models`` written as
    workspaces of their own.  The summary's ``passes`` reports each pass.
    """
    names, skipped = list_images(image_dir)
    names, duplicates = skip_duplicates(image_dir, names)
    skipped = skipped + duplicates
    cfg = auto_matcher(cfg, len(names), matcher)
    mapper = auto_mapper(len(names), mapper)
    strong, third = second_pass_conf(cfg), third_pass_conf(cfg)
    third_model = third_pass_camera_model(camera_model)
    extra = [(2, strong, camera_model, "DSP-SIFT with affine shapes, shared cameras"),
             (3, third, third_model, f"more keypoints, guided matching, fewer inliers to register, {third_model}")
             ] if second_pass else []
    settings = {"mode": "sfm", "conf": cfg, "mapper": mapper, "camera_model": camera_model,
                "single_camera": bool(single_camera), "second_pass": strong if second_pass else None,
                "third_pass": dict(third, camera_model=third_model) if second_pass else None,
                "near_duplicate_mad": NEAR_DUPLICATE_MAD}
    if all_models:
        settings["all_models"] = True

    def reconstruct(run_dir: Path, times: dict) -> Reconstructed:
        photos = run_dir / "photos"  # what COLMAP reads: upright 8-bit RGB, same names
        if single_camera:
            check_single_camera(image_dir, names)
        prepare_photos(image_dir, photos, names)
        first = _sfm_pass(1, run_dir / "pass1", image_dir, photos, names, cfg, mapper=mapper,
                          camera_model=camera_model, cameras="single" if single_camera else "exif",
                          num_threads=num_threads, progress=progress, times=times)
        passes = run_passes(first, extra, lambda number, conf, model: _sfm_pass(
            number, run_dir / f"pass{number}", image_dir, photos, names, conf, mapper=mapper,
            camera_model=model, cameras="single" if single_camera else "agree", num_threads=num_threads,
            progress=progress, times=times))
        kept = pick_pass(passes)
        if len(passes) > 1:
            logger.info("sfm: %s; keeping pass %d",
                        ", ".join(f"pass {p.number} registered {p.registered}" for p in passes), kept.number)
        for name in ("database.db", "models"):
            (kept.folder / name).rename(run_dir / name)
        recs = kept.recs
        best, stats, others = _keep_largest(recs, image_dir, len(names))
        unregistered = _unregistered(recs[best], names, kept.in_db)
        with timed(times, "undistort"):
            model, paths = undistort(_model_dir(run_dir, recs, best), photos, run_dir / "undistorted", num_threads)
        return Reconstructed(
            model, paths, stats, unregistered, skipped_images=kept.unreadable, other_models=others,
            move_images=True, passes=[p.record(p is kept) for p in passes], camera_groups=kept.cameras,
            write_others=lambda out: write_other_models(
                out, run_dir, recs if all_models else {}, others, photos, num_threads, num_sources,
                min_points_per_view))

    inputs = _image_inputs(image_dir, names + [d["name"] for d in duplicates])  # a changed copy counts
    return Mode(settings, inputs, len(names) + len(skipped), reconstruct, skipped_images=skipped)


def run_passes(first: SfmPass, extra: list[tuple], run_pass: Callable[[int, dict, str], SfmPass]
               ) -> list[SfmPass]:
    """``first`` and the passes of ``extra`` (``(number, conf, camera_model, what)`` each, in
    order) that ``run_pass(number, conf, camera_model)`` makes while the best pass so far
    (:func:`pick_pass`) leaves photos unregistered."""
    passes = [first]
    for number, conf, model, what in extra:
        best = pick_pass(passes)
        if best.registered >= len(best.in_db):
            break
        logger.warning("sfm: %d of %d photos registered; pass %d with stronger settings (%s)",
                       best.registered, len(best.in_db), number, what)
        passes.append(run_pass(number, conf, model))
    return passes


def pick_pass(passes: list[SfmPass]) -> SfmPass:
    """The pass whose largest model registers most photos; on ties the lower mean reprojection
    error, then the earlier pass."""
    return max(passes, key=lambda p: (p.registered, -p.reprojection_error, -p.number))


def _sfm_pass(number: int, folder: Path, image_dir: Path, photos: Path, names: list[str], cfg: dict, *,
              mapper: str, camera_model: str, cameras: str, num_threads: int, progress: bool,
              times: dict) -> SfmPass:
    """Features, matching and mapping of ``photos`` with ``cfg`` into ``folder``, the cameras
    grouped as :func:`.photos.camera_groups` does with ``cameras``.  The steps' seconds go
    into ``times`` (``extract``, ``match``, ``map``; ``extract_2`` ... for the second pass)."""
    t0 = time.perf_counter()
    folder.mkdir(parents=True)
    database = folder / "database.db"
    suffix = "" if number == 1 else f"_{number}"
    groups = camera_groups(image_dir, photos, names, cameras)
    logger.info("sfm: pass %d: extracting features from %d images (%d cameras)", number, len(names), len(groups))
    with timed(times, "extract" + suffix), reported_as(f"{image_dir}: feature extraction"):
        clip = cfg["features"].get("contrast_clip_limit")
        source = photos if clip is None else write_contrast_copies(photos, folder / "features", names, clip)
        extract_features_by_camera(database, source, groups, cfg["features"], camera_model, num_threads)
    in_db, unreadable = _images_read_by_colmap(database, image_dir, names, warn=number == 1)
    logger.info("sfm: pass %d: matching (%s)", number, cfg["matching"]["matcher"])
    with timed(times, "match" + suffix), reported_as(f"{database}: feature matching"):
        match_features(database, cfg["matching"], num_threads)
    logger.info("sfm: pass %d: %s mapping", number, mapper)
    with timed(times, "map" + suffix), reported_as(f"{image_dir}: {mapper} mapping"):
        recs = map_images(database, photos, folder / "models", mapper, cfg["mapping"],
                          num_threads, len(in_db), progress)
    return SfmPass(number, folder, recs, in_db, unreadable, [g.record() for g in groups],
                   time.perf_counter() - t0)


def _images_read_by_colmap(database: Path, image_dir: Path, names: list[str], warn: bool = True
                           ) -> tuple[set[str], list[dict]]:
    """The names in COLMAP's database, and a ``{'name', 'reason'}`` for each photo not in it
    (warned about with ``warn``)."""
    pycolmap = import_pycolmap()

    db = pycolmap.Database.open(database)
    try:
        in_db = {im.name for im in db.read_all_images()}
    finally:
        db.close()
    unreadable = []
    for s in names:
        if s not in in_db:
            if warn:
                logger.warning("skipping %s: COLMAP could not read it", image_dir / s)
            unreadable.append({"name": s, "reason": f"{image_dir / s}: COLMAP could not read it"})
    return in_db, unreadable


def _keep_largest(recs: dict, image_dir: Path, num_images: int) -> tuple[int, dict, list[dict]]:
    """:func:`.colmap_steps.pick_largest`, the other models warned about; an error when there is
    no model or the largest has too few images."""
    if not recs:
        raise CiderError(f"{image_dir}: SfM found no model (the photos may not overlap enough, "
                         "or lack texture); try more photos, the 'high' preset or the exhaustive matcher")
    best, stats, others = pick_largest(recs)
    for m in others:
        logger.warning("sfm: also found model %d with %d images (%d points); keeping model %d "
                       "with %d images", m["index"], m["registered"], m["points"], best, stats["registered"])
    if stats["registered"] < MIN_REGISTERED:
        raise CiderError(f"{image_dir}: SfM registered only {stats['registered']} of "
                         f"{num_images} images (need {MIN_REGISTERED}); the photos may not "
                         "overlap enough: try more photos or the 'high' preset")
    return best, stats, others


def _unregistered(rec, names: list[str], in_db: set[str]) -> list[str]:
    """The photos COLMAP read that the model ``rec`` did not register (warned about)."""
    registered = {im.name for im in rec.images.values() if im.has_pose}
    unregistered = [s for s in names if s in in_db and s not in registered]
    if unregistered:
        logger.warning("sfm: %d image(s) not registered: %s", len(unregistered),
                       ", ".join(unregistered[:10]) + (" ..." if len(unregistered) > 10 else ""))
    return unregistered


def _model_dir(run_dir: Path, recs: dict, index: int) -> Path:
    """``RUN/models/INDEX``, where pycolmap writes model ``index`` (written here if it did not)."""
    d = run_dir / "models" / str(index)
    if not (d / "images.bin").is_file():
        d.mkdir(parents=True, exist_ok=True)
        recs[index].write(str(d))
    return d


# --- known cameras ---------------------------------------------------------------------------------

def with_known_cameras(image_dir: Path, cameras: Path, cfg: dict, matcher: str | None, *,
                       num_threads: int) -> Mode:
    """The photos of ``image_dir`` with the calibrated cameras of ``cameras`` (see
    :mod:`.known_cameras`): photos without a camera are reported and skipped, the others are
    given to COLMAP at their size, and its run triangulates ``RUN/models/0`` with the cameras
    held fixed."""
    photos_found, skipped = list_images(image_dir)
    known, no_camera, cameras_unmatched = load_known_cameras(cameras, image_dir, photos_found)
    names = sorted(known)
    cfg = auto_matcher(cfg, len(names), matcher)
    inputs = _image_inputs(image_dir, names)
    inputs.update(camera_inputs(cameras))
    settings = {"mode": "cameras", "cameras_from": str(cameras.resolve()),
                "cameras_hash": cameras_hash(known), "features": cfg["features"],
                "matching": cfg["matching"], "triangulation": TRIANGULATION,
                "random_seed": cfg["mapping"].get("random_seed", -1)}

    def reconstruct(run_dir: Path, times: dict) -> Reconstructed:
        photos = run_dir / "photos"
        prepare_photos(image_dir, photos, names, max_side=None)  # sizes fixed by the cameras
        model, rec, unreadable = triangulate_known(run_dir, image_dir, known, cfg, num_threads, times,
                                                   colmap_dir=photos)
        stats = model_stats(0, rec)
        logger.info("sfm: %d points triangulated (mean reprojection error %.2f px)",
                    stats["points"], stats["mean_reprojection_error"])
        return Reconstructed(model, [photos / s for s in model.names], stats, no_camera,
                             skipped_images=unreadable)

    return Mode(settings, inputs, len(photos_found) + len(skipped), reconstruct,
                skipped_images=skipped, cameras_unmatched=cameras_unmatched)


# --- an imported COLMAP model ----------------------------------------------------------------------

def import_colmap_model(image_dir: Path, model_dir: Path, *, num_threads: int) -> Mode:
    """The posed images of the COLMAP model ``model_dir`` (names relative to ``image_dir``):
    undistorted to PINHOLE when its cameras have distortion, else used as they are.  Nothing
    is kept in ``OUT/sfm``."""
    rec = colmap_io.load_reconstruction(model_dir)
    names = sorted(im.name for im in rec.images.values() if im.has_pose)
    if len(names) < MIN_REGISTERED:
        raise CiderError(f"{model_dir}: the model has {len(names)} registered image(s); "
                         f"need at least {MIN_REGISTERED}")
    missing = [s for s in names if not (image_dir / s).is_file()]
    if missing:
        raise CiderError(f"{image_dir / missing[0]}: image of the COLMAP model is missing "
                         f"({len(missing)} of {len(names)} missing; pass the folder the model's "
                         "image names are relative to)")
    inputs = _image_inputs(image_dir, names)
    inputs.update({f"model/{p.name}": file_fingerprint(p) for p in sorted(model_dir.iterdir())
                   if p.is_file() and p.suffix in (".bin", ".txt")})

    def reconstruct(run_dir: Path, times: dict) -> Reconstructed:
        with timed(times, "undistort"):
            if colmap_io.needs_undistortion(rec):
                logger.info("sfm: undistorting the COLMAP model %s to PINHOLE", model_dir)
                model, paths = undistort(model_dir, image_dir, run_dir / "undistorted", num_threads)
            else:
                model = colmap_io.reconstruction_to_model(rec, source=str(model_dir))
                paths = [image_dir / s for s in model.names]
        unregistered = sorted(im.name for im in rec.images.values() if not im.has_pose)
        return Reconstructed(model, paths, model_stats(0, rec), unregistered, keep_intermediates=False)

    return Mode({"mode": "colmap"}, inputs, len(rec.images), reconstruct)


def _image_inputs(image_dir: Path, names: list[str]) -> dict[str, str]:
    """``{name: fingerprint}`` of the photos ``names`` (for the record's inputs)."""
    return {s: file_fingerprint(image_dir / s) for s in names}
