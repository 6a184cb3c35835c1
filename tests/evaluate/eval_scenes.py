"""Scenes whose answers are known exactly, shared by the tests of cider_pipeline.evaluate.

A ring of cameras around the unit sphere, the sphere's analytic depth, a workspace of such depth
maps and a sparse reference whose observations sit on its depth-map pixel centres.
"""
from pathlib import Path

import cv2
import numpy as np

from cider_pipeline import workspace as ws
from cider_pipeline.evaluate.reference import SparseReference
from cider_pipeline.geometry import Camera, look_at
from cider_pipeline.io import mvsnet
from cider_pipeline.io.images import write_image
from cider_pipeline.io.pfm import write_pfm

RADIUS = 1.0


def rotation(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return cv2.Rodrigues(axis * np.radians(deg))[0]


S_TRUE, R_TRUE, T_TRUE = 2.5, rotation([1, 2, 3], 40), np.array([3.0, -1.0, 7.0])


def ring_cameras(n=12, W=64, H=48, dist=4.0, ext=".png"):
    f = 1.2 * W
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    cams = {}
    for i in range(n):
        a = 2 * np.pi * i / n
        R, t = look_at([dist * np.cos(a), dist * np.sin(a), 0.3 * np.sin(3 * a)], [0, 0, 0])
        cams[f"v{i:02d}{ext}"] = Camera(K, R, t, W, H, name=f"v{i:02d}{ext}")
    return cams


def to_other_frame(cam: Camera, s, Ra, ta, name=None) -> Camera:
    """The camera in the frame X_est with X_gt = s Ra X_est + ta (depths divided by s)."""
    return Camera(cam.K, cam.R @ Ra, (cam.R @ ta + cam.t) / s, cam.width, cam.height,
                  name=name or cam.name)


def sphere_depth(cam: Camera, uv: np.ndarray) -> np.ndarray:
    """Depth along the optical axis of the unit sphere at pixels uv (..., 2); 0 where missed."""
    rays = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], -1) @ np.linalg.inv(cam.K).T @ cam.R
    C = cam.center
    a, b, c = np.sum(rays * rays, -1), rays @ C, C @ C - RADIUS ** 2
    disc = b * b - a * c
    return np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)


def make_workspace(root: Path, cams: list[Camera], depth_fn=lambda i, d: d, conf_fn=None):
    """A workspace of ``cams`` with analytic sphere depth maps at 1/4 resolution."""
    for sub in ("images", "cams", "depth"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    names = []
    for i, cam in enumerate(cams):
        names.append(cam.name)
        write_image(root / "images" / cam.name, np.full((cam.height, cam.width, 3), 128, np.uint8))
        mvsnet.write_cam(root / "cams" / mvsnet.cam_filename(i), cam.extrinsic, cam.K, 2.0, 6.0)
        dcam = cam.scaled(0.25)
        d = sphere_depth(dcam, dcam.pixel_grid()).astype(np.float32)
        p = ws.depth_paths(root, i)
        write_pfm(p["depth"], depth_fn(i, d).astype(np.float32))
        conf = np.ones_like(d) if conf_fn is None else conf_fn(i, d)
        write_pfm(p["conf"], conf.astype(np.float32))
        mvsnet.write_cam(p["cam"], dcam.extrinsic, dcam.K, 2.0, 6.0)
    (root / "image_names.txt").write_text("".join(n + "\n" for n in names))
    mvsnet.write_pair(root / "pair.txt", [[((i + 1) % len(cams), 1.0)] for i in range(len(cams))])


def sphere_reference(cams: list[Camera], scale: float = 1.0) -> SparseReference:
    """A reference whose observations sit on depth-map pixel centres (exact depths).

    ``scale``: the reference images are ``scale`` times the size of the workspace's.
    """
    obs, sizes = {}, {}
    for cam in cams:
        dcam = cam.scaled(0.25)
        uv_d = dcam.pixel_grid().reshape(-1, 2)
        uv_full = uv_d * 4 * scale
        d = sphere_depth(dcam, uv_d)
        hit = d > 0
        o = np.zeros((hit.sum(), 4))
        o[:, :2] = uv_full[hit]
        o[:, 2] = d[hit]
        obs[cam.name] = o
        sizes[cam.name] = (int(cam.width * scale), int(cam.height * scale))
    return SparseReference([c.name for c in cams], sizes, np.zeros((0, 3)), obs)


def depth_cams(n=6):
    return list(ring_cameras(n, W=160, H=120).values())
