"""Known cameras: SfM's points triangulated with calibrated poses and intrinsics held fixed.

``cider sfm --cameras PATH`` reads a camera file or folder (:func:`camera_file_format`: any
format of :func:`~cider_pipeline.io.gtcams.read_gt_cameras`), pairs the photos with its
cameras by name or stem (:func:`match_images_to_cameras`, :func:`load_known_cameras`: sizes
must agree), and :func:`triangulate_known` extracts and matches features, writes the known
intrinsics into COLMAP's database, and triangulates with the cameras fixed (checking that
COLMAP did not move them).  pycolmap is imported through
:func:`~cider_pipeline.utils.import_pycolmap` where it runs (see :mod:`.colmap_steps`).
"""
from __future__ import annotations

import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..geometry import Camera
from ..io import colmap as colmap_io
from ..io.gtcams import read_gt_cameras
from ..io.images import is_image_name
from ..utils import CiderError, file_fingerprint, import_pycolmap, match_by_name, settings_hash
from ..workspace import image_size
from .colmap_steps import extract_features, match_features, pycolmap_error
from .photos import MIN_REGISTERED

logger = logging.getLogger("cider")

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


def camera_inputs(cameras: Path) -> dict[str, str]:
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


def cameras_hash(known: dict[str, Camera]) -> str:
    """A fingerprint of the cameras as read (intrinsics, pose, size), for the record's settings."""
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
    from ``colmap_dir`` (default ``image_dir``; see :func:`.photos.prepare_photos`), messages name
    those of ``image_dir``.
    """
    pycolmap = import_pycolmap()

    colmap_dir = Path(image_dir if colmap_dir is None else colmap_dir)

    database = run_dir / "database.db"
    names = sorted(known)
    logger.info("sfm: extracting features from %d images with known cameras", len(names))
    t = time.perf_counter()
    try:
        extract_features(database, colmap_dir, names, cfg["features"], "PINHOLE", False, num_threads,
                         camera_mode=pycolmap.CameraMode.PER_IMAGE)
    except Exception as e:
        raise pycolmap_error(f"{image_dir}: feature extraction", e) from None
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
        match_features(database, cfg["matching"], num_threads, spatial_pairing=pairing)
    except CiderError:
        raise
    except Exception as e:
        raise pycolmap_error(f"{database}: feature matching", e) from None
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
        raise pycolmap_error(f"{image_dir}: triangulation with known cameras", e) from None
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
