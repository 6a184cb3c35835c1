"""COLMAP files: sparse models (read and write, through pycolmap) and dense ``.bin`` arrays.

Sparse models are read into the package's one camera convention
(:class:`cider_pipeline.geometry.Camera`, via :func:`~cider_pipeline.geometry.camera_from_colmap`)
plus the 3D points and which points each view sees.  Views are the *registered* images,
in name order.

Dense arrays (``stereo/depth_maps/*.bin``, ``stereo/normal_maps/*.bin``) use COLMAP's
``mvs::Mat`` format (``src/colmap/mvs/mat.h``): the ASCII header ``WIDTH&HEIGHT&CHANNELS&``
followed by float32 little-endian values, element ``(row, col, channel)`` at
``channel * W * H + row * W + col``, i.e. one plane per channel, each plane row after row.
(For an ``H x W x C`` numpy array this is ``array.transpose(2, 0, 1)`` in C order, which is
what COLMAP's ``read_write_dense.py`` means by reading ``(W, H, C)`` in Fortran order.)
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry import Camera, camera_from_colmap
from ..utils import CiderError, atomic_path, import_pycolmap

# Models whose cameras are plain pinholes: read as they are.  Any other model must be
# undistorted first (``pycolmap.undistort_images``), see :func:`needs_undistortion`.
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
MODEL_FILES = ("cameras", "images", "points3D")


@dataclass
class SparseModel:
    """The registered views of a COLMAP model, in name order, and its 3D points.

    ``visibility[i]`` holds the indices (into ``points``) of the points view ``i`` observes;
    ``observations[i][k]`` is the pixel (u, v) where view ``i`` observes point
    ``visibility[i][k]`` (same pixel convention as the cameras); ``colors`` is (P, 3) uint8.
    """

    cameras: list[Camera]
    points: np.ndarray
    visibility: list[np.ndarray]
    names: list[str]
    colors: np.ndarray | None = None
    observations: list[np.ndarray] | None = None


def _model_name(camera) -> str:
    m = camera.model
    return m.name if hasattr(m, "name") else str(m)


def check_model_dir(path) -> Path:
    """Raise CiderError unless ``path`` holds a COLMAP model (binary or text)."""
    path = Path(path)
    if not path.is_dir():
        raise CiderError(f"{path}: COLMAP model folder does not exist")
    for ext in (".bin", ".txt"):
        if all((path / f"{n}{ext}").is_file() for n in MODEL_FILES):
            return path
    found = sorted(p.name for p in path.iterdir())[:8]
    hint = " (it has a 'sparse' subfolder: pass that, or sparse/0)" if (path / "sparse").is_dir() else ""
    raise CiderError(f"{path}: not a COLMAP model (need cameras, images and points3D as .bin or "
                     f".txt; found {', '.join(found) or 'nothing'}){hint}")


def load_reconstruction(path):
    """A ``pycolmap.Reconstruction`` from a model folder, or CiderError naming the folder."""
    pycolmap = import_pycolmap()

    path = check_model_dir(path)
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as e:  # pycolmap raises RuntimeError/ValueError for corrupt files
        msg = str(e).strip().splitlines()
        raise CiderError(f"{path}: cannot read COLMAP model ({msg[-1] if msg else type(e).__name__})") from None


def needs_undistortion(rec) -> bool:
    """Whether any camera of a model (path or pycolmap.Reconstruction) is not a plain pinhole."""
    if not hasattr(rec, "cameras"):
        rec = load_reconstruction(rec)
    return any(_model_name(c) not in PINHOLE_MODELS for c in rec.cameras.values())


def reconstruction_to_model(rec, source: str = "model") -> SparseModel:
    """Convert a pycolmap.Reconstruction whose cameras are pinholes into a :class:`SparseModel`."""
    for cam in rec.cameras.values():
        name = _model_name(cam)
        if name not in PINHOLE_MODELS:
            raise CiderError(f"{source}: camera {cam.camera_id} has model {name}; cider needs "
                             "undistorted PINHOLE cameras (undistort with COLMAP's image_undistorter, "
                             "or let 'cider sfm --from-colmap' do it)")
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not images:
        raise CiderError(f"{source}: the model has no registered images")
    point_ids = np.array(sorted(rec.point3D_ids()), dtype=np.int64)
    index_of = {int(pid): k for k, pid in enumerate(point_ids)}
    if len(point_ids):
        points = np.array([rec.points3D[int(pid)].xyz for pid in point_ids], dtype=np.float64)
        colors = np.array([rec.points3D[int(pid)].color for pid in point_ids], dtype=np.uint8)
    else:
        points = np.zeros((0, 3))
        colors = np.zeros((0, 3), dtype=np.uint8)
    cameras, visibility, observations = [], [], []
    for im in images:
        cameras.append(camera_from_colmap(rec.cameras[im.camera_id], im))
        obs = list(im.get_observation_points2D())
        visibility.append(np.array([index_of[int(p.point3D_id)] for p in obs], dtype=np.int64))
        observations.append(np.array([p.xy for p in obs], dtype=np.float64).reshape(-1, 2))
    return SparseModel(cameras=cameras, points=points, visibility=visibility,
                       names=[im.name for im in images], colors=colors, observations=observations)


def read_model(path) -> SparseModel:
    """Read a COLMAP sparse model folder (binary or text) with PINHOLE/SIMPLE_PINHOLE cameras.

    Raises CiderError for a missing or unreadable model and for distorted camera models.
    """
    rec = load_reconstruction(path)
    return reconstruction_to_model(rec, source=str(path))


def build_reconstruction(cameras: list[Camera], points: np.ndarray, visibility: list[np.ndarray],
                         names: list[str], colors: np.ndarray | None = None,
                         observations: list[np.ndarray] | None = None, skew_tol: float = 1e-3):
    """A ``pycolmap.Reconstruction`` of pinhole ``cameras`` (view i gets image id i + 1).

    Views with identical intrinsics and size share one COLMAP camera.  Without
    ``observations`` the 2D points are the projections of the visible 3D points.  COLMAP's
    PINHOLE has no skew: a skew up to ``skew_tol * fx`` is dropped, a larger one is an error.
    """
    pycolmap = import_pycolmap()

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    rec = pycolmap.Reconstruction()
    cam_ids: dict[tuple, int] = {}
    for i, (cam, name) in enumerate(zip(cameras, names)):
        K = cam.K
        if abs(K[0, 1]) > skew_tol * abs(K[0, 0]) or abs(K[1, 0]) > 1e-9 or \
                np.abs(K[2] - [0, 0, 1]).max() > 1e-9:
            raise CiderError(f"{name}: intrinsic matrix {K.tolist()} is not a pinhole without skew")
        params = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        key = (cam.width, cam.height) + params
        if key not in cam_ids:
            cam_ids[key] = len(cam_ids) + 1
            rec.add_camera_with_trivial_rig(pycolmap.Camera(
                camera_id=cam_ids[key], model="PINHOLE", width=cam.width, height=cam.height,
                params=list(params)))
        vis = np.asarray(visibility[i], dtype=np.int64).reshape(-1)
        if observations is not None:
            xy = np.asarray(observations[i], dtype=np.float64).reshape(-1, 2)
        else:
            xy = cam.project(points[vis])[0].reshape(-1, 2)
        image = pycolmap.Image(name=name, keypoints=xy, camera_id=cam_ids[key], image_id=i + 1)
        pose = pycolmap.Rigid3d(np.hstack([cam.R, cam.t[:, None]]))
        rec.add_image_with_trivial_frame(image, pose)
    # tracks: point p is observed by (image i + 1, keypoint k) for every k with vis_i[k] == p
    if len(visibility):
        view_of = np.concatenate([np.full(len(v), i, dtype=np.int64) for i, v in enumerate(visibility)])
        kp_of = np.concatenate([np.arange(len(v), dtype=np.int64) for v in visibility])
        pt_of = np.concatenate([np.asarray(v, dtype=np.int64).reshape(-1) for v in visibility])
    else:
        view_of = kp_of = pt_of = np.zeros(0, dtype=np.int64)
    order = np.argsort(pt_of, kind="stable")
    starts = np.searchsorted(pt_of[order], np.arange(len(points) + 1))
    black = np.zeros(3, dtype=np.uint8)
    for p in range(len(points)):
        sel = order[starts[p]:starts[p + 1]]
        if len(sel) == 0:
            continue  # a point nobody sees has no place in a COLMAP model
        track = pycolmap.Track([pycolmap.TrackElement(int(view_of[s]) + 1, int(kp_of[s])) for s in sel])
        color = black if colors is None else np.asarray(colors[p], dtype=np.uint8)
        rec.add_point3D(points[p], track, color)
    return rec


def write_model(path, cameras, points, visibility, names, colors=None, observations=None) -> None:
    """Write a binary COLMAP model (cameras.bin, images.bin, points3D.bin, ...) into ``path``."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    build_reconstruction(cameras, points, visibility, names, colors, observations).write(str(path))


# --- dense arrays ------------------------------------------------------------------------

_HEADER = re.compile(rb"^(\d+)&(\d+)&(\d+)&")


def write_colmap_array(path, array: np.ndarray) -> None:
    """Write an ``H x W`` or ``H x W x C`` array as a COLMAP ``.bin`` (depth or normal map)."""
    a = np.asarray(array, dtype=np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3:
        raise ValueError(f"expected an HxW or HxWxC array, got shape {a.shape}")
    h, w, c = a.shape
    header = f"{w}&{h}&{c}&".encode("ascii")
    data = np.ascontiguousarray(a.transpose(2, 0, 1)).astype("<f4").tobytes()
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(header + data)


def read_colmap_array(path) -> np.ndarray:
    """Read a COLMAP ``.bin`` array: ``H x W`` for one channel, else ``H x W x C`` (float32)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise CiderError(f"{path}: cannot read COLMAP array ({e.strerror})") from None
    m = _HEADER.match(raw[:64])
    if m is None:
        raise CiderError(f"{path}: not a COLMAP array (expected a 'width&height&channels&' header)")
    w, h, c = (int(g) for g in m.groups())
    body = raw[m.end():]
    if len(body) != 4 * w * h * c:
        raise CiderError(f"{path}: COLMAP array of {w}x{h}x{c} needs {4 * w * h * c} bytes of data, "
                         f"has {len(body)} (truncated or corrupt file)")
    a = np.frombuffer(body, dtype="<f4").reshape(c, h, w).transpose(1, 2, 0).astype(np.float32)
    return a[:, :, 0] if c == 1 else a
