"""Synthetic multi-view-stereo training scenes, ray cast with open3d.

Two scene families (``SceneConfig.family``; ``mixed`` draws one per scene, tabletop with
probability ``tabletop_share``, from a stream of its own so that its room scenes are those of
family ``room`` for the same seed):

* ``room``: a handful of textured objects (boxes, spheres, ellipsoids, cylinders, cones, tori,
  noise-displaced spheres, thin plates and rods) at random poses inside a textured room (six
  large quads: floor, ceiling, walls) that encloses the cameras, so every ray hits something;
  rigs ``SceneConfig.rig``: ``ring`` (DTU-like arc around the scene at one elevation),
  ``hemisphere`` (random views on a spherical cap, looking at the centre), ``forward`` (moving
  towards the scene, street/corridor-like), ``sideways`` (translating sideways, looking ahead
  or converging), or ``random`` (one of them per scene); horizontal field of view in
  ``fov_range``.
* ``tabletop`` (DTU / Middlebury-like): 1-3 of the same shapes resting on a table top (box)
  or turntable (disc), side by side or stacked, textured (the table weakly so a quarter of the
  time); cameras on a ring or in rows of a hemisphere cap at 20-45 deg elevation, 5-15 deg
  apart, field of view in ``tabletop_fov_range``; a background that is a near-black (albedo
  0-0.04), bright (0.8-1) or uniform-colour dome far behind, unlit and textureless, or a
  textured room (the table then a block standing on its floor).  The camera distance frames
  the objects and the table size (or, failing that, the distance) makes dmax/dmin of object +
  table a draw from ``tabletop_ratio`` (1.3-2.3), or less (not under its low end) where a
  table that large would hide the background at the top of a view (4 scenes in 5).  Depth
  ranges come from the pixels that do not hit the background; background pixels outside
  them get depth 0; ``Scene.backgrounds`` flags the background pixels of every view.

Scenes are built in normalised units (objects within about 1.5 of the origin) and then scaled
by a random factor (``SceneConfig.scale_range``) so that depth ranges differ across scenes.

Rendering (``Renderer.render``): one ray per pixel *through the pixel centre* (pixel (r, c) at
``u = c + 0.5, v = r + 0.5``, the convention of :mod:`cider_pipeline.geometry`), the hit point
``X = C + t_hit * d`` and depth ``z`` of X in the camera frame (not the ray length).  Colour is
albedo from a view-independent 3-D texture (:mod:`.textures`) times Lambertian shading by a
point light (with hard shadows) plus ambient, and a Blinn-Phong highlight on objects with
``specular`` > 0; ``unlit`` objects (the domes) show their albedo.  Per view, when
``appearance_changes`` is on, the light moves a little (1 % of the camera distance), and
exposure (+-5 %), white balance, a slight Gaussian blur and sensor noise vary; all are mild so
that matching stays possible.

The photo-like look (:class:`PhotoLook`; families named by ``photo_look``, by default
tabletop scenes only) is drawn from a stream of its own: specular highlights on half of the
objects (strength 0-0.5, shininess 10-80), light motion up to 10 % of the camera distance and
a further exposure gain (in all up to +-15 %) per view, a vignette (up to 25 % at the corners)
and, in half of the scenes, JPEG encoding at quality 50-95.

Outputs: :class:`Scene` (images, depths with 0 = invalid, cameras, depth ranges, pairs,
backgrounds), :func:`write_scene_mvsnet` (MVSNet layout, plus ``masks/`` of the background)
and :func:`generate_dataset` (many scenes, resumable, each scene written to a temporary
folder then renamed).  :func:`generate_dataset` writes every view as soon as it is rendered
(``generate_scene(..., sink=...)``), so a scene's images are never all in memory; only the
view selection for ``pair.txt`` needs all depth maps and grows with the number of views (its
cost with the square of it): ``view_selection=False`` skips it (no ``pair.txt``), for long
sequences that only feed SfM (benchmarks/sfm_scale.py).  The bytes written are the same either way.
"""
from __future__ import annotations

import dataclasses
import os
import re
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from ..geometry import Camera, look_at
from ..io.images import write_image
from ..io.mvsnet import cam_filename, write_cam, write_pair
from ..io.pfm import write_pfm
from ..utils import CiderError, write_json
from ..views import view_selection
from . import textures as tx

RIGS = ("ring", "hemisphere", "forward", "sideways")
FAMILIES = ("room", "tabletop", "mixed")
BACKGROUNDS = ("black", "white", "uniform", "room")   # of tabletop scenes
LOOKS = ("tabletop", "all", "none")                    # families with the photo-like look
SHAPES = ("box", "sphere", "ellipsoid", "cylinder", "cone", "torus", "deformed", "plate", "rod")
_SHAPE_WEIGHTS = np.array([0.16, 0.1, 0.08, 0.12, 0.08, 0.1, 0.16, 0.1, 0.1])


@dataclass
class SceneConfig:
    """Parameters of :func:`generate_scene`; ranges are ``(low, high)`` drawn per scene/view."""

    num_views: int = 5
    width: int = 320
    height: int = 256
    rig: str = "random"                                   # one of RIGS or 'random'
    num_objects: tuple[int, int] = (5, 12)                # inclusive
    texture_dir: str | None = None                        # photos for triplanar textures
    fov_range: tuple[float, float] = (40.0, 70.0)         # horizontal, degrees
    scale_range: tuple[float, float] = (0.1, 10.0)        # log-uniform global scene scale
    appearance_changes: bool = True   # False: fixed light, no exposure/WB change, blur, noise
    shadows: bool = True
    supersample: int = 1              # colour rays per pixel side (depth always from centres)
    exposure: float = 0.05            # max |log gain| per view
    white_balance: float = 0.03       # max |log gain| per channel per view
    light_jitter: float = 0.01        # light motion per view, relative to camera distance
    blur_sigma: tuple[float, float] = (0.2, 0.7)          # pixels
    noise_sigma: tuple[float, float] = (0.5, 2.5)         # gray levels (0..255)
    depth_percentiles: tuple[float, float] = (0.0, 100.0)  # of valid depth, for depth ranges
    depth_margins: tuple[float, float] = (0.9, 1.1)
    max_sources: int = 10             # per view in pairs
    num_threads: int = 0              # open3d ray casting threads (0: all)
    # scene family: 'room', 'tabletop' or 'mixed' (tabletop with probability tabletop_share)
    family: str = "room"
    tabletop_share: float = 0.5
    tabletop_objects: tuple[int, int] = (1, 3)              # inclusive
    tabletop_fov_range: tuple[float, float] = (25.0, 50.0)  # horizontal, degrees
    tabletop_ratio: tuple[float, float] = (1.3, 2.3)        # dmax/dmin of object + table, no margins
    tabletop_backgrounds: tuple[str, ...] = BACKGROUNDS     # one drawn uniformly per scene
    tabletop_photo_probability: float = 0.5  # photo texture per object / table (with texture_dir)
    # photo-like look, for the families named by photo_look ('tabletop', 'all' or 'none')
    photo_look: str = "tabletop"
    specular_probability: float = 0.5  # per object: a Blinn-Phong highlight
    specular_strength: tuple[float, float] = (0.0, 0.5)
    shininess: tuple[float, float] = (10.0, 80.0)
    look_light_motion: float = 0.1    # max light motion per view, relative to camera distance
    look_exposure: float = 0.09       # max |log gain| per view, on top of `exposure`
    jpeg_probability: float = 0.5     # per scene: every view JPEG encoded and decoded
    jpeg_quality: tuple[int, int] = (50, 95)
    vignetting: float = 0.25          # max relative falloff at the image corners (per scene)

    def validate(self) -> None:
        if self.num_views < 2:
            raise ValueError("num_views must be >= 2")
        if self.width < 8 or self.height < 8:
            raise ValueError("width and height must be >= 8")
        if self.rig != "random" and self.rig not in RIGS:
            raise ValueError(f"rig must be 'random' or one of {RIGS}, got {self.rig!r}")
        if self.num_objects[0] < 0 or self.num_objects[1] < self.num_objects[0]:
            raise ValueError(f"bad num_objects range {self.num_objects}")
        if self.supersample < 1:
            raise ValueError("supersample must be >= 1")
        if self.family not in FAMILIES:
            raise ValueError(f"family must be one of {FAMILIES}, got {self.family!r}")
        if not 0.0 <= self.tabletop_share <= 1.0:
            raise ValueError("tabletop_share must be in [0, 1]")
        if self.tabletop_objects[0] < 1 or self.tabletop_objects[1] < self.tabletop_objects[0]:
            raise ValueError(f"bad tabletop_objects range {self.tabletop_objects}")
        if not self.tabletop_backgrounds or any(b not in BACKGROUNDS for b in self.tabletop_backgrounds):
            raise ValueError(f"tabletop_backgrounds must be some of {BACKGROUNDS}")
        if not 1.0 < self.tabletop_ratio[0] <= self.tabletop_ratio[1]:
            raise ValueError(f"bad tabletop_ratio range {self.tabletop_ratio}")
        if self.photo_look not in LOOKS:
            raise ValueError(f"photo_look must be one of {LOOKS}, got {self.photo_look!r}")


@dataclass
class Scene:
    """One scene's views.  Made with a ``sink`` (:func:`generate_scene`), ``images`` and
    ``backgrounds`` are empty and ``depths`` is empty too without view selection (the views went
    to the sink); without view selection ``pairs`` is None."""
    images: list[np.ndarray]                  # HxWx3 uint8 RGB
    depths: list[np.ndarray]                  # HxW float32, z along the optical axis, 0 invalid
    cameras: list[Camera]                     # depth_range set too
    depth_ranges: list[tuple[float, float]]
    pairs: list[list[tuple[int, float]]] | None  # pairs[ref] = [(src, score), ...] best first
    info: dict = field(default_factory=dict)
    backgrounds: list[np.ndarray] | None = None  # HxW bool, True = background hit; None: room


@dataclass
class SceneObject:
    """A triangle mesh in world coordinates with its texture.

    ``to_texture`` (4x4) maps world points to the texture frame; ``texture_scale`` is its
    linear scale (texture units per world unit).  ``smooth``: interpolate vertex normals for
    shading (spheres, tori...); otherwise the triangle normal is used (boxes, cylinders).
    ``specular`` > 0 adds a Blinn-Phong highlight of that strength and exponent ``shininess``;
    ``unlit`` objects show their albedo times the light colour, without shading or shadows.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    texture: tx.Texture
    to_texture: np.ndarray = field(default_factory=lambda: np.eye(4))
    smooth: bool = False
    name: str = ""
    specular: float = 0.0
    shininess: float = 30.0
    unlit: bool = False

    @property
    def texture_scale(self) -> float:
        return float(np.cbrt(abs(np.linalg.det(self.to_texture[:3, :3]))))

    def vertex_normals(self) -> np.ndarray:
        V = np.asarray(self.vertices, dtype=np.float64)
        T = np.asarray(self.triangles, dtype=np.int64)
        fn = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])  # area weighted
        vn = np.zeros_like(V)
        for k in range(3):
            np.add.at(vn, T[:, k], fn)
        return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-20)


# --- rendering ----------------------------------------------------------------------------------

class Renderer:
    """Ray casts a list of :class:`SceneObject` (one open3d geometry each)."""

    def __init__(self, objects: list[SceneObject], num_threads: int = 0):
        self.objects = list(objects)
        self.num_threads = int(num_threads)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.normals = []
        for i, ob in enumerate(self.objects):
            gid = self.scene.add_triangles(
                o3d.core.Tensor(np.asarray(ob.vertices, dtype=np.float32)),
                o3d.core.Tensor(np.asarray(ob.triangles, dtype=np.uint32)))
            assert gid == i  # geometry ids are given in order of addition
            self.normals.append(ob.vertex_normals() if ob.smooth else None)
        self.specular = np.array([ob.specular for ob in self.objects], dtype=np.float64)
        self.shininess = np.array([ob.shininess for ob in self.objects], dtype=np.float64)
        self.unlit = np.array([ob.unlit for ob in self.objects], dtype=bool)

    def cast(self, origin: np.ndarray, dirs: np.ndarray) -> dict:
        rays = np.empty(dirs.shape[:-1] + (6,), dtype=np.float32)
        rays[..., :3] = origin
        rays[..., 3:] = dirs
        out = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.num_threads)
        return {k: v.numpy() for k, v in out.items()}

    @staticmethod
    def camera_rays(camera: Camera, offsets=((0.5, 0.5),)) -> np.ndarray:
        """(S, H, W, 3) world directions through pixel (r, c) at ``u = c + ox, v = r + oy``;
        their camera-frame z is 1, so ``t_hit`` along them is the depth."""
        Kinv = np.linalg.inv(camera.K)
        out = []
        for ox, oy in offsets:
            u, v = np.meshgrid(np.arange(camera.width) + ox, np.arange(camera.height) + oy)
            pix = np.stack([u, v, np.ones_like(u)], axis=-1)
            out.append((pix @ Kinv.T) @ camera.R)  # R^T (K^-1 [u v 1])
        return np.stack(out)

    def geometry(self, camera: Camera) -> tuple[np.ndarray, dict]:
        """Depth map (H, W) float64 (0 where nothing is hit) and the raw hits of centre rays."""
        d = self.camera_rays(camera)[0]
        hits = self.cast(camera.center, d)
        return self._depth(camera, d, hits), hits

    @staticmethod
    def _depth(camera: Camera, dirs, hits) -> np.ndarray:
        t = hits["t_hit"].astype(np.float64)
        ok = np.isfinite(t)
        X = camera.center + np.where(ok, t, 0.0)[..., None] * dirs
        z = X @ camera.R[2] + camera.t[2]  # camera-frame z of the hit point (not t_hit)
        return np.where(ok & (z > 0), z, 0.0)

    def shade(self, camera: Camera, dirs: np.ndarray, hits: dict, light: dict,
              shadows: bool = True, supersample: int = 1) -> np.ndarray:
        """Linear RGB (..., 3) of the hits of rays ``dirs`` from the camera centre."""
        shape = dirs.shape[:-1]
        t = hits["t_hit"].reshape(-1).astype(np.float64)
        gid = hits["geometry_ids"].reshape(-1).astype(np.int64)
        pid = hits["primitive_ids"].reshape(-1).astype(np.int64)
        uv = hits["primitive_uvs"].reshape(-1, 2).astype(np.float64)
        fn = hits["primitive_normals"].reshape(-1, 3).astype(np.float64)
        d = dirs.reshape(-1, 3)
        ok = np.isfinite(t) & (gid < len(self.objects))
        rgb = np.zeros((len(t), 3))
        if not np.any(ok):
            return rgb.reshape(shape + (3,))
        idx = np.nonzero(ok)[0]
        X = camera.center + t[idx, None] * d[idx]
        dn = d[idx] / np.linalg.norm(d[idx], axis=1, keepdims=True)
        fnn = fn[idx] / np.maximum(np.linalg.norm(fn[idx], axis=1, keepdims=True), 1e-20)
        cos_view = np.einsum("ij,ij->i", fnn, dn)
        flip = np.where(cos_view > 0, -1.0, 1.0)[:, None]  # face the viewer
        fnn = fnn * flip
        n = fnn.copy()
        z = X @ camera.R[2] + camera.t[2]
        f = np.sqrt(camera.K[0, 0] * camera.K[1, 1]) * supersample
        # pixel footprint on the surface (world units): the side of a square of the same area
        # as the foreshortened footprint, so grazing views are not blurred to a uniform colour
        footprint = z / f / np.sqrt(np.maximum(np.abs(cos_view), 0.05))
        albedo = np.zeros((len(idx), 3))
        g = gid[idx]
        for k in np.unique(g):
            sel = np.nonzero(g == k)[0]
            ob = self.objects[k]
            if self.normals[k] is not None:
                tri = np.asarray(ob.triangles)[pid[idx[sel]]]
                a, b = uv[idx[sel], 0:1], uv[idx[sel], 1:2]
                N = self.normals[k]
                vn = (1 - a - b) * N[tri[:, 0]] + a * N[tri[:, 1]] + b * N[tri[:, 2]]
                vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-20)
                n[sel] = vn * flip[sel]
            A = ob.to_texture
            p_tex = X[sel] @ A[:3, :3].T + A[:3, 3]
            n_tex = n[sel] @ A[:3, :3].T
            n_tex /= np.maximum(np.linalg.norm(n_tex, axis=1, keepdims=True), 1e-20)
            albedo[sel] = ob.texture(p_tex, n_tex, footprint[sel] * ob.texture_scale)
        L = np.asarray(light["position"], dtype=np.float64)
        to_light = L - X
        ln = to_light / np.maximum(np.linalg.norm(to_light, axis=1, keepdims=True), 1e-20)
        lam = np.clip(np.einsum("ij,ij->i", n, ln), 0.0, None)
        lam *= np.einsum("ij,ij->i", fnn, ln) > 0  # the light is behind the (flat) surface
        unlit = self.unlit[g] if self.unlit.any() else None
        if unlit is not None:
            lam[unlit] = 0.0
        ks = self.specular[g] if self.specular.any() else None
        lam_unshadowed = lam.copy() if ks is not None else None
        if shadows and np.any(lam > 0):
            lit = np.nonzero(lam > 0)[0]
            eps = 1e-4 * np.maximum(z[lit], 1e-12)
            rays = np.empty((len(lit), 6), dtype=np.float32)
            rays[:, :3] = X[lit] + fnn[lit] * eps[:, None]
            rays[:, 3:] = to_light[lit]
            occ = self.scene.test_occlusions(o3d.core.Tensor(rays), tnear=1e-4, tfar=1.0,
                                             nthreads=self.num_threads).numpy()
            lam[lit[occ.astype(bool)]] *= light.get("shadow_transmission", 0.15)
        colour = np.asarray(light.get("colour", (1.0, 1.0, 1.0)))
        shading = light["ambient"] + light["diffuse"] * lam
        rgb[idx] = albedo * shading[:, None] * colour
        if ks is not None:  # Blinn-Phong: half vector of the light and the view direction
            sp = np.nonzero((ks > 0) & (lam > 0))[0]
            h = ln[sp] - dn[sp]
            h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-20)
            nh = np.clip(np.einsum("ij,ij->i", n[sp], h), 0.0, None)
            spec = ks[sp] * nh ** self.shininess[g[sp]] * (lam[sp] / lam_unshadowed[sp])
            rgb[idx[sp]] += (light["diffuse"] * spec)[:, None] * colour
        if unlit is not None:
            rgb[idx[unlit]] = albedo[unlit] * colour
        return rgb.reshape(shape + (3,))

    def render(self, camera: Camera, light: dict, shadows: bool = True,
               supersample: int = 1, with_ids: bool = False):
        """Linear RGB (H, W, 3) float and depth (H, W) float32 (0 = nothing hit); with
        ``with_ids`` also the geometry id (H, W) of the centre rays (>= len(objects): none)."""
        d = self.camera_rays(camera)[0]
        hits = self.cast(camera.center, d)
        depth = self._depth(camera, d, hits)
        if supersample == 1:
            rgb = self.shade(camera, d, hits, light, shadows, 1)
        else:
            s = int(supersample)
            offs = [((i + 0.5) / s, (j + 0.5) / s) for j in range(s) for i in range(s)]
            ds = self.camera_rays(camera, offs)
            rgb = self.shade(camera, ds, self.cast(camera.center, ds), light, shadows, s).mean(axis=0)
        if with_ids:
            return rgb, depth.astype(np.float32), hits["geometry_ids"].astype(np.int64)
        return rgb, depth.astype(np.float32)


# --- scene content -------------------------------------------------------------------------------

def _legacy_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles, dtype=np.int64)


def make_shape(kind: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, bool]:
    """Vertices (about unit radius, centred), triangles and the smooth-shading flag."""
    G = o3d.geometry.TriangleMesh
    if kind == "box":
        e = rng.uniform(0.5, 1.6, 3)
        V, T = _legacy_arrays(G.create_box(*e))
        return V - e / 2, T, False
    if kind == "plate":
        e = np.array([rng.uniform(1.0, 2.0), rng.uniform(0.6, 1.6), rng.uniform(0.02, 0.06)])
        V, T = _legacy_arrays(G.create_box(*e))
        return V - e / 2, T, False
    if kind in ("sphere", "ellipsoid"):
        V, T = _legacy_arrays(G.create_sphere(radius=1.0, resolution=24))
        if kind == "ellipsoid":
            V = V * rng.uniform(0.4, 1.0, 3)
        return V, T, True
    if kind == "cylinder":
        V, T = _legacy_arrays(G.create_cylinder(radius=rng.uniform(0.3, 0.8), height=rng.uniform(0.8, 2.0),
                                                resolution=48, split=1))
        return V, T, False
    if kind == "rod":
        V, T = _legacy_arrays(G.create_cylinder(radius=rng.uniform(0.015, 0.05), height=rng.uniform(1.2, 2.4),
                                                resolution=16, split=1))
        return V, T, False
    if kind == "cone":
        h = rng.uniform(0.8, 2.0)
        V, T = _legacy_arrays(G.create_cone(radius=rng.uniform(0.4, 0.9), height=h, resolution=48, split=1))
        V[:, 2] -= h / 2
        return V, T, False
    if kind == "torus":
        V, T = _legacy_arrays(G.create_torus(torus_radius=0.75, tube_radius=rng.uniform(0.12, 0.35),
                                             radial_resolution=40, tubular_resolution=20))
        return V, T, True
    if kind == "deformed":
        m = G.create_icosahedron(radius=1.0).subdivide_midpoint(number_of_iterations=4)
        V, T = _legacy_arrays(m)
        V /= np.linalg.norm(V, axis=1, keepdims=True)
        noise = tx.Noise(rng, freq=rng.uniform(0.8, 2.5), octaves=3, contrast=1.0)
        r = 1.0 + rng.uniform(0.15, 0.45) * 2.0 * (noise(V) - 0.5)
        V = V * r[:, None] * rng.uniform(0.6, 1.0, 3)
        return V, T, True
    raise ValueError(f"unknown shape {kind!r} (one of {SHAPES})")


def _texture_frame(R: np.ndarray, center: np.ndarray, size: float) -> np.ndarray:
    """World -> texture frame: the object's own frame with unit size."""
    A = np.eye(4)
    A[:3, :3] = R.T / size
    A[:3, 3] = -(R.T @ center) / size
    return A


def quad(corner, e1, e2) -> tuple[np.ndarray, np.ndarray]:
    """Two triangles spanning ``corner + a e1 + b e2`` for a, b in [0, 1]."""
    c = np.asarray(corner, dtype=np.float64)
    e1, e2 = np.asarray(e1, dtype=np.float64), np.asarray(e2, dtype=np.float64)
    V = np.array([c, c + e1, c + e1 + e2, c + e2])
    return V, np.array([[0, 1, 2], [0, 2, 3]])


def room_objects(lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator,
                 photos: tx.PhotoLibrary | None) -> list[SceneObject]:
    """Six textured quads forming the axis-aligned box [lo, hi] (floor, ceiling, 4 walls)."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    size = hi - lo
    ex, ey, ez = np.diag(size)
    faces = {
        "floor": (lo, ex, ey), "ceiling": (lo + ez, ex, ey),
        "wall_y0": (lo, ex, ez), "wall_y1": (lo + ey, ex, ez),
        "wall_x0": (lo, ey, ez), "wall_x1": (lo + ex, ey, ez),
    }
    def texture():
        tex = tx.random_texture(rng, photos)
        # large textureless or periodic areas: not too often
        if tex.kind in ("weak", "repetitive") and rng.random() < 0.5:
            tex = tx.random_texture(rng, photos)
        return tex

    wall_textures = [texture() for _ in range(int(rng.integers(1, 4)))]
    out = []
    for name, (c, e1, e2) in faces.items():
        if name in ("floor", "ceiling"):
            tex = texture()
        else:
            tex = wall_textures[int(rng.integers(len(wall_textures)))]
        V, T = quad(c, e1, e2)
        A = np.eye(4)
        s = rng.uniform(0.3, 1.0)  # texture units per normalised unit
        A[:3, :3] = np.eye(3) * s
        A[:3, 3] = rng.uniform(-5, 5, 3)
        out.append(SceneObject(V, T, tex, A, smooth=False, name=name))
    return out


def _intrinsics(rng, config) -> np.ndarray:
    W, H = config.width, config.height
    fov = np.radians(rng.uniform(*config.fov_range))
    f = 0.5 * W / np.tan(0.5 * fov)
    cx = 0.5 * W + rng.normal(0, 0.01 * W)
    cy = 0.5 * H + rng.normal(0, 0.01 * H)
    return np.array([[f, 0, cx], [0, f * (1 + rng.normal(0, 0.002)), cy], [0, 0, 1.0]])


def _roll(R: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R


def make_rig(kind: str, n: int, K: np.ndarray, width: int, height: int,
             rng: np.random.Generator) -> list[Camera]:
    """``n`` cameras of a rig around the normalised scene (objects near the origin)."""
    half_fov = np.arctan(0.5 * min(width / K[0, 0], height / K[1, 1]))
    D = max(2.3, 1.3 / np.tan(half_fov) * rng.uniform(0.75, 1.25))
    up = np.array([0.0, 0.0, 1.0])
    centers, targets = [], []
    if kind == "ring":
        elev = np.radians(rng.uniform(10, 45))
        step = np.radians(rng.uniform(4, 12))
        a0 = rng.uniform(0, 2 * np.pi)
        for k in range(n):
            a = a0 + k * step
            centers.append(D * np.array([np.cos(elev) * np.cos(a), np.cos(elev) * np.sin(a), np.sin(elev)]))
            targets.append(rng.normal(0, 0.1, 3))
    elif kind == "hemisphere":
        el, az = np.radians(rng.uniform(25, 65)), rng.uniform(0, 2 * np.pi)
        axis = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        b1 = np.cross(axis, up)
        b1 /= np.linalg.norm(b1)
        b2 = np.cross(axis, b1)
        cap = np.radians(rng.uniform(15, 40))
        for k in range(n):
            r = cap * np.sqrt(rng.random())
            phi = rng.uniform(0, 2 * np.pi)
            dvec = np.cos(r) * axis + np.sin(r) * (np.cos(phi) * b1 + np.sin(phi) * b2)
            centers.append(D * rng.uniform(0.9, 1.1) * dvec)
            targets.append(rng.normal(0, 0.1, 3))
    elif kind in ("forward", "sideways"):
        az = rng.uniform(0, 2 * np.pi)
        fwd = np.array([np.cos(az), np.sin(az), 0.0])
        right = np.cross(fwd, up)
        h = rng.uniform(-0.2, 0.6)
        if kind == "forward":
            travel = rng.uniform(0.4, 1.2)
            start = -fwd * (D + travel) + up * h
            for k in range(n):
                c = start + fwd * travel * k / max(n - 1, 1) + rng.normal(0, 0.01, 3)
                centers.append(c)
                look = fwd + rng.normal(0, 0.05, 3) - up * 0.15 * h
                targets.append(c + look)
        else:
            width_ = rng.uniform(0.5, 1.5)
            converge = rng.random() < 0.5
            for k in range(n):
                s = width_ * (k / max(n - 1, 1) - 0.5)
                c = -fwd * D + right * s + up * h + rng.normal(0, 0.01, 3)
                centers.append(c)
                targets.append(rng.normal(0, 0.1, 3) if converge
                               else c + fwd + rng.normal(0, 0.03, 3) - up * 0.15 * h)
    else:
        raise ValueError(f"unknown rig {kind!r} (one of {RIGS})")
    cams = []
    for k, (c, tg) in enumerate(zip(centers, targets)):
        R, _ = look_at(c, tg, up)
        R = _roll(R, np.radians(rng.normal(0, 2.0)))
        cams.append(Camera(K=K, R=R, t=-R @ c, width=width, height=height, name=f"{k:08d}"))
    return cams


def place_objects(rng: np.random.Generator, count: int, cameras: list[Camera],
                  photos: tx.PhotoLibrary | None, clearance: float = 0.35) -> list[SceneObject]:
    """Random shapes at random poses near the origin, kept ``clearance`` away from cameras."""
    centers = np.array([c.center for c in cameras])
    objects = []
    tries = 0
    while len(objects) < count and tries < 20 * max(count, 1):
        tries += 1
        kind = SHAPES[int(rng.choice(len(SHAPES), p=_SHAPE_WEIGHTS / _SHAPE_WEIGHTS.sum()))]
        V, T, smooth = make_shape(kind, rng)
        size = rng.uniform(0.25, 0.65) if kind not in ("plate", "rod") else rng.uniform(0.3, 0.6)
        R = tx.random_rotation(rng)
        pos = rng.normal(0, 0.5, 3)
        pos *= min(1.0, 1.0 / max(np.linalg.norm(pos), 1e-9))  # within the unit ball
        Vw = (V * size) @ R.T + pos
        radius = np.linalg.norm(Vw - pos, axis=1).max()
        if np.min(np.linalg.norm(centers - pos, axis=1)) < radius + clearance:
            continue
        objects.append(SceneObject(Vw, T, tx.random_texture(rng, photos),
                                   _texture_frame(R, pos, size), smooth, name=kind))
    return objects


def scaled_objects(objects: list[SceneObject], s: float) -> list[SceneObject]:
    """The objects with world coordinates multiplied by ``s`` (textures follow)."""
    S = np.diag([1 / s, 1 / s, 1 / s, 1.0])
    return [dataclasses.replace(ob, vertices=ob.vertices * s, to_texture=ob.to_texture @ S)
            for ob in objects]


# --- per-view appearance -------------------------------------------------------------------------

def finish_image(rgb: np.ndarray, rng: np.random.Generator, config: SceneConfig) -> np.ndarray:
    """Exposure, white balance, blur and noise (if enabled), then 8-bit."""
    img = np.asarray(rgb, dtype=np.float64)
    if config.appearance_changes:
        gain = np.exp(rng.uniform(-config.exposure, config.exposure))
        wb = np.exp(rng.uniform(-config.white_balance, config.white_balance, 3))
        img = np.clip(img * gain * wb, 0, 1).astype(np.float32)
        sigma = rng.uniform(*config.blur_sigma)
        if sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, borderType=cv2.BORDER_REFLECT)
        read = rng.uniform(*config.noise_sigma) / 255.0
        shot = rng.uniform(0.0, 0.01)
        std = np.sqrt(read ** 2 + shot ** 2 * img)
        img = img + rng.standard_normal(img.shape).astype(np.float32) * std
    return np.clip(np.round(np.clip(img, 0, 1) * 255.0), 0, 255).astype(np.uint8)


# --- view selection and depth ranges --------------------------------------------------------------

def depth_range_of(depth: np.ndarray, percentiles=(0.0, 100.0), margins=(0.9, 1.1), mask=None):
    """Percentiles of the valid depth (within ``mask`` if given) times the margins."""
    z = depth[(depth > 0) & mask] if mask is not None else depth[depth > 0]
    if z.size == 0:
        raise CiderError("rendered view has no valid depth")
    lo, hi = np.percentile(z, percentiles)
    return float(lo * margins[0]), float(hi * margins[1])


def sparse_points(depths, cameras, stride: int = 8, rel_tol: float = 0.01):
    """SfM-like sparse points and visibility from the depth maps.

    Every ``stride``-th pixel of every view is back-projected; a point is visible in a view
    where it projects inside the image, in front, with the depth map agreeing within
    ``rel_tol`` (relative).
    """
    pts = []
    for d, cam in zip(depths, cameras):
        uv = cam.pixel_grid()[stride // 2::stride, stride // 2::stride].reshape(-1, 2)
        z = d[stride // 2::stride, stride // 2::stride].reshape(-1).astype(np.float64)
        pts.append(cam.backproject(uv[z > 0], z[z > 0]))
    P = np.concatenate(pts) if pts else np.zeros((0, 3))
    vis = []
    for d, cam in zip(depths, cameras):
        uv, z = cam.project(P)
        c = np.floor(uv[:, 0]).astype(np.int64)
        r = np.floor(uv[:, 1]).astype(np.int64)
        inside = (z > 0) & (c >= 0) & (r >= 0) & (c < cam.width) & (r < cam.height)
        ok = np.zeros(len(P), dtype=bool)
        ii = np.nonzero(inside)[0]
        dz = d[r[ii], c[ii]]
        ok[ii] = (dz > 0) & (np.abs(dz - z[ii]) <= rel_tol * z[ii])
        vis.append(np.nonzero(ok)[0])
    return P, vis


def select_pairs(depths, cameras, max_sources: int = 10) -> list[list[tuple[int, float]]]:
    """pairs[ref] = [(src, score)] with MVSNet's triangulation-angle score over shared points."""

    P, vis = sparse_points(depths, cameras)
    return view_selection(cameras, P, vis, num_sources=max_sources)


# --- the scene ---------------------------------------------------------------------------------

def _light(rng, cameras, lo, hi) -> dict:
    """A point light above and around the cameras (normalised units), inside the room."""
    centers = np.array([c.center for c in cameras])
    mid = centers.mean(axis=0)
    D = max(float(np.linalg.norm(mid)), 1.0)
    pos = mid + np.array([0, 0, 1.0]) * rng.uniform(0.2, 0.8) + rng.normal(0, 0.25 * D, 3) * [1, 1, 0.3]
    margin = 0.15 * (hi - lo)  # not too close to a wall: moving it would change too much
    pos = np.clip(pos, lo + margin, hi - margin)
    ambient = rng.uniform(0.25, 0.45)
    return {"position": pos, "ambient": ambient,
            "diffuse": rng.uniform(0.95, 1.1) - ambient,
            "colour": np.exp(rng.uniform(-0.04, 0.04, 3)), "shadow_transmission": rng.uniform(0.3, 0.6),
            "distance": D}


def _child_seed(seed, key: int) -> np.random.SeedSequence:
    """A stream of its own for ``seed`` (child ``key`` of its SeedSequence)."""
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    return np.random.SeedSequence(ss.entropy, spawn_key=(*ss.spawn_key, key), pool_size=ss.pool_size)


class PhotoLook:
    """The photo-like appearance of one scene, drawn from a stream of its own (so turning it
    on or off leaves the geometry, textures and the other appearance draws as they are).

    Per scene: JPEG quality (or none), vignetting strength, specular objects; per view (when
    ``appearance_changes``): a light offset within a ball of radius ``look_light_motion``
    (relative to the camera distance) and an exposure gain.
    """

    def __init__(self, rng: np.random.Generator, config: SceneConfig):
        self.rng = rng
        self.config = config
        n = config.num_views
        quality = int(rng.integers(config.jpeg_quality[0], config.jpeg_quality[1] + 1))
        self.jpeg_quality = quality if rng.random() < config.jpeg_probability else None
        self.vignetting = float(rng.uniform(0.0, config.vignetting))
        if config.appearance_changes:
            self.gains = np.exp(rng.uniform(-config.look_exposure, config.look_exposure, n))
            d = rng.normal(size=(n, 3))
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
            self.light_offsets = d * rng.random((n, 1))
        else:
            self.gains = np.ones(n)
            self.light_offsets = np.zeros((n, 3))
        W, H = config.width, config.height
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        r2 = ((u - 0.5 * W) ** 2 + (v - 0.5 * H) ** 2) / (0.25 * (W * W + H * H))
        self.vignette = 1.0 - self.vignetting * r2

    def with_specular(self, objects: list[SceneObject]) -> list[SceneObject]:
        c = self.config
        out = []
        for ob in objects:
            if self.rng.random() < c.specular_probability:
                ob = dataclasses.replace(ob, specular=float(self.rng.uniform(*c.specular_strength)),
                                         shininess=float(self.rng.uniform(*c.shininess)))
            out.append(ob)
        return out

    def linear(self, rgb: np.ndarray, view: int) -> np.ndarray:
        return rgb * (self.gains[view] * self.vignette)[..., None]

    def encode(self, img: np.ndarray) -> np.ndarray:
        if self.jpeg_quality is None:
            return img
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[..., ::-1]),
                               [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()

    def info(self, objects: list[SceneObject]) -> dict:
        return {"jpeg_quality": self.jpeg_quality, "vignetting": self.vignetting,
                "specular": [ob.specular for ob in objects]}


def generate_scene(seed, config: SceneConfig | None = None, sink=None, view_selection: bool = True) -> Scene:
    """A random scene and its views; identical for the same ``seed`` (int, sequence of ints,
    ``np.random.SeedSequence``) and config.

    ``sink``: called as ``sink(k, image, depth, camera, background)`` for every view as soon as
    it is rendered (camera with its depth range; background None for room scenes); the views
    are then not kept in the Scene, except the depth maps that view selection needs.
    ``view_selection=False``: no pairs (``Scene.pairs`` None), and nothing per view is kept.

    The main stream ``default_rng(seed)`` draws the scene; family 'mixed' draws the family
    from child stream 7 of the seed and the photo-like look from child stream 11, so a room
    scene of 'mixed' is the room scene of family 'room' (same seed, config otherwise equal).
    """
    config = config or SceneConfig()
    config.validate()
    family = config.family
    if family == "mixed":
        choice = np.random.default_rng(_child_seed(seed, 7)).random()
        family = "tabletop" if choice < config.tabletop_share else "room"
    rng = np.random.default_rng(seed)
    photos = tx.PhotoLibrary(config.texture_dir) if config.texture_dir else None
    if photos is not None and not len(photos):
        raise CiderError(f"{config.texture_dir}: no images found for photo textures")
    look = None
    if config.photo_look == "all" or (config.photo_look == family == "tabletop"):
        look = PhotoLook(np.random.default_rng(_child_seed(seed, 11)), config)
    if family == "tabletop":
        return tabletop_scene(rng, config, photos, look, sink, view_selection)
    return room_scene(rng, config, photos, look, sink, view_selection)


def room_scene(rng: np.random.Generator, config: SceneConfig, photos, look: PhotoLook | None,
               sink=None, view_selection: bool = True) -> Scene:
    """Objects at random poses inside a textured room that encloses the cameras."""
    rig = config.rig if config.rig != "random" else RIGS[int(rng.integers(len(RIGS)))]
    K = _intrinsics(rng, config)
    cams = make_rig(rig, config.num_views, K, config.width, config.height, rng)
    count = int(rng.integers(config.num_objects[0], config.num_objects[1] + 1))
    objects = place_objects(rng, count, cams, photos)
    if look is not None:
        objects = look.with_specular(objects)
    # the room encloses the cameras and the objects with a random margin on every side
    centers = np.array([c.center for c in cams])
    lo = np.minimum(centers.min(axis=0), -1.3) - rng.uniform(0.4, 3.0, 3)
    hi = np.maximum(centers.max(axis=0), 1.3) + rng.uniform(0.4, 3.0, 3)
    lo[2] = min(centers[:, 2].min() - 0.3, -rng.uniform(0.6, 1.3))
    light = _light(rng, cams, lo, hi)
    for ob in objects:  # a light inside an object would leave the scene in its shadow
        c = ob.vertices.mean(axis=0)
        r = np.linalg.norm(ob.vertices - c, axis=1).max()
        if np.linalg.norm(light["position"] - c) < r + 0.05:
            light["position"] = np.clip(centers.mean(axis=0) + [0, 0, 0.3], lo + 0.05, hi - 0.05)
            break
    objects += room_objects(lo, hi, rng, photos)
    scale = float(np.exp(rng.uniform(np.log(config.scale_range[0]), np.log(config.scale_range[1]))))
    objects = scaled_objects(objects, scale)
    cams = [dataclasses.replace(c, t=c.t * scale) for c in cams]
    lo, hi = lo * scale, hi * scale
    light["position"] = light["position"] * scale
    renderer = Renderer(objects, config.num_threads)

    images, depths, ranges = [], [], []
    for k, cam in enumerate(cams):
        lv = dict(light)
        if config.appearance_changes:
            jitter = rng.normal(0, config.light_jitter * light["distance"] * scale, 3)
            if look is not None:
                jitter = jitter + look.light_offsets[k] * config.look_light_motion * light["distance"] * scale
            lv["position"] = np.clip(light["position"] + jitter, lo + 1e-3 * scale, hi - 1e-3 * scale)
        rgb, depth = renderer.render(cam, lv, shadows=config.shadows, supersample=config.supersample)
        if look is not None:
            rgb = look.linear(rgb, k)
        img = finish_image(rgb, rng, config)
        img = look.encode(img) if look is not None else img
        ranges.append(depth_range_of(depth, config.depth_percentiles, config.depth_margins))
        cams[k] = dataclasses.replace(cam, depth_range=ranges[-1])
        if sink is not None:
            sink(k, img, depth, cams[k], None)
        else:
            images.append(img)
        if sink is None or view_selection:
            depths.append(depth)
    pairs = select_pairs(depths, cams, config.max_sources) if view_selection else None
    info = {"family": "room", "rig": rig, "scale": scale, "num_objects": len(objects) - 6,
            "shapes": [ob.name for ob in objects[:-6]],
            "textures": [ob.texture.kind for ob in objects]}
    if look is not None:
        info.update(look.info(objects[:-6]))
    return Scene(images, depths, cams, ranges, pairs, info)


# --- tabletop scenes -----------------------------------------------------------------------------

def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def tabletop_objects(rng: np.random.Generator, count: int, photos: tx.PhotoLibrary | None,
                     photo_probability: float = 0.5) -> list[SceneObject]:
    """``count`` shapes (fewer if they do not fit) resting on the plane z = 0, centred on the
    origin:
    upright (turned about z) or at random orientations, side by side or stacked on an earlier
    one (the lowest vertex on the highest vertex of that object under its footprint)."""
    objects, radii, xys = [], [], []
    for i in range(count):
        kind = SHAPES[int(rng.choice(len(SHAPES), p=_SHAPE_WEIGHTS / _SHAPE_WEIGHTS.sum()))]
        V, T, smooth = make_shape(kind, rng)
        size = rng.uniform(0.3, 0.6)
        R = _rot_z(rng.uniform(0, 2 * np.pi)) if rng.random() < 0.6 else tx.random_rotation(rng)
        Vr = (V * size) @ R.T
        r = float(np.linalg.norm(Vr[:, :2], axis=1).max())
        if objects and rng.random() < 0.3:  # stacked on object j
            j = int(rng.integers(len(objects)))
            xy = xys[j] + rng.normal(0, 0.03, 2)
            Vj = objects[j].vertices
            under = np.linalg.norm(Vj[:, :2] - xy, axis=1) <= r
            bottom = float(Vj[under, 2].max() if np.any(under) else Vj[:, 2].max())
        else:
            for _try in range(30):
                xy = rng.normal(0, 0.35, 2)
                if all(np.linalg.norm(xy - q) >= r + rq for q, rq in zip(xys, radii)):
                    break
            else:
                continue
            bottom = 0.0
        pos = np.array([xy[0], xy[1], bottom - Vr[:, 2].min()])
        tex = tx.random_texture(rng, photos, photo_probability=photo_probability)
        objects.append(SceneObject(Vr + pos, T, tex, _texture_frame(R, pos, size), smooth, name=kind))
        radii.append(r)
        xys.append(xy)
    V = np.concatenate([ob.vertices for ob in objects])[:, :2]
    shift = np.r_[-0.5 * (V.min(axis=0) + V.max(axis=0)), 0.0]  # the group centred at the origin
    T = np.eye(4)
    T[:3, 3] = -shift
    return [dataclasses.replace(ob, vertices=ob.vertices + shift, to_texture=ob.to_texture @ T)
            for ob in objects]


class Table:
    """A table top (box, ``name`` 'table') or turntable (disc) with its top face at z = 0
    centred at the origin, ``thickness`` deep; its size (half width or radius) is chosen
    later (:meth:`object`).  Textured, weakly so a quarter of the time."""

    def __init__(self, rng: np.random.Generator, thickness: float, photos: tx.PhotoLibrary | None,
                 photo_probability: float = 0.5):
        self.name = "table" if rng.random() < 0.5 else "turntable"
        self.aspect = rng.uniform(1.0, 1.3, 2)
        self.rotation = _rot_z(rng.uniform(0, 2 * np.pi))
        self.thickness = float(thickness)
        self.texture = tx.random_texture(rng, photos, kind="weak" if rng.random() < 0.25 else None,
                                         photo_probability=photo_probability)
        A = np.eye(4)
        A[:3, :3] = _rot_z(rng.uniform(0, 2 * np.pi)).T * rng.uniform(0.4, 1.5)
        A[:3, 3] = rng.uniform(-5, 5, 3)
        self.to_texture = A

    def reach(self, xy: np.ndarray) -> np.ndarray:
        """The smallest sizes at which the top face contains the points ``xy`` (N, 2)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if self.name == "turntable":
            return np.linalg.norm(xy, axis=1)
        q = xy @ self.rotation[:2, :2]  # R^T xy: the table's own frame
        return np.maximum(np.abs(q[:, 0]) / self.aspect[0], np.abs(q[:, 1]) / self.aspect[1])

    def reach_to(self, origin: np.ndarray, direction: np.ndarray) -> float:
        """The smallest size at which the ray hits the top face (inf if it misses z = 0)."""
        if direction[2] >= -1e-12:
            return float("inf")
        X = origin + (-origin[2] / direction[2]) * direction
        return float(self.reach(X[:2])[0])

    def object(self, size: float) -> SceneObject:
        G = o3d.geometry.TriangleMesh
        h = self.thickness
        if self.name == "table":
            e = np.array([2 * size * self.aspect[0], 2 * size * self.aspect[1], h])
            V, T = _legacy_arrays(G.create_box(*e))
            V = (V - [e[0] / 2, e[1] / 2, h]) @ self.rotation.T
        else:
            V, T = _legacy_arrays(G.create_cylinder(radius=size, height=h, resolution=96, split=1))
            V[:, 2] -= h / 2
        return SceneObject(V, T, self.texture, self.to_texture, smooth=False, name=self.name)


def _probe_rays(cam: Camera, steps: int = 32) -> np.ndarray:
    """World directions (camera z = 1) through a coarse grid of image points, borders included."""
    u, v = np.meshgrid(np.linspace(0, cam.width, steps + 1), np.linspace(0, cam.height, steps + 1))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    return (pix @ np.linalg.inv(cam.K).T) @ cam.R


def _depth_ratio(cam: Camera, dirs: np.ndarray, t_objects: np.ndarray, table: Table, size: float) -> float:
    """dmax/dmin of the nearest object or table-top (z = 0) hits of ``dirs``."""
    C = cam.center
    t = np.asarray(t_objects, dtype=np.float64).copy()
    down = np.nonzero(dirs[:, 2] < -1e-12)[0]
    tt = -C[2] / dirs[down, 2]
    X = C + tt[:, None] * dirs[down]
    on = table.reach(X[:, :2]) <= size
    t[down[on]] = np.minimum(t[down[on]], tt[on])
    t = t[np.isfinite(t) & (t > 0)]
    return float(t.max() / t.min()) if t.size else 1.0


def tabletop_directions(rng: np.random.Generator, n: int) -> tuple[str, np.ndarray]:
    """Unit directions from the target to the cameras: a ring at one elevation or rows of a
    hemisphere cap, 20-45 deg elevation, 5-15 deg between neighbouring views."""
    step = np.radians(rng.uniform(5, 15))
    a0 = rng.uniform(0, 2 * np.pi)
    if rng.random() < 0.5 or n < 4:
        rig = "ring"
        elev = np.radians(rng.uniform(20, 45))
        el = np.full(n, elev) + np.radians(rng.normal(0, 0.5, n))
        az = a0 + np.arange(n) * step / np.cos(elev)
    else:
        rig = "cap"
        rows = 2 if n < 9 else 3
        rows = min(rows, 1 + int(np.radians(25) // step))
        cols = int(np.ceil(n / rows))
        e0 = rng.uniform(np.radians(20), np.radians(45) - (rows - 1) * step)
        el, az = [], []
        for j in range(rows):
            e = e0 + j * step
            for i in (range(cols) if j % 2 == 0 else range(cols - 1, -1, -1)):  # snake order
                el.append(e)
                az.append(a0 + (i + 0.5 * (j % 2)) * step / np.cos(e))
        el = np.array(el[:n]) + np.radians(rng.normal(0, 0.5, n))
        az = np.array(az[:n]) + np.radians(rng.normal(0, 0.5, n))
    return rig, np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)


def _tabletop_cameras(D, dirs, targets, rolls, K, W, H) -> list[Camera]:
    cams = []
    for k, (dv, tg, roll) in enumerate(zip(dirs, targets, rolls)):
        c = tg + D * dv
        R, _ = look_at(c, tg, np.array([0.0, 0.0, 1.0]))
        R = _roll(R, roll)
        cams.append(Camera(K=K, R=R, t=-R @ c, width=W, height=H, name=f"{k:08d}"))
    return cams


def _uniform_background(kind: str, rng: np.random.Generator, center, radius: float) -> SceneObject:
    """A textureless, unlit dome (sphere) around the scene: near-black, bright or a colour."""
    if kind == "black":
        colour = rng.uniform(0.0, 0.04) * np.exp(rng.uniform(-0.2, 0.2, 3))
    elif kind == "white":
        colour = rng.uniform(0.8, 1.0) * np.exp(rng.uniform(-0.03, 0.03, 3))
    else:
        colour = tx.random_colour(rng, 0.15, 0.75)
    V, T = _legacy_arrays(o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=12))
    return SceneObject(V * radius + center, T, tx.UniformTexture(np.clip(colour, 0, 1)),
                       smooth=False, name=f"background_{kind}", unlit=True)


def tabletop_scene(rng: np.random.Generator, config: SceneConfig, photos, look: PhotoLook | None,
                   sink=None, view_selection: bool = True) -> Scene:
    """1-3 objects on a table or turntable before a background, seen from a ring or cap.

    The camera distance frames the objects (35-75 % of the smaller half field of view), then
    the table size is set (bisection) so that the largest dmax/dmin of object + table over
    the views is a draw from ``tabletop_ratio`` (the distance too where the table size alone
    cannot).  In 4 scenes in 5 the table is no larger than leaves background at the top
    centre of every view; where that gives a smaller ratio, it is kept unless under the low
    end of ``tabletop_ratio``.  The depth ranges come from the pixels that do not hit the
    background, background pixels outside them get depth 0.
    """
    W, H, n = config.width, config.height, config.num_views
    K = _intrinsics(rng, dataclasses.replace(config, fov_range=config.tabletop_fov_range))
    count = int(rng.integers(config.tabletop_objects[0], config.tabletop_objects[1] + 1))
    p_photo = config.tabletop_photo_probability
    objects = tabletop_objects(rng, count, photos, p_photo)
    if look is not None:
        objects = look.with_specular(objects)
    background = config.tabletop_backgrounds[int(rng.integers(len(config.tabletop_backgrounds)))]
    Vo = np.concatenate([ob.vertices for ob in objects])
    reach = float(np.linalg.norm(Vo[:, :2], axis=1).max())
    # in a room the table is a block standing on the floor, before a dome a floating slab
    thickness = rng.uniform(0.6, 1.5) * reach if background == "room" else rng.uniform(0.04, 0.25) * reach
    table = Table(rng, thickness, photos, p_photo)
    rig, dirs = tabletop_directions(rng, n)
    target = np.array([*rng.normal(0, 0.05, 2), rng.uniform(0.3, 0.6) * Vo[:, 2].max()])
    targets = target + rng.normal(0, 0.02, (n, 3))
    rolls = np.radians(rng.normal(0, 2.0, n))
    ratio = rng.uniform(*config.tabletop_ratio)
    fill = rng.uniform(0.35, 0.75)  # of the smaller half field of view, by the objects
    r_obj = float(np.linalg.norm(Vo - target, axis=1).max())
    half_fov = np.arctan(0.5 * min(W / K[0, 0], H / K[1, 1]))
    near = r_obj + 0.3
    probe = Renderer(objects, config.num_threads)
    hits = {}

    def hits_at(D):
        if D not in hits:
            cams_ = _tabletop_cameras(D, dirs, targets, rolls, K, W, H)
            rays = [_probe_rays(c) for c in cams_]
            hits[D] = [(c, r, probe.cast(c.center, r)["t_hit"]) for c, r in zip(cams_, rays)]
        return hits[D]

    def worst(D, size):  # over the views, on a coarse grid of rays
        return max(_depth_ratio(c, r, t, table, size) for c, r, t in hits_at(D))

    def solve(f, lo, hi, target, increasing):  # f(x) = target in [lo, hi], geometric bisection
        for _ in range(30):
            mid = np.sqrt(lo * hi)
            if (f(mid) > target) == increasing:
                hi = mid
            else:
                lo = mid
        return np.sqrt(lo * hi)

    # framing first: the objects fill a part of the view; then the table size sets the ratio,
    # mostly no larger than leaves background at the top of every view; the distance only
    # where the smallest table gives too large a ratio or the largest one less than the least
    D = max(near, r_obj / np.tan(fill * half_fov))
    s_min, s_max = 1.05 * reach + 0.05, 4.0 * reach + 0.3
    if rng.random() < 0.8:
        s_top = min(table.reach_to(c.center, _probe_rays(c, 2)[1]) for c, _, _ in hits_at(D))
        s_max = max(s_min, min(s_max, s_top))
    least = config.tabletop_ratio[0]
    if worst(D, s_min) > ratio:
        size = s_min
        D = solve(lambda x: worst(x, size), D, 200.0 * D, ratio, increasing=False)
    elif worst(D, s_max) >= ratio:
        size = solve(lambda x: worst(D, x), s_min, s_max, ratio, increasing=True)
    else:
        size = s_max
        if worst(D, size) < least:
            D = (solve(lambda x: worst(x, size), near, D, least, increasing=False)
                 if worst(near, size) > least else near)
    table = table.object(size)
    cams = _tabletop_cameras(D, dirs, targets, rolls, K, W, H)
    centers = np.array([c.center for c in cams])
    el, az = np.radians(rng.uniform(35, 80)), rng.uniform(0, 2 * np.pi)
    ambient = rng.uniform(0.2, 0.45)
    light = {"position": target + D * rng.uniform(0.5, 1.2) * np.array(
                 [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]),
             "ambient": ambient, "diffuse": rng.uniform(0.95, 1.1) - ambient,
             "colour": np.exp(rng.uniform(-0.04, 0.04, 3)), "shadow_transmission": rng.uniform(0.3, 0.6)}
    if background == "room":
        ext = np.r_[reach, reach, 0.0] * 2.5
        lo = np.minimum(centers.min(axis=0), -ext) - rng.uniform(0.1, 0.6, 3) * D
        hi = np.maximum(np.maximum(centers.max(axis=0), light["position"]), ext) + rng.uniform(0.1, 0.6, 3) * D
        lo[2] = -thickness
        back = room_objects(lo, hi, rng, photos)
        light["position"] = np.clip(light["position"], lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo))
    else:
        lo = hi = None
        back = [_uniform_background(background, rng, target, D * rng.uniform(3.0, 6.0))]
    scale = float(np.exp(rng.uniform(np.log(config.scale_range[0]), np.log(config.scale_range[1]))))
    everything = scaled_objects(objects + [table] + back, scale)
    cams = [dataclasses.replace(c, t=c.t * scale) for c in cams]
    light["position"] = light["position"] * scale
    renderer = Renderer(everything, config.num_threads)
    fg = np.arange(len(objects) + 1)

    images, depths, backgrounds, ranges = [], [], [], []
    for k, cam in enumerate(cams):
        lv = dict(light)
        if config.appearance_changes:
            if look is not None:
                jitter = look.light_offsets[k] * config.look_light_motion * D * scale
            else:
                jitter = rng.normal(0, config.light_jitter * D * scale, 3)
            lv["position"] = light["position"] + jitter
            if lo is not None:
                pad = 1e-3 * (hi - lo)
                lv["position"] = np.clip(lv["position"], (lo + pad) * scale, (hi - pad) * scale)
        rgb, depth, ids = renderer.render(cam, lv, shadows=config.shadows, supersample=config.supersample,
                                          with_ids=True)
        if look is not None:
            rgb = look.linear(rgb, k)
        img = finish_image(rgb, rng, config)
        img = look.encode(img) if look is not None else img
        bg = ~np.isin(ids, fg)
        dmin, dmax = depth_range_of(depth, config.depth_percentiles, config.depth_margins, ~bg)
        depth[bg & ((depth < dmin) | (depth > dmax))] = 0.0
        ranges.append((dmin, dmax))
        cams[k] = dataclasses.replace(cam, depth_range=ranges[-1])
        if sink is not None:
            sink(k, img, depth, cams[k], bg)
        else:
            images.append(img)
            backgrounds.append(bg)
        if sink is None or view_selection:
            depths.append(depth)
    pairs = select_pairs(depths, cams, config.max_sources) if view_selection else None
    info = {"family": "tabletop", "rig": rig, "background": background, "table": table.name,
            "scale": scale, "num_objects": len(objects), "shapes": [ob.name for ob in objects],
            "textures": [ob.texture.kind for ob in objects + [table] + back],
            "table_top": 0.0, "object_bottoms": [float(ob.vertices[:, 2].min() * scale) for ob in objects],
            "camera_distance": float(D * scale)}
    if look is not None:
        info.update(look.info(objects))
    return Scene(images, depths, cams, ranges, pairs, info, backgrounds if sink is None else [])


# --- writing ---------------------------------------------------------------------------------

def write_scene_mvsnet(scene: Scene, out_dir, extra_info: dict | None = None) -> Path:
    """Write ``images/NNNNNNNN.png``, ``cams/NNNNNNNN_cam.txt``, ``depths/NNNNNNNN.pfm``,
    ``masks/NNNNNNNN.png`` (255 = background; when the scene has backgrounds), ``pair.txt``
    and ``scene.json`` (written last) under ``out_dir``."""
    out = Path(out_dir)
    for i, (img, depth, cam) in enumerate(zip(scene.images, scene.depths, scene.cameras)):
        write_view(out, i, img, depth, cam, None if scene.backgrounds is None else scene.backgrounds[i])
    return write_scene_files(scene, out, extra_info)


def write_view(out_dir, i: int, img: np.ndarray, depth: np.ndarray, cam: Camera, background=None) -> None:
    """View ``i`` of a scene under ``out_dir``: image, cam (with ``cam.depth_range``), depth and,
    when ``background`` is given, its mask (a :func:`generate_scene` sink)."""
    out = Path(out_dir)
    for sub in ("images", "cams", "depths") + (("masks",) if background is not None else ()):
        (out / sub).mkdir(parents=True, exist_ok=True)
    dmin, dmax = cam.depth_range
    write_image(out / "images" / f"{i:08d}.png", img)
    write_cam(out / "cams" / cam_filename(i), cam.extrinsic, cam.K, dmin, dmax)
    write_pfm(out / "depths" / f"{i:08d}.pfm", depth)
    if background is not None:
        write_image(out / "masks" / f"{i:08d}.png", np.where(background, 255, 0).astype(np.uint8))


def write_scene_files(scene: Scene, out_dir, extra_info: dict | None = None) -> Path:
    """``pair.txt`` (unless the scene has no pairs) and ``scene.json`` (last) of a scene whose
    views are written (:func:`write_view`)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if scene.pairs is not None:
        write_pair(out / "pair.txt", scene.pairs)
    info = dict(scene.info)
    info.update(extra_info or {})
    if scene.pairs is None:
        info["pairs"] = False
    info["num_views"] = len(scene.cameras)
    write_json(out / "scene.json", info)
    return out


_TMP_RE = re.compile(r"^\.(scene_\d+)\.tmp-(\d+)-")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def scene_is_complete(path) -> bool:
    return (Path(path) / "scene.json").is_file()


def generate_dataset(out_dir, num_scenes: int, seed: int = 0, config: SceneConfig | None = None,
                     progress: bool = True, view_selection: bool = True) -> list[Path]:
    """Write ``out_dir/scene_00000`` ... ``scene_{num_scenes-1}``, skipping complete scenes.

    Views are written as they are rendered; ``view_selection=False``: no ``pair.txt`` (scene.json
    says ``"pairs": false``), and memory does not grow with the number of views.

    Scene ``i`` uses seed ``[seed, i]``, so a resumed or extended run makes the same scenes.
    Each scene is written to ``.scene_NNNNN.tmp-PID-*`` and renamed when complete; leftovers
    of crashed runs (dead PID) are removed.
    """
    config = config or SceneConfig()
    config.validate()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for p in out.iterdir():
        m = _TMP_RE.match(p.name)
        if m and p.is_dir() and not _pid_alive(int(m.group(2))):
            shutil.rmtree(p, ignore_errors=True)
    paths = []
    done = 0
    t_start = time.perf_counter()
    for i in range(num_scenes):
        name = f"scene_{i:05d}"
        final = out / name
        paths.append(final)
        if scene_is_complete(final):
            continue
        t0 = time.perf_counter()
        tmp = Path(tempfile.mkdtemp(prefix=f".{name}.tmp-{os.getpid()}-", dir=out))
        try:
            def sink(k, img, depth, cam, background, tmp=tmp):
                write_view(tmp, k, img, depth, cam, background)

            scene = generate_scene([int(seed), i], config, sink=sink, view_selection=view_selection)
            write_scene_files(scene, tmp, {"seed": [int(seed), i], "config": dataclasses.asdict(config)})
            if final.exists():
                if scene_is_complete(final):  # another process finished it meanwhile
                    shutil.rmtree(tmp, ignore_errors=True)
                    continue
                shutil.rmtree(final)  # an incomplete folder not made by us
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        done += 1
        if progress:
            print(f"[synthetic] {name}: {time.perf_counter() - t0:.2f} s "
                  f"({i + 1}/{num_scenes}, {done} new, {time.perf_counter() - t_start:.1f} s total)",
                  file=sys.stderr, flush=True)
    return paths
