"""The adapt stage: self-supervised fine-tuning of the network on a workspace's own photos.

``cider adapt OUT`` starts from the packaged (or a given) checkpoint and fine-tunes it on the
workspace's views with no ground truth: photometric consistency between each reference crop
and its sources warped through the predicted depth (SSIM + L1 on intensities and gradients,
best-k over sources), edge-aware smoothness and, where the workspace has SfM points, the
relative depth error at the reference view's keypoints.  All heads are supervised with the
training weights 0.5 / 0.5 / 0.7 (:mod:`cider_pipeline.model.selfsup`).

Guard rails:

* views whose sources share fewer than ``min_overlap`` sparse points with them are skipped
  (the source, or the view when no source is left);
* a validation split of the views (``val_fraction``, fixed crops) is scored by the
  photometric loss of the last head before training and every ``val_every`` iterations;
  training stops early after ``patience`` validations without improvement;
* the weights with the best validation score among those whose relative depth error at the
  held-out views' SfM keypoints (where there are any) is not higher than the start's are
  written, and only when that score beats the starting weights'; otherwise no adapted
  weights are written and depth keeps the start.  (On synthetic scenes with weak textures we saw the
  photometric loss fall below that of the true depth while depth drifted by 2-3 %: the
  photometric score alone is not a safe guard.)

Files (beside the workspace's other outputs)::

    OUT/adapt/cider.pt       the adapted weights (a cider checkpoint); `cider depth` uses them
                             by default (``--no-adapted`` or ``--checkpoint`` overrides)
    OUT/adapt/state.pt       model, optimizer, iteration, best weights (resume); removed when done
    OUT/adapt/log.jsonl      one JSON line per logged iteration and per validation
    OUT/records/adapt.json   settings, inputs' key, and the result (adapted or kept)

Confidence calibration: the photometric loss sharpens the probability volume everywhere, also
where it carries no signal (black background, textureless table), and fusion keeps pixels by
confidence; unchecked, adaptation raised the share of pixels with confidence >= 0.8 on the
temple from 29 % to 65 % and the share of near-black fused points from 8 % to 21 %.  The
``calibration`` term, ``mean |conf - conf_start|`` against the starting network's confidence
on the same crop (a frozen copy), keeps the confidence where it was unless depth evidence
moves it.

Batch-norm statistics stay frozen (batch size 1 on one scene would corrupt them); the
BN affine weights and every convolution are trained.
"""
from __future__ import annotations

import copy
import json
import logging
import math
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from . import workspace as ws
from .io import mvsnet
from .io.images import read_image
from .model.ema import update_ema
from .utils import CiderError, file_fingerprint, settings_hash

logger = logging.getLogger("cider")

ADAPT_DIR = "adapt"
ADAPTED_WEIGHTS = "adapt/cider.pt"

confs = {
    "fast": {"iterations": 100, "max_minutes": 4.0, "crop": (192, 160), "num_views": 3, "num_depths": 48,
             "max_size": 1600, "lr": 1e-4, "val_fraction": 0.2, "val_crops": 2, "val_every": 20,
             "patience": 3, "min_overlap": 20, "min_improvement": 0.0, "log_every": 10,
             "ssim_alpha": 0.85, "gradient": 0.5, "best_k": 1, "smoothness": 0.01, "sparse": 1.0,
             "calibration": 1.0, "ema": 0.0},
    "default": {"iterations": 300, "max_minutes": 10.0, "crop": (256, 192), "num_views": 4, "num_depths": 64,
                "max_size": 1600, "lr": 1e-4, "val_fraction": 0.2, "val_crops": 2, "val_every": 25,
                "patience": 4, "min_overlap": 20, "min_improvement": 0.0, "log_every": 10,
                "ssim_alpha": 0.85, "gradient": 0.5, "best_k": 2, "smoothness": 0.01, "sparse": 1.0,
                "calibration": 1.0, "ema": 0.0},
}


def adapted_weights_path(root) -> Path:
    return Path(root) / ADAPTED_WEIGHTS


# --- data: views, sparse keypoints, crops -----------------------------------------------------

def load_keypoints(root: Path, views: list[ws.View]) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per view index: (uv (P, 2) pixel coordinates, z (P,) depths, point ids) of its SfM points.

    Read from ``OUT/sparse`` (the COLMAP model of the workspace's images); empty without one.
    Only points in front of the camera and inside the view's depth range are kept.
    """
    sparse = root / ws.SPARSE
    if not (sparse / "points3D.bin").exists() and not (sparse / "points3D.txt").exists():
        return {}
    from .io.colmap import read_model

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
            from .depth import fit_size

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


def _freeze_bn(model) -> None:
    for m in batchnorm_modules(model):
        m.eval()


def _weights(c: dict):
    from .model.selfsup import SelfSupWeights

    return SelfSupWeights(ssim_alpha=c["ssim_alpha"], gradient=c["gradient"], best_k=c["best_k"],
                          smoothness=c["smoothness"], sparse=c["sparse"])


def _forward(model, b: dict, D: int, dev, all_heads: bool):
    return model(b["images"].to(dev), b["K"].to(dev), b["R"].to(dev), b["t"].to(dev),
                 b["depth_min"].to(dev), b["depth_max"].to(dev), D, all_heads=all_heads)


def self_supervised_loss(model, b: dict, c: dict, num_depths: int, dev, w=None):
    """Forward a sample of :meth:`AdaptData.sample` (all heads) and its self-supervised loss.

    Returns ``(out, loss, terms)``; ``w`` defaults to the weights of settings ``c``.
    Used by ``cider adapt`` and by the self-supervised batches of ``cider train``.
    """
    from .model.selfsup import selfsup_loss

    out = _forward(model, b, num_depths, dev, all_heads=True)
    uv = [u.to(dev) if u is not None else None for u in b["uv"]]
    z = [x.to(dev) if x is not None else None for x in b["z"]]
    loss, terms = selfsup_loss(out["depths"], b["images"].to(dev), b["K"].to(dev), b["R"].to(dev),
                               b["t"].to(dev), w if w is not None else _weights(c), uv, z)
    return out, loss, terms


def validate(model, samples: list[dict], c: dict, dev) -> dict:
    """Over the validation crops (last head): the mean photometric loss, the mean relative depth
    error at the SfM keypoints (``keypoint_rel_error``) and their share within 1 %
    (``keypoint_within_1``, over all keypoints; ``keypoints`` their number)."""
    from .model.selfsup import keypoint_rel_errors, photometric_loss

    w = _weights(c)
    modes = [m.training for m in model.modules()]  # restored after (adapt freezes BN, train does not)
    model.eval()
    photo, sparse, n_sp = 0.0, 0.0, 0
    within, n_kp = 0, 0
    with torch.no_grad():
        for b in samples:
            out = _forward(model, b, c["num_depths"], dev, all_heads=False)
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


def inputs_key(root: Path, data: AdaptData, settings: dict) -> str:
    parts = dict(settings)
    for v in data.views:
        parts[f"img{v.index}"] = file_fingerprint(v.image_path)
        parts[f"cam{v.index}"] = file_fingerprint(root / ws.CAMS / mvsnet.cam_filename(v.index))
    pts = root / ws.SPARSE / "points3D.bin"
    parts["sparse"] = file_fingerprint(pts) if pts.exists() else None
    return settings_hash(parts)


def main(workspace_dir, conf: str = "default", *, checkpoint=None, iterations: int | None = None,
         max_minutes: float | None = None, lr: float | None = None, num_depths: int | None = None,
         crop: tuple[int, int] | None = None, sparse_weight: float | None = None,
         smoothness_weight: float | None = None, calibration_weight: float | None = None,
         ema: float | None = None, seed: int = 0, device: str = "auto",
         overwrite: bool = False, progress: bool = True) -> dict:
    """Fine-tune the network on the workspace's photos; returns a summary dict.

    Writes ``OUT/adapt/cider.pt`` only when the adapted weights score better than the
    starting ones on the validation views.
    """
    from tqdm import tqdm

    from .depth import load_network, pick_device
    from .model.checkpoint import save_checkpoint
    from .utils import atomic_path

    if conf not in confs:
        raise CiderError(f"unknown adapt preset {conf!r} (choose from {', '.join(confs)})")
    c = dict(confs[conf])
    for k, v in (("iterations", iterations), ("max_minutes", max_minutes), ("lr", lr),
                 ("num_depths", num_depths), ("crop", crop), ("sparse", sparse_weight),
                 ("smoothness", smoothness_weight), ("calibration", calibration_weight), ("ema", ema)):
        if v is not None:
            c[k] = v
    c["crop"] = list(c["crop"])
    if c["iterations"] < 0 or c["num_depths"] < 2 or c["lr"] <= 0 or not 0 <= c["ema"] < 1:
        raise CiderError("adapt: --iterations must be >= 0, --num-depths >= 2, --lr > 0 and --ema in [0, 1)")
    root = Path(workspace_dir)
    data = AdaptData(root, c)
    if len(data.usable) < 2:
        raise CiderError(f"{root}: adapt needs at least 2 views with overlapping source views "
                         f"({len(data.usable)} found); run 'cider sfm' on more photos")
    dev = pick_device(device)
    model, meta = load_network(checkpoint)
    if meta.get("random"):
        raise CiderError("adapt needs trained starting weights (no checkpoint is packaged; pass --checkpoint)")
    train_views, val_views = split_views(list(data.usable), c["val_fraction"])
    settings = ws.record_settings({**c, "seed": seed, "start": meta["fingerprint"], "train_views": train_views,
                                   "val_views": val_views}, {"ema": 0.0})
    key = inputs_key(root, data, settings)
    adir = root / ADAPT_DIR
    out_path = adapted_weights_path(root)
    state_path = adir / "state.pt"
    record = ws.read_record(root, "adapt") or {}
    if not overwrite and record.get("key") == key and record.get("done") \
            and (record.get("result", {}).get("kept_original") or out_path.exists()):
        return {**record["result"], "skipped": True}

    model = model.to(dev)
    teacher = None
    if c["calibration"]:
        from .model.engine.optimize import for_inference

        teacher = for_inference(copy.deepcopy(model).eval())
    opt = torch.optim.Adam(model.parameters(), lr=c["lr"])
    # ema > 0: validate (and write) an exponential moving average of the weights, not the
    # weights of the last step; `shadow` is the network that holds the average
    shadow = copy.deepcopy(model) if c["ema"] else None
    val_samples = data.validation_samples(val_views, c["val_crops"], seed)
    it, bad, best_state = 0, 0, None
    initial = best = None
    best_seen = float("inf")      # the lowest photometric loss seen (early stopping)
    rejected = False              # a lower loss was seen but its keypoint error was higher
    if state_path.exists() and not overwrite:
        try:
            st = torch.load(state_path, map_location="cpu", weights_only=True)
        except Exception:  # a torn or foreign file: start again
            st = {}
        if st.get("key") == key:
            model.load_state_dict(st["model"])
            opt.load_state_dict(st["optimizer"])
            it, bad = int(st["iteration"]), int(st["bad"])
            initial, best = st["initial_val"], st["best_val"]
            best_seen, rejected = float(st["best_seen"]), bool(st["rejected"])
            best_state = st["best_model"]
            if shadow is not None:
                shadow.load_state_dict(st["ema_model"])
            logger.info("adapt: resuming at iteration %d", it)
    if initial is None:
        initial = validate(model, val_samples, c, dev)
        best = initial
        best_seen = initial["photometric"]
        best_state = copy.deepcopy(model.state_dict())
    kb = initial.get("keypoint_rel_error")

    def admissible(v):  # not worse than the start at the held-out SfM keypoints
        return kb is None or v.get("keypoint_rel_error") is None or v["keypoint_rel_error"] <= kb

    judged = model if shadow is None else shadow  # the weights that are validated and written

    def consider(v):
        nonlocal best, best_state, rejected
        if v["photometric"] < best["photometric"]:
            if admissible(v):
                best, best_state = v, copy.deepcopy(judged.state_dict())
            else:
                rejected = True
    adir.mkdir(parents=True, exist_ok=True)
    log = open(adir / "log.jsonl", "a")
    log.write(json.dumps({"iter": it, "val": best if it else initial, "start": it == 0}) + "\n")
    w = _weights(c)
    model.train()
    _freeze_bn(model)
    t0 = time.time()
    stopped = "iterations"
    bar = tqdm(total=c["iterations"], initial=it, desc="adapt", unit="it", disable=not progress)

    def save_state():
        with atomic_path(state_path) as tmp:
            torch.save({"key": key, "model": model.state_dict(), "optimizer": opt.state_dict(),
                        "iteration": it, "bad": bad, "initial_val": initial, "best_val": best,
                        "best_seen": best_seen, "rejected": rejected, "best_model": best_state,
                        **({"ema_model": shadow.state_dict()} if shadow is not None else {})}, tmp)

    loss_avg = None
    while it < c["iterations"]:
        rng = np.random.default_rng([seed, it])
        ref = train_views[int(rng.integers(len(train_views)))]
        b = data.sample(ref, rng)
        out, loss, terms = self_supervised_loss(model, b, c, c["num_depths"], dev, w)
        if teacher is not None:
            with torch.inference_mode():
                conf0 = _forward(teacher, b, c["num_depths"], dev, all_heads=False)["confidence"]
            calib = (out["confidence"] - conf0.clone()).abs().mean()
            loss = loss + c["calibration"] * calib
            terms["calibration"] = float(calib.detach())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if shadow is not None:
            update_ema(shadow, model, c["ema"])  # parameters only: batch norm is frozen
        it += 1
        bar.update(1)
        lv = float(loss.detach())
        loss_avg = lv if loss_avg is None else 0.9 * loss_avg + 0.1 * lv
        bar.set_postfix(loss=f"{loss_avg:.4f}", val=f"{best['photometric']:.4f}")
        if it % c["log_every"] == 0:
            log.write(json.dumps({"iter": it, "loss": lv, "loss_ema": loss_avg, **terms,
                                  "elapsed_s": time.time() - t0}) + "\n")
            log.flush()
        if it % c["val_every"] == 0 or it == c["iterations"]:
            v = validate(judged, val_samples, c, dev)
            log.write(json.dumps({"iter": it, "val": v}) + "\n")
            log.flush()
            consider(v)
            if v["photometric"] < best_seen:
                best_seen, bad = v["photometric"], 0
            else:
                bad += 1
            save_state()
            if bad >= c["patience"]:
                stopped = "early stop (validation stopped improving)"
                break
        if c["max_minutes"] is not None and time.time() - t0 > 60 * c["max_minutes"]:
            stopped = "time limit"
            consider(validate(judged, val_samples, c, dev))
            break
    bar.close()
    log.close()
    improved = best["photometric"] < initial["photometric"] * (1 - c["min_improvement"])
    if rejected:
        # photometric consistency can improve while depth gets worse (weak texture lets
        # depth drift); the held-out views' SfM keypoints are an independent check
        stopped += ("; lower-loss weights whose held-out keypoint error rose were passed over"
                    if improved else "; the held-out keypoint error rose")
    result = {"iterations": it, "stopped": stopped, "val_before": initial, "val_after": best,
              "kept_original": not improved, "seconds": time.time() - t0,
              "train_views": len(train_views), "val_views": len(val_views),
              "skipped_views": data.skipped, "output": str(out_path) if improved else None,
              "start": meta.get("checkpoint") or "packaged", "device": str(dev)}
    if improved:
        model.load_state_dict(best_state)
        config = model.config
        save_checkpoint(out_path, model, config,
                        {"adapted_from": meta["fingerprint"], "iterations": it,
                         "val_before": initial["photometric"], "val_after": best["photometric"],
                         "workspace": str(root)})
    elif out_path.exists():  # earlier adapted weights of other settings: keep them aside, unused
        out_path.replace(out_path.with_name("cider.previous.pt"))
    ws.write_record(root, "adapt", {"key": key, "settings": settings, "done": True, "result": result})
    if state_path.exists():
        state_path.unlink()
    return result
