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
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from . import workspace as ws
from .device import pick_device
from .io import mvsnet
from .model.checkpoint import save_checkpoint
from .model.ema import update_ema
from .model.engine.optimize import for_inference
from .stage import Stage, resolve_preset, running
from .train.realdata import (DEFAULTS, AdaptData, forward_crop, freeze_batchnorm, loss_weights,
                             self_supervised_loss, split_views, validate)
from .utils import CiderError, atomic_path, file_fingerprint, settings_hash
from .weights import load_network

logger = logging.getLogger("cider")

confs = {
    "fast": {"iterations": 100, "max_minutes": 4.0, "crop": (192, 160), "num_views": 3, "num_depths": 48,
             "max_size": 1600, "lr": 1e-4, "val_fraction": 0.2, "val_crops": 2, "val_every": 20,
             "patience": 3, "min_overlap": 20, "min_improvement": 0.0, "log_every": 10,
             "ssim_alpha": 0.85, "gradient": 0.5, "best_k": 1, "smoothness": 0.01, "sparse": 1.0,
             "calibration": 1.0, "ema": 0.0},
    "default": dict(DEFAULTS),
}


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
    c = resolve_preset("adapt", confs, conf, {
        "iterations": iterations, "max_minutes": max_minutes, "lr": lr, "num_depths": num_depths, "crop": crop,
        "sparse": sparse_weight, "smoothness": smoothness_weight, "calibration": calibration_weight, "ema": ema})
    c["crop"] = list(c["crop"])
    if c["iterations"] < 0 or c["num_depths"] < 2 or c["lr"] <= 0 or not 0 <= c["ema"] < 1:
        raise CiderError("adapt: --iterations must be >= 0, --num-depths >= 2, --lr > 0 and --ema in [0, 1)")
    root = Path(workspace_dir)
    with running(root, create=False):
        return fine_tune(root, c, checkpoint=checkpoint, seed=seed, device=device, overwrite=overwrite,
                         progress=progress)


def fine_tune(root: Path, c: dict, *, checkpoint, seed: int, device: str, overwrite: bool, progress: bool) -> dict:
    """The adaptation itself (settings ``c`` resolved, the workspace lock held): see :func:`main`."""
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
    adir = root / ws.ADAPT
    out_path = ws.adapted_weights_path(root)
    state_path = adir / "state.pt"
    stage = Stage(root, "adapt", settings, overwrite=overwrite)
    record = stage.up_to_date(key=key, done=True,
                              check=lambda r: (r.get("result", {}).get("kept_original") or out_path.exists())
                              and not stage.damaged(r.get("outputs")))
    if record:
        return {**record["result"], "skipped": True}

    model = model.to(dev)
    teacher = None
    if c["calibration"]:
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
    w = loss_weights(c)
    model.train()
    freeze_batchnorm(model)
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
                conf0 = forward_crop(teacher, b, c["num_depths"], dev, all_heads=False)["confidence"]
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
    stage.write_record(key=key, settings=settings, done=True, result=result,
                       outputs=stage.fingerprints([out_path]) if improved else {})
    if state_path.exists():
        state_path.unlink()
    return result
