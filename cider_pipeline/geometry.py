"""The one camera convention of cider, and conversions to and from other formats.

Convention (used everywhere in the package, written down only here):

* ``R`` (3x3) and ``t`` (3,) map world to camera: ``x_cam = R @ X + t``.
* ``K`` (3x3) is in pixels, with COLMAP's pixel convention: the *centre* of the top-left
  pixel is at ``(0.5, 0.5)``; pixel ``(row r, col c)`` has coordinates ``u = c + 0.5``,
  ``v = r + 0.5``.  Resizing an image by a factor ``s`` therefore scales ``fx, fy, cx, cy``
  by exactly ``s``.
* depth is ``z`` along the optical axis (not the distance to the centre).

MVSNet-format camera files written by MVSNet's ``colmap2mvsnet.py`` copy COLMAP's intrinsics
unchanged, so they follow the same convention and are read as such.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np


@dataclass
class Camera:
    """A pinhole camera: ``K`` in pixels, world-to-camera ``R``, ``t``, and the image size."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    name: str = ""
    depth_range: tuple[float, float] | None = field(default=None)

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        self.width = int(self.width)
        self.height = int(self.height)

    # --- derived quantities -------------------------------------------------------------
    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, ``C = -R^T t``."""
        return -self.R.T @ self.t

    @property
    def P(self) -> np.ndarray:
        """3x4 projection matrix ``K [R | t]``."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @property
    def extrinsic(self) -> np.ndarray:
        """4x4 world-to-camera matrix."""
        E = np.eye(4)
        E[:3, :3] = self.R
        E[:3, 3] = self.t
        return E

    @property
    def viewing_direction(self) -> np.ndarray:
        """Unit optical axis in world coordinates."""
        return self.R[2].copy()

    # --- projection ---------------------------------------------------------------------
    def world_to_camera(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64)
        return X @ self.R.T + self.t

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points (..., 3) to pixels (..., 2); also returns their depths (...)."""
        Xc = self.world_to_camera(X)
        z = Xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = Xc @ self.K.T
            uv = uvw[..., :2] / uvw[..., 2:3]
        return uv, z

    def backproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """World points of pixels ``uv`` (..., 2) at depths (...) along the optical axis."""
        uv = np.asarray(uv, dtype=np.float64)
        depth = np.asarray(depth, dtype=np.float64)
        ones = np.ones(uv.shape[:-1] + (1,))
        rays = np.concatenate([uv, ones], axis=-1) @ np.linalg.inv(self.K).T
        Xc = rays * depth[..., None]
        return (Xc - self.t) @ self.R

    def pixel_grid(self) -> np.ndarray:
        """(H, W, 2) pixel-centre coordinates ``(u, v)`` of every pixel."""
        u = np.arange(self.width) + 0.5
        v = np.arange(self.height) + 0.5
        uu, vv = np.meshgrid(u, v)
        return np.stack([uu, vv], axis=-1)

    # --- transformations ----------------------------------------------------------------
    def scaled(self, sx: float, sy: float | None = None, width: int | None = None,
               height: int | None = None) -> "Camera":
        """The same camera for the image resized by ``sx`` (and ``sy``) in x and y."""
        sy = sx if sy is None else sy
        K = self.K.copy()
        K[0, :] *= sx
        K[1, :] *= sy
        w = int(round(self.width * sx)) if width is None else int(width)
        h = int(round(self.height * sy)) if height is None else int(height)
        return replace(self, K=K, width=w, height=h)

    def resized_to(self, width: int, height: int) -> "Camera":
        """The same camera for the image resized to ``width`` x ``height``."""
        return self.scaled(width / self.width, height / self.height, width, height)

    def cropped(self, x0: float, y0: float, width: int, height: int) -> "Camera":
        """The camera of the crop whose top-left corner is at pixel coordinates (x0, y0)."""
        K = self.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        return replace(self, K=K, width=int(width), height=int(height))


# --- rotations ----------------------------------------------------------------------------

def qvec_to_rotmat(q) -> np.ndarray:
    """COLMAP quaternion ``(w, x, y, z)`` to a rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * y * y - 2 * z * z, 2 * x * y - 2 * w * z, 2 * z * x + 2 * w * y],
        [2 * x * y + 2 * w * z, 1 - 2 * x * x - 2 * z * z, 2 * y * z - 2 * w * x],
        [2 * z * x - 2 * w * y, 2 * y * z + 2 * w * x, 1 - 2 * x * x - 2 * y * y],
    ])


def rotmat_to_qvec(R) -> np.ndarray:
    """Rotation matrix to a COLMAP quaternion ``(w, x, y, z)`` with ``w >= 0``."""
    R = np.asarray(R, dtype=np.float64)
    Rxx, Ryx, Rzx, Rxy, Ryy, Rzy, Rxz, Ryz, Rzz = R.flat
    Kq = np.array([
        [Rxx - Ryy - Rzz, 0, 0, 0],
        [Ryx + Rxy, Ryy - Rxx - Rzz, 0, 0],
        [Rzx + Rxz, Rzy + Ryz, Rzz - Rxx - Ryy, 0],
        [Ryz - Rzy, Rzx - Rxz, Rxy - Ryx, Rxx + Ryy + Rzz],
    ]) / 3.0
    vals, vecs = np.linalg.eigh(Kq)
    q = vecs[[3, 0, 1, 2], np.argmax(vals)]
    return -q if q[0] < 0 else q


def look_at(center, target, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera ``R, t`` of a camera at ``center`` looking at ``target``.

    The camera's x axis points right and y down in the image (OpenCV/COLMAP), ``up`` is
    roughly the world's up direction.
    """
    center = np.asarray(center, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - center
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along up: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
        if np.linalg.norm(x) < 1e-9:
            x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split a 3x4 ``P = K [R | t]`` into K (positive diagonal, K[2,2] = 1), R (det +1), t."""
    P = np.asarray(P, dtype=np.float64)[:3, :4]
    M = P[:, :3]
    # RQ decomposition through QR of the flipped transpose
    flip = np.eye(3)[::-1]
    Q, U = np.linalg.qr((flip @ M).T)
    K = flip @ U.T @ flip
    R = flip @ Q.T
    S = np.diag(np.sign(np.diag(K)))
    K, R = K @ S, S @ R
    scale = K[2, 2]
    K = K / scale
    t = np.linalg.solve(K, P[:, 3] / scale)
    if np.linalg.det(R) < 0:  # P was given up to a negative scale
        R, t = -R, -t
    return K, R, t


# --- MVSNet camera matrices ----------------------------------------------------------------

def camera_from_mvsnet(extrinsic: np.ndarray, intrinsic: np.ndarray, width: int, height: int,
                       name: str = "", depth_range=None) -> Camera:
    """A camera from MVSNet's 4x4 world-to-camera extrinsic and 3x3 intrinsic."""
    E = np.asarray(extrinsic, dtype=np.float64).reshape(4, 4)
    return Camera(K=intrinsic, R=E[:3, :3], t=E[:3, 3], width=width, height=height,
                  name=name, depth_range=depth_range)


def camera_from_colmap(camera, image, name: str | None = None) -> Camera:
    """A :class:`Camera` from a pycolmap ``Camera`` (PINHOLE or SIMPLE_PINHOLE) and ``Image``."""
    model = camera.model.name if hasattr(camera.model, "name") else str(camera.model)
    p = np.asarray(camera.params, dtype=np.float64)
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE",
                 "RADIAL_FISHEYE"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    elif model in ("PINHOLE", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE"):
        fx, fy, cx, cy = p[:4]
    else:
        raise ValueError(f"unsupported camera model {model} for image {image.name}")
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    pose = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
    Rt = np.asarray(pose.matrix(), dtype=np.float64)
    return Camera(K=K, R=Rt[:, :3], t=Rt[:, 3], width=camera.width, height=camera.height,
                  name=image.name if name is None else name)


# --- depth maps ----------------------------------------------------------------------------

def depth_to_camera_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) camera-frame points of a depth map (pixel centres at +0.5)."""
    h, w = depth.shape
    u = np.arange(w) + 0.5
    v = np.arange(h) + 0.5
    uu, vv = np.meshgrid(u, v)
    Kinv = np.linalg.inv(K)
    x = (Kinv[0, 0] * uu + Kinv[0, 1] * vv + Kinv[0, 2]) * depth
    y = (Kinv[1, 1] * vv + Kinv[1, 2]) * depth
    return np.stack([x, y, depth], axis=-1)


def normals_from_depth(depth: np.ndarray, K: np.ndarray, edge_rel_depth: float | None = 0.05,
                       fallback_to_ray: bool = False, pixels: tuple[np.ndarray, np.ndarray] | None = None
                       ) -> np.ndarray:
    """(H, W, 3) unit normals in the camera frame, facing the camera (``n . X < 0``).

    Central differences of the back-projected points; where a neighbour has no depth, or lies
    across a depth edge (relative depth difference above ``edge_rel_depth``), one-sided
    differences; where neither works the normal is 0, or with ``fallback_to_ray`` the unit
    vector toward the camera.  Pixels without depth get 0.

    ``pixels=(rows, cols)``: only the normals of those pixels, (N, 3): the whole map's values
    there (a normal depends on its pixel and its four neighbours only).
    """
    depth = np.asarray(depth, dtype=np.float64)
    h, w = depth.shape
    # x, y, z of every pixel, padded by a border without depth: every pixel has four neighbours
    # and nothing wraps around.  The whole map reads them as shifted slices of the padded
    # arrays, a subset of pixels by gathers at flat offsets +-1 (columns) and +-W (rows): the
    # same arithmetic on the same values, so the same bytes (tests/test_geometry.py)
    W = w + 2
    pad2 = [np.pad(c, 1) for c in np.moveaxis(depth_to_camera_points(depth, K), -1, 0)]
    with np.errstate(invalid="ignore"):
        valid_pad = np.isfinite(pad2[2]) & (pad2[2] > 0)
    if pixels is None:
        def at(a, step):  # the (h, w) values of the neighbours at flat offset `step`
            dr, dc = (0, step) if abs(step) == 1 else (step // W, 0)
            return a[1 + dr:h + 1 + dr, 1 + dc:w + 1 + dc]
    else:
        idx = (np.asarray(pixels[0], np.int64) + 1) * W + np.asarray(pixels[1], np.int64) + 1
        def at(a, step):  # (the padded arrays are contiguous: ravel is a view)
            return a.ravel()[idx + step]
    P = [at(c, 0) for c in pad2]
    d0, valid = P[2], at(valid_pad, 0)

    def one_side(step):
        """Difference (3 arrays) to the neighbour at flat offset ``step``, and whether it is usable."""
        ok = at(valid_pad, step) & valid
        if edge_rel_depth is not None:
            with np.errstate(invalid="ignore"):
                ok &= np.abs(at(pad2[2], step) - d0) <= edge_rel_depth * d0
        sign = 1.0 if step > 0 else -1.0
        return [(at(c, step) - p) * sign for c, p in zip(pad2, P)], ok

    def diff(step):
        fwd, ok_f = one_side(step)
        bwd, ok_b = one_side(-step)
        both = ok_f & ok_b
        return [np.where(both, f + b, np.where(ok_f, f, b)) for f, b in zip(fwd, bwd)], ok_f | ok_b

    (ax, ay, az), okx = diff(1)
    (bx, by, bz), oky = diff(W)
    with np.errstate(invalid="ignore", over="ignore"):
        n = [ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx]  # cross product
        norm = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
        ok = okx & oky & valid & (norm > 1e-300)
        n = [np.where(ok, c / np.maximum(norm, 1e-300), 0.0) for c in n]
        flip = n[0] * P[0] + n[1] * P[1] + n[2] * P[2] > 0
    n = [np.where(flip, -c, c) for c in n]
    if fallback_to_ray:
        dist = np.maximum(np.sqrt(P[0] * P[0] + P[1] * P[1] + P[2] * P[2]), 1e-300)
        n = [np.where(valid & ~ok, -p / dist, c) for c, p in zip(n, P)]
    n = np.stack([np.where(valid, c, 0.0) for c in n], axis=-1).astype(np.float32)
    return n.reshape(h, w, 3) if pixels is None else n


# --- image sizes of the network input --------------------------------------------------------

def fit_size(width: int, height: int, max_size: int) -> tuple[int, int]:
    """Size after shrinking so that the longer side is at most ``max_size`` (never enlarged)."""
    s = min(1.0, max_size / max(width, height))
    return max(1, int(round(width * s))), max(1, int(round(height * s)))


def pad_size(width: int, height: int, multiple: int = 32) -> tuple[int, int]:
    """Size after padding each side up to a multiple of ``multiple`` (right and bottom: K unchanged)."""
    return int(math.ceil(width / multiple) * multiple), int(math.ceil(height / multiple) * multiple)
