"""Ground-truth cameras of benchmark data sets, read into cider's one camera convention.

:func:`read_gt_cameras` detects the format from the path:

* **Middlebury** ``*_par.txt`` (templeSparseRing, dinoSparseRing): the image count, then one line
  per image ``name k11..k33 r11..r33 t1 t2 t3`` with ``x = K [R | t] X``, R and t world-to-camera.
  The file has no image size: it is read from the image (``image_dir``, default the par file's
  folder); when the image is missing it is estimated as twice the principal point (rounded).
* **Strecha** ``*.camera`` (fountain-P11 ``gt_dense_cameras/``; a folder of them or one file), nine
  lines: K (3 lines), radial distortion (must be zero), R (3 lines, *camera-to-world*), the centre
  C, ``width height``.  In our convention ``R_ours = R^T``, ``t = -R^T C``.  The camera's name is
  the file name without ``.camera`` (``0000.jpg``).
* **DTU** ``cameras.npz`` (IDR/NeuS layout): ``world_mat_i`` whose top 3x4 is ``P = K [R | t]``,
  decomposed with :func:`cider_pipeline.geometry.decompose_projection`.  Camera ``i`` is named
  after the file of ``image_dir`` (default: the ``images`` folder beside the npz) whose stem is
  the integer ``i`` (``000000.png``), else ``f"{i:06d}.png"``; the size is that image's (or twice
  the principal point without images).
* **COLMAP** sparse model folder (``cameras``/``images``/``points3D`` as ``.bin`` or ``.txt``), read
  with ``pycolmap.Reconstruction``; only PINHOLE/SIMPLE_PINHOLE cameras are accepted (undistort
  first otherwise).  Only registered images are returned.

A folder is searched for these in that order of precedence: ``*.camera`` files, a
``cameras.npz``, one ``*_par.txt``, a COLMAP model (itself, ``sparse/`` or ``sparse/0``).

Also :func:`read_dtu_masks` (object masks, soft 0..255, thresholded at 128) and
:func:`dtu_object_sphere` (the object's bounding sphere from ``scale_mat_0``).

Malformed input raises :class:`~cider_pipeline.utils.CiderError` naming the file.
"""
from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from ..geometry import Camera, decompose_projection
from ..utils import CiderError
from .colmap import read_model
from .images import is_image_name

_COLMAP_FILES = ("cameras", "images", "points3D")


# --- helpers ------------------------------------------------------------------------------------

def _image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) of an image file, or None if it cannot be read."""
    if not path.is_file():
        return None
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    return int(img.shape[1]), int(img.shape[0])


def _size_from_principal_point(K: np.ndarray) -> tuple[int, int]:
    return max(1, int(round(2 * K[0, 2]))), max(1, int(round(2 * K[1, 2])))


def _floats(words, path: Path, what: str) -> np.ndarray:
    try:
        a = np.array([float(w) for w in words], dtype=np.float64)
    except ValueError:
        raise CiderError(f"{path}: malformed {what} (a value is not a number)") from None
    if not np.all(np.isfinite(a)):
        raise CiderError(f"{path}: malformed {what} (non-finite value)")
    return a


def _check_rotation(R: np.ndarray, path: Path, what: str = "rotation") -> None:
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-3) and np.linalg.det(R) > 0):
        raise CiderError(f"{path}: {what} is not a rotation matrix")


def _is_colmap_model(path: Path) -> bool:
    return any(all((path / f"{n}{ext}").is_file() for n in _COLMAP_FILES) for ext in (".bin", ".txt"))


# --- Middlebury -----------------------------------------------------------------------------------

def read_middlebury(path, image_dir=None) -> dict[str, Camera]:
    """Cameras of a Middlebury ``*_par.txt`` file (see the module docstring)."""
    path = Path(path)
    image_dir = Path(image_dir) if image_dir is not None else path.parent
    try:
        lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as e:
        raise CiderError(f"{path}: cannot read camera file ({e})") from None
    if not lines or len(lines[0]) != 1 or not lines[0][0].isdigit():
        raise CiderError(f"{path}: malformed Middlebury camera file (first line must be the image count)")
    count = int(lines[0][0])
    rows = lines[1:]
    if len(rows) != count:
        raise CiderError(f"{path}: malformed Middlebury camera file (says {count} images, has {len(rows)} lines)")
    cams = {}
    for k, row in enumerate(rows, start=2):
        if len(row) != 22:
            raise CiderError(f"{path}: malformed Middlebury camera file (line {k} has {len(row)} fields, "
                             "expected a name and 21 numbers)")
        name = row[0]
        v = _floats(row[1:], path, f"camera on line {k}")
        K, R, t = v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:21]
        _check_rotation(R, path, f"rotation on line {k}")
        size = _image_size(image_dir / name) or _size_from_principal_point(K)
        cams[name] = Camera(K=K, R=R, t=t, width=size[0], height=size[1], name=name)
    return cams


# --- Strecha ----------------------------------------------------------------------------------------

def read_strecha_camera(path) -> Camera:
    """One Strecha ``NAME.camera`` file (see the module docstring)."""
    path = Path(path)
    try:
        words = path.read_text().split()
    except (OSError, UnicodeDecodeError) as e:
        raise CiderError(f"{path}: cannot read camera file ({e})") from None
    if len(words) != 26:
        raise CiderError(f"{path}: malformed Strecha camera file ({len(words)} values, expected 26: "
                         "K (9), distortion (3), R (9), centre (3), width height)")
    v = _floats(words, path, "Strecha camera file")
    K, dist, Rcw, C, size = v[:9].reshape(3, 3), v[9:12], v[12:21].reshape(3, 3), v[21:24], v[24:26]
    if np.any(np.abs(dist) > 1e-12):
        raise CiderError(f"{path}: the camera has radial distortion {dist.tolist()}; cider needs "
                         "undistorted images and pinhole cameras")
    _check_rotation(Rcw, path)
    if np.any(size < 1) or np.any(size != np.round(size)):
        raise CiderError(f"{path}: malformed Strecha camera file (bad image size {size.tolist()})")
    R = Rcw.T
    name = path.name[: -len(".camera")] if path.name.endswith(".camera") else path.stem
    return Camera(K=K, R=R, t=-R @ C, width=int(size[0]), height=int(size[1]), name=name)


# --- DTU ----------------------------------------------------------------------------------------------

def _load_npz(path: Path):
    try:
        return np.load(path)
    except (OSError, ValueError) as e:
        raise CiderError(f"{path}: cannot read npz ({e})") from None


def _dtu_indices(data, path: Path) -> list[int]:
    idx = sorted(int(m.group(1)) for k in data.files if (m := re.fullmatch(r"world_mat_(\d+)", k)))
    if not idx:
        raise CiderError(f"{path}: not a DTU cameras.npz (no world_mat_i arrays)")
    return idx


def read_dtu_cameras(path, image_dir=None) -> dict[str, Camera]:
    """Cameras of a DTU ``cameras.npz`` (see the module docstring)."""
    path = Path(path)
    data = _load_npz(path)
    image_dir = Path(image_dir) if image_dir is not None else path.parent / "images"
    by_index: dict[int, str] = {}
    if image_dir.is_dir():
        for p in sorted(image_dir.iterdir()):
            if is_image_name(p.name) and p.stem.isdigit():
                by_index.setdefault(int(p.stem), p.name)
    cams = {}
    for i in _dtu_indices(data, path):
        W = np.asarray(data[f"world_mat_{i}"], dtype=np.float64)
        if W.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(W)):
            raise CiderError(f"{path}: world_mat_{i} is not a finite 3x4 or 4x4 matrix")
        if abs(np.linalg.det(W[:3, :3])) < 1e-12:
            raise CiderError(f"{path}: world_mat_{i} is singular")
        K, R, t = decompose_projection(W[:3, :4])
        name = by_index.get(i, f"{i:06d}.png")
        size = _image_size(image_dir / name) or _size_from_principal_point(K)
        cams[name] = Camera(K=K, R=R, t=t, width=size[0], height=size[1], name=name)
    return cams


def dtu_object_sphere(npz) -> tuple[np.ndarray, float]:
    """``(centre (3,), radius)`` of the object's bounding sphere: ``scale_mat_0`` maps the unit
    sphere onto it (``X = S[:3, :3] x + S[:3, 3]``, ``S[:3, :3] = radius * I``)."""
    path = Path(npz)
    data = _load_npz(path)
    if "scale_mat_0" not in data.files:
        raise CiderError(f"{path}: no scale_mat_0 (not a DTU cameras.npz)")
    S = np.asarray(data["scale_mat_0"], dtype=np.float64)
    if S.shape != (4, 4) or not np.all(np.isfinite(S)) or S[0, 0] <= 0:
        raise CiderError(f"{path}: scale_mat_0 is not a valid similarity")
    return S[:3, 3].copy(), float(S[0, 0])


def read_dtu_masks(mask_dir, threshold: int = 128) -> dict[int, np.ndarray]:
    """Object masks ``{index: bool HxW}`` of ``mask_dir/NNN.png`` (True where value >= threshold)."""
    mask_dir = Path(mask_dir)
    if not mask_dir.is_dir():
        raise CiderError(f"{mask_dir}: mask folder does not exist")
    masks = {}
    for p in sorted(mask_dir.iterdir()):
        if not (is_image_name(p.name) and p.stem.isdigit()):
            continue
        m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise CiderError(f"{p}: not a readable mask image")
        masks[int(p.stem)] = m >= threshold
    if not masks:
        raise CiderError(f"{mask_dir}: no mask images (NNN.png)")
    return masks


# --- COLMAP -------------------------------------------------------------------------------------------

def read_colmap_cameras(model_dir) -> dict[str, Camera]:
    """Registered cameras of a COLMAP sparse model folder (PINHOLE/SIMPLE_PINHOLE only)."""
    model = read_model(model_dir)
    if not model.cameras:
        raise CiderError(f"{model_dir}: the COLMAP model has no registered images")
    return dict(sorted(zip(model.names, model.cameras)))


# --- detection ------------------------------------------------------------------------------------------

def read_gt_cameras(path, image_dir=None) -> dict[str, Camera]:
    """GT cameras ``{name: Camera}`` of a Middlebury, Strecha, DTU or COLMAP path (module docstring)."""
    path = Path(path)
    if not path.exists():
        raise CiderError(f"{path}: no such camera file or folder")
    if path.is_file():
        if path.name.endswith(".camera"):
            cam = read_strecha_camera(path)
            return {cam.name: cam}
        if path.suffix == ".npz":
            return read_dtu_cameras(path, image_dir)
        if path.suffix == ".txt":
            return read_middlebury(path, image_dir)
        raise CiderError(f"{path}: unknown camera format (expected *_par.txt, *.camera, cameras.npz "
                         "or a COLMAP model folder)")
    strecha = sorted(p for p in path.iterdir() if p.name.endswith(".camera") and p.is_file())
    if strecha:
        return {c.name: c for c in map(read_strecha_camera, strecha)}
    if (path / "cameras.npz").is_file():
        return read_dtu_cameras(path / "cameras.npz", image_dir if image_dir is not None else
                                (path / "images" if (path / "images").is_dir() else None))
    pars = sorted(path.glob("*_par.txt"))
    if len(pars) == 1:
        return read_middlebury(pars[0], image_dir)
    if len(pars) > 1:
        raise CiderError(f"{path}: several Middlebury camera files ({', '.join(p.name for p in pars)}); "
                         "pass one of them")
    for sub in (path, path / "sparse", path / "sparse" / "0"):
        if sub.is_dir() and _is_colmap_model(sub):
            return read_colmap_cameras(sub)
    raise CiderError(f"{path}: no GT cameras found (expected *.camera files, cameras.npz, a *_par.txt "
                     "or a COLMAP model)")
