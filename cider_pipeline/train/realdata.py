"""Self-supervised batches from a workspace of real photos, and the loss and score on them.

What ``cider adapt`` fine-tunes on, and what ``cider train`` mixes in (``--self-supervised``)
and validates on (``--real-val``): crops of a workspace's views with their sources and SfM
keypoints (:class:`AdaptData`), the self-supervised loss of :mod:`cider_pipeline.model.selfsup`
on them, and the photometric and keypoint scores of held-out views (:func:`validate`).
"""
from __future__ import annotations

import logging
import math
from pathlib import Path

import cv2
import numpy as np
import torch

from .. import workspace as ws
from ..geometry import fit_size
from ..io import mvsnet
from ..io.colmap import read_model
from ..io.images import read_image
from ..model.selfsup import SelfSupWeights, keypoint_rel_errors, photometric_loss, selfsup_loss
from ..utils import CiderError

logger = logging.getLogger("cider")

#: the settings of the data, the loss and the schedule (``cider adapt``'s default preset)
DEFAULTS = {"iterations": 300, "max_minutes": 10.0, "crop": (256, 192), "num_views": 4, "num_depths": 64,
            "max_size": 1600, "lr": 1e-4, "val_fraction": 0.2, "val_crops": 2, "val_every": 25,
            "patience": 4, "min_overlap": 20, "min_improvement": 0.0, "log_every": 10,
            "ssim_alpha": 0.85, "gradient": 0.5, "best_k": 2, "smoothness": 0.01, "sparse": 1.0,
            "calibration": 1.0, "ema": 0.0}


# --- data: views, sparse keypoints, crops -----------------------------------------------------

def load_keypoints(root: Path, views: list[ws.View]) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per view index: (uv (P, 2) pixel coordinates, z (P,) depths, point ids) of its SfM points.

    Read from ``OUT/sparse`` (the COLMAP model of the workspace's images); empty without one.
    Only points in front of the camera and inside the view's depth range are kept.
    """
    sparse = root / ws.SPARSE
    if not (sparse / "points3D.bin").exists() and not (sparse / "points3D.txt").exists():
        return {}
    try:
        model = read_model(sparse)
    except CiderError as e:
        logger.warning("adapt: the sparse model cannot be read (%s); no keypoint term", e)
        return {}
    index_of_name = {v.name: v for v in views}
    out = {}
    for name, vis, obs in zip(model.names, model.visibility, model.observations or []):
        v = index_of_name.get(name)
        if v is None or len(vis) == 0:
            continue
        X = model.points[vis]
        _, z = v.camera.project(X)
        uv = np.asarray(obs, dtype=np.float64)
        # the sparse model's cameras are at the image resolution of images/ (cams/ likewise)
        lo, hi = v.camera.depth_range or (0, np.inf)
        keep = (z > 0) & (z >= lo) & (z <= hi)
        out[v.index] = (uv[keep], z[keep], np.asarray(vis)[keep])
    return out


class AdaptData:
    """The workspace's views at the network's input scale, their usable sources and keypoints."""

    def __init__(self, root: Path, c: dict, num_depths_file: int = mvsnet.DEFAULT_NUM_DEPTHS):
        self.root = Path(root)
        self.c = c
        self.views = ws.load_views(self.root, num_depths_file)
        self.by_index = {v.index: v for v in self.views}
        self.keypoints = load_keypoints(self.root, self.views)
        self._cache: dict[int, tuple[np.ndarray, object]] = {}
        self.usable: dict[int, list[int]] = {}
        self.skipped: list[dict] = []
        for v in self.views:
            srcs = []
            for s, score in v.sources:
                if s not in self.by_index:
                    continue
                if self.keypoints and v.index in self.keypoints and s in self.keypoints:
                    shared = len(np.intersect1d(self.keypoints[v.index][2], self.keypoints[s][2]))
                    if shared < c["min_overlap"]:
                        continue
                elif score <= 0:
                    continue
                srcs.append(s)
                if len(srcs) == c["num_views"] - 1:
                    break
            if srcs:
                self.usable[v.index] = srcs
            else:
                self.skipped.append({"view": v.index, "name": v.name,
                                     "reason": "no source view overlaps it enough"})

    def image(self, i: int):
        """(image resized to fit max_size, its camera) of view i, cached."""
        if i not in self._cache:
            v = self.by_index[i]
            img = read_image(v.image_path)
            H0, W0 = img.shape[:2]
            w, h = fit_size(W0, H0, self.c["max_size"])
            cam = v.camera if (v.camera.width, v.camera.height) == (W0, H0) else v.camera.resized_to(W0, H0)
            if (w, h) != (W0, H0):
                img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
                cam = cam.resized_to(w, h)
            if len(self._cache) > 256:
                self._cache.pop(next(iter(self._cache)))
            self._cache[i] = (img, cam)
        return self._cache[i]

    def crop_size(self, ref: int) -> tuple[int, int]:
        img, _ = self.image(ref)
        H, W = img.shape[:2]
        cw, ch = self.c["crop"]
        return max(4, min(cw, W) // 4 * 4), max(4, min(ch, H) // 4 * 4)

    def sample(self, ref: int, rng: np.random.Generator) -> dict:
        """A training sample: a random crop of view ``ref`` and matching crops of its sources."""
        img, cam = self.image(ref)
        cw, ch = self.crop_size(ref)
        H, W = img.shape[:2]
        x0 = int(rng.integers(0, W - cw + 1))
        y0 = int(rng.integers(0, H - ch + 1))
        return self._make(ref, x0, y0, cw, ch)

    def _make(self, ref: int, x0: int, y0: int, cw: int, ch: int) -> dict:
        img, cam = self.image(ref)
        dmin, dmax = self.by_index[ref].camera.depth_range
        kp = self.keypoints.get(ref)
        z0 = float(np.median(kp[1])) if kp is not None and len(kp[1]) else math.sqrt(dmin * dmax)
        centre = cam.backproject(np.array([x0 + cw / 2, y0 + ch / 2]), np.array(z0))
        imgs, Ks, Rs, ts = [], [], [], []
        for i in [ref] + self.usable[ref]:
            im, c = self.image(i)
            Hi, Wi = im.shape[:2]
            if i == ref:
                sx, sy = x0, y0
            else:
                uv, _ = c.project(centre)
                sx = int(round(np.clip(uv[0] - cw / 2, 0, max(Wi - cw, 0)))) if np.all(np.isfinite(uv)) else 0
                sy = int(round(np.clip(uv[1] - ch / 2, 0, max(Hi - ch, 0)))) if np.all(np.isfinite(uv)) else 0
            canvas = np.zeros((ch, cw, 3), np.uint8)
            part = im[sy:sy + ch, sx:sx + cw]
            canvas[:part.shape[0], :part.shape[1]] = part
            cc = c.cropped(sx, sy, cw, ch)
            imgs.append(torch.from_numpy(canvas).permute(2, 0, 1).float() / 255.0)
            Ks.append(torch.from_numpy(cc.K).float())
            Rs.append(torch.from_numpy(cc.R).float())
            ts.append(torch.from_numpy(cc.t).float())
        uv_t = z_t = None
        if kp is not None and len(kp[1]):
            v = self.by_index[ref]
            s = cam.width / v.camera.width  # keypoints are at the view's file resolution
            uv = kp[0] * s - np.array([x0, y0])
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < cw) & (uv[:, 1] >= 0) & (uv[:, 1] < ch)
            uv_t = torch.from_numpy(uv[inside]).float()
            z_t = torch.from_numpy(kp[1][inside]).float()
        return {"images": torch.stack(imgs)[None], "K": torch.stack(Ks)[None], "R": torch.stack(Rs)[None],
                "t": torch.stack(ts)[None], "depth_min": torch.tensor([dmin], dtype=torch.float32),
                "depth_max": torch.tensor([dmax], dtype=torch.float32), "uv": [uv_t], "z": [z_t]}

    def validation_samples(self, val_views: list[int], crops: int, seed: int) -> list[dict]:
        """Fixed crops of the validation views: a grid of ``crops`` positions per view."""
        out = []
        rng = np.random.default_rng([seed, 7])
        for i in val_views:
            for _ in range(crops):
                out.append(self.sample(i, rng))
        return out


def split_views(usable: list[int], fraction: float) -> tuple[list[int], list[int]]:
    """(train, val): every k-th usable view is a validation view (at least one, if >= 2 views)."""
    usable = sorted(usable)
    if len(usable) < 2 or fraction <= 0:
        return usable, list(usable)
    n_val = max(1, int(round(fraction * len(usable))))
    step = len(usable) / n_val
    val = sorted({usable[min(len(usable) - 1, int(step * k + step / 2))] for k in range(n_val)})
    train = [i for i in usable if i not in val]
    return train, val


# --- the loop ---------------------------------------------------------------------------------

def batchnorm_modules(model) -> list:
    """The model's batch-norm layers."""
    return [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]


def freeze_batchnorm(model) -> None:
    for m in batchnorm_modules(model):
        m.eval()


def loss_weights(c: dict):
    return SelfSupWeights(ssim_alpha=c["ssim_alpha"], gradient=c["gradient"], best_k=c["best_k"],
                          smoothness=c["smoothness"], sparse=c["sparse"])


def forward_crop(model, b: dict, D: int, dev, all_heads: bool):
    return model(b["images"].to(dev), b["K"].to(dev), b["R"].to(dev), b["t"].to(dev),
                 b["depth_min"].to(dev), b["depth_max"].to(dev), D, all_heads=all_heads)


def self_supervised_loss(model, b: dict, c: dict, num_depths: int, dev, w=None):
    """Forward a sample of :meth:`AdaptData.sample` (all heads) and its self-supervised loss.

    Returns ``(out, loss, terms)``; ``w`` defaults to the weights of settings ``c``.
    Used by ``cider adapt`` and by the self-supervised batches of ``cider train``.
    """
    out = forward_crop(model, b, num_depths, dev, all_heads=True)
    uv = [u.to(dev) if u is not None else None for u in b["uv"]]
    z = [x.to(dev) if x is not None else None for x in b["z"]]
    loss, terms = selfsup_loss(out["depths"], b["images"].to(dev), b["K"].to(dev), b["R"].to(dev),
                               b["t"].to(dev), w if w is not None else loss_weights(c), uv, z)
    return out, loss, terms


def validate(model, samples: list[dict], c: dict, dev) -> dict:
    """Over the validation crops (last head): the mean photometric loss, the mean relative depth
    error at the SfM keypoints (``keypoint_rel_error``) and their share within 1 %
    (``keypoint_within_1``, over all keypoints; ``keypoints`` their number)."""
    w = loss_weights(c)
    modes = [m.training for m in model.modules()]  # restored after (adapt freezes BN, train does not)
    model.eval()
    photo, sparse, n_sp = 0.0, 0.0, 0
    within, n_kp = 0, 0
    with torch.no_grad():
        for b in samples:
            out = forward_crop(model, b, c["num_depths"], dev, all_heads=False)
            photo += float(photometric_loss(b["images"].to(dev), b["K"].to(dev), b["R"].to(dev),
                                            b["t"].to(dev), out["depth"], w))
            if b["uv"][0] is not None and len(b["uv"][0]):
                e = keypoint_rel_errors(out["depth"], [b["uv"][0].to(dev)], [b["z"][0].to(dev)])
                sparse += float(e.mean())
                n_sp += 1
                within += int((e < 0.01).sum())
                n_kp += int(e.numel())
    for m, mode in zip(model.modules(), modes):
        m.training = mode
    return {"photometric": photo / max(len(samples), 1), "keypoint_rel_error": sparse / n_sp if n_sp else None,
            "keypoint_within_1": within / n_kp if n_kp else None, "keypoints": n_kp}
