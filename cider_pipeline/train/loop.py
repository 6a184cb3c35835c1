"""`cider train`: the paper's training recipe, scaled to the machine.

Default (preset ``paper``): N = 3 views, inverse-depth sampling, three heads weighted
0.5 / 0.5 / 0.7, mean absolute depth error, RMSprop at lr 1e-3 decayed by 0.9 every 10k
iterations.  Preset ``cpu`` keeps the recipe and shrinks the scale knobs (crop, D, batch) to
what 2 CPU cores train in an hour, drawing D per iteration from ``depth_choices`` so the
network does not learn one plane density only.

One deviation, on by default (``normalize_loss``): each sample's absolute depth errors are
divided by its depth range (dmax - dmin).  The paper trains on DTU, whose scenes share one
scale (millimetres); synthetic scenes span two orders of magnitude of scale, and unnormalised
errors would let the largest scenes dominate the gradient.  On single-scale data the two
differ by a constant factor only.

The run folder holds::

    RUN/data/            the synthetic scene cache (``--data synthetic``), resumable
    RUN/data/pseudo/     the pseudo-labelled scenes of ``--pseudo-labels`` workspaces (:mod:`.pseudolabels`)
    RUN/last.pt          model, optimizer, scheduler, iteration and RNG states (resume)
    RUN/best.pt          the best checkpoint on the validation scenes (cider checkpoint format)
    RUN/log.jsonl        one JSON line per logged iteration and per validation
"""
from __future__ import annotations

import copy
import dataclasses
import json
import logging
import random
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .. import workspace as ws
from ..device import pick_device
from ..model import CIDER, PRESETS, ModelConfig, cider_loss, confidence_loss, confidence_targets, depth_to_ordinal
from ..model.checkpoint import load_checkpoint, save_checkpoint
from ..model.ema import update_ema
from ..utils import CiderError, atomic_path
from . import pseudolabels
from .dataset import MVSDataset
from .realdata import DEFAULTS as REAL_DATA_DEFAULTS
from .realdata import AdaptData, batchnorm_modules, self_supervised_loss, validate
from .synthetic import SceneConfig, generate_dataset

logger = logging.getLogger("cider")

REAL_VAL_NUM_DEPTHS = 96  # --real-val's D: half of `cider depth`'s 192, for a validation in half the time

confs = {
    "paper": {"num_views": 3, "num_depths": 192, "crop": (640, 512), "batch_size": 1,
              "optimizer": "rmsprop", "lr": 1e-3, "lr_decay": 0.9, "lr_decay_every": 10000,
              "iterations": 100000, "image_size": (640, 512), "num_scenes": 2000,
              "views_per_scene": 5, "val_scenes": 16, "val_every": 2000, "save_every": 500,
              "log_every": 50, "normalize_loss": True, "depth_choices": None,
              "conf_weight": 0.0, "depth_visible_only": False},
    "cpu": {"num_views": 3, "num_depths": 48, "crop": (160, 128), "batch_size": 2,
            "optimizer": "rmsprop", "lr": 1e-3, "lr_decay": 0.9, "lr_decay_every": 10000,
            "iterations": 8000, "image_size": (320, 256), "num_scenes": 500,
            "views_per_scene": 5, "val_scenes": 8, "val_every": 500, "save_every": 200,
            "log_every": 25, "normalize_loss": True, "depth_choices": [32, 48, 64, 96],
            "conf_weight": 0.0, "depth_visible_only": False},
    "tiny": {"num_views": 3, "num_depths": 16, "crop": (64, 64), "batch_size": 1,
             "optimizer": "adam", "lr": 1e-3, "lr_decay": 0.9, "lr_decay_every": 10000,
             "iterations": 30, "image_size": (96, 64), "num_scenes": 2,
             "views_per_scene": 3, "val_scenes": 1, "val_every": 1000000, "save_every": 10,
             "log_every": 5, "normalize_loss": True, "depth_choices": None,
             "conf_weight": 0.0, "depth_visible_only": False},
}
# v2: the cpu preset's scale with the confidence loss, the depth loss on visible pixels, Adam 1e-4 and a growing
# cache of mixed scenes (docs/TRAINING.md)
confs["v2"] = dict(confs["cpu"], optimizer="adam", lr=1e-4, iterations=200000, num_scenes=400, save_every=100,
                   conf_weight=0.1, depth_visible_only=True, grow_scenes=20000, scene_family="mixed")


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


CONFIDENT = 0.8      # fusion's confidence threshold (the paper's)
CONFIDENT_WRONG = 0.05  # a confident pixel this far off (relative) is confidently wrong


def confidence_metrics(pred: torch.Tensor, conf: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> dict:
    """Over the pixels with GT depth: the share with confidence >= :data:`CONFIDENT`
    (``confident``), and among those the share off by :data:`CONFIDENT_WRONG` or more
    (``confident_wrong``)."""
    m = mask.bool() & (gt > 0)
    conf_m = (conf >= CONFIDENT) & m
    n, nc = int(m.sum()), int(conf_m.sum())
    rel = (pred.double() - gt.double()).abs() / gt.double().clamp(min=1e-12)
    wrong = int(((rel >= CONFIDENT_WRONG) & conf_m).sum())
    return {"confident": nc / n if n else float("nan"),
            "confident_wrong": wrong / nc if nc else float("nan")}


def depth_metrics(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> dict:
    """Mean absolute error, median relative error, shares within 0.5/1/2 % (valid pixels)."""
    m = mask.bool() & (gt > 0)
    if m.sum() == 0:
        return {"abs": float("nan"), "rel_median": float("nan"), "within_0.5": float("nan"),
                "within_1": float("nan"), "within_2": float("nan"), "pixels": 0}
    p, g = pred[m].double(), gt[m].double()
    rel = (p - g).abs() / g
    return {"abs": float((p - g).abs().mean()), "rel_median": float(rel.median()),
            "within_0.5": float((rel < 0.005).double().mean()),
            "within_1": float((rel < 0.01).double().mean()),
            "within_2": float((rel < 0.02).double().mean()), "pixels": int(m.sum())}


def _make_optimizer(name: str, params, lr: float):
    if name == "rmsprop":
        return torch.optim.RMSprop(params, lr=lr)
    if name == "adam":
        return torch.optim.Adam(params, lr=lr)
    raise CiderError(f"unknown optimizer {name!r} (rmsprop or adam)")


def scene_config(c: dict) -> SceneConfig:
    """The synthetic scenes' settings of the run's settings ``c``."""
    w, h = c["image_size"]
    extra = {"family": c["scene_family"]} if c.get("scene_family") else {}
    return SceneConfig(num_views=c["views_per_scene"], width=w, height=h,
                       texture_dir=c.get("texture_dir"), **extra)


def _grow(train_dir: str, num_scenes: int, seed: int, scfg: SceneConfig) -> None:
    """Body of the process that grows the scene cache while the run trains (``grow_scenes``)."""
    import os

    os.nice(10)  # training comes first
    torch.set_num_threads(1)
    generate_dataset(Path(train_dir), num_scenes, seed, dataclasses.replace(scfg, num_threads=1),
                     progress=False)


def start_growing(train_dir: Path, c: dict, seed: int):
    """A background process that adds scenes ``num_scenes`` .. ``grow_scenes - 1`` (seeds
    ``[seed, i]`` as always) to ``train_dir``; None when the run does not grow its cache."""
    if not c.get("grow_scenes") or c["grow_scenes"] <= c["num_scenes"] or c["data"] != "synthetic":
        return None
    import multiprocessing

    proc = multiprocessing.get_context("spawn").Process(
        target=_grow, args=(str(train_dir), int(c["grow_scenes"]), seed, scene_config(c)), daemon=True)
    proc.start()
    return proc


def _prepare_data(run: Path, data: str, c: dict, seed: int, progress: bool):
    """Training and validation folders of MVSNet-format scenes."""
    if data == "synthetic":
        scfg = scene_config(c)
        train_dir = run / "data" / "train"
        val_dir = run / "data" / "val"
        generate_dataset(val_dir, c["val_scenes"], seed + 10_000_000, scfg, progress=progress)
        generate_dataset(train_dir, c["num_scenes"], seed, scfg, progress=progress)
        return train_dir, val_dir
    root = Path(data)
    if not root.is_dir():
        raise CiderError(f"{root}: training data folder does not exist (or use --data synthetic)")
    val = root.parent / (root.name + "_val")
    return root, (val if val.is_dir() else None)


def evaluate(model, loader, num_depths: int, device) -> dict:
    """Depth metrics of the last head over a validation loader (full images)."""
    model.eval()
    acc: dict = {}
    cnt: dict = {}
    n = 0
    with torch.no_grad():
        for b in loader:
            out = model(b["images"].to(device), b["K"].to(device), b["R"].to(device), b["t"].to(device),
                        b["depth_min"].to(device), b["depth_max"].to(device), num_depths)
            m = depth_metrics(out["depth"].cpu(), b["depth_gt"], b["mask"])
            if m["pixels"] == 0:
                continue
            m |= confidence_metrics(out["depth"].cpu(), out["confidence"].cpu(), b["depth_gt"], b["mask"])
            for k, v in m.items():
                if v == v:  # a sample without confident pixels has no confident_wrong share
                    acc[k] = acc.get(k, 0.0) + v
                    cnt[k] = cnt.get(k, 0) + 1
            n += 1
    model.train()
    return {k: v / cnt[k] for k, v in acc.items()} | {"samples": n}


def _save_state(path: Path, model, config, opt, sched, it: int, best: float, c: dict, shadow=None) -> None:
    state = {
        "format": "cider-train-state", "iteration": it, "best_val": best,
        "config": config.to_dict(), "settings": json.loads(json.dumps(c)),
        "model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
        "torch_rng": torch.get_rng_state(), "numpy_rng": json.dumps(np.random.get_state()[1].tolist()),
        "python_rng": json.dumps(random.getstate()[1]),
        **({"ema_model": shadow.state_dict()} if shadow is not None else {}),
    }
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def _self_supervised_loss(model, real: list, seed: int, it: int, num_depths: int, dev):
    """The self-supervised loss on a crop of a real workspace view (chosen from seed and iteration).

    Batch norm runs on its running statistics here and does not update them (as in ``cider
    adapt``): a real batch in training mode moved them away from the synthetic data's and cost the
    held-out temple 9 points (docs/TRAINING.md, run mix1).
    """

    rng = np.random.default_rng([seed, it, 1])
    data = real[int(rng.integers(len(real)))]
    views = sorted(data.usable)
    b = data.sample(views[int(rng.integers(len(views)))], rng)
    bns = batchnorm_modules(model)
    modes = [m.training for m in bns]
    for m in bns:
        m.eval()
    try:
        _, loss, terms = self_supervised_loss(model, b, data.c, num_depths, dev)
    finally:
        for m, mode in zip(bns, modes):
            m.training = mode
    return loss, terms


def main(run_dir, conf: str = "paper", *, data: str = "synthetic", iterations: int | None = None,
         num_depths: int | None = None, crop: tuple[int, int] | None = None,
         batch_size: int | None = None, optimizer: str | None = None, lr: float | None = None,
         num_scenes: int | None = None, variant: str = "cider", seed: int = 0,
         resume: bool = False, init_checkpoint=None, device: str = "auto", progress: bool = True,
         max_minutes: float | None = None, self_supervised=None, self_every: int = 4,
         self_weight: float = 0.1, self_sparse_weight: float = 1.0, real_val=None,
         ema: float = 0.0, conf_weight: float | None = None, grow_scenes: int | None = None,
         scene_family: str | None = None, texture_dir=None, pseudo_labels=None,
         pseudo_every: int = 2, pseudo_weight: float = 1.0, val_every: int | None = None) -> dict:
    """Train (or resume training) into ``run_dir``; returns a summary with the best validation.

    ``self_supervised``: workspaces (``cider sfm`` outputs, real photos with cameras, no GT
    depth) to mix in: every ``self_every``-th iteration adds ``self_weight`` times the
    self-supervised loss of ``cider adapt`` (:mod:`cider_pipeline.model.selfsup`) on a crop
    of one of their views to the supervised loss; ``self_sparse_weight`` weighs its SfM
    keypoint term (0: photometric and smoothness only).

    ``real_val``: workspaces of real photos held out from training (``cider sfm`` outputs, no GT)
    whose SfM keypoints choose ``best.pt`` instead of the synthetic validation: at every
    validation, the share of their keypoints (2 crops per view, D = :data:`REAL_VAL_NUM_DEPTHS`)
    whose predicted depth is within 1 % (:func:`cider_pipeline.adapt.validate`).  The synthetic
    validation was a poor guide to real photos (docs/TRAINING.md).

    ``ema`` (0 = off): validate, and write to ``best.pt``, an exponential moving average of the
    weights (and of batch norm's running statistics), ``a <- ema * a + (1 - ema) * w`` after each
    step, instead of the last step's weights; kept in ``last.pt`` for ``--resume``.

    ``conf_weight``: weight of the confidence loss (:func:`cider_pipeline.model.confidence_loss`:
    confidence low where no source sees the pixel, where the reference has no texture, where the
    depth is wrong, and on background; high elsewhere); 0 in the ``paper`` and ``cpu`` presets.
    ``grow_scenes``: with ``--data synthetic``, a background process keeps adding scenes to the
    cache up to this count while the run trains, and every epoch reads what is there, so a long
    run meets new scenes (which ones, by a given iteration, depends on the machine's speed).
    ``scene_family``, ``texture_dir``: :class:`SceneConfig`'s ``family`` and ``texture_dir``.

    ``pseudo_labels``: workspaces of real photos whose depth stage has run: each becomes a scene of
    pseudo-labels (:mod:`.pseudolabels`: their own depth where their views agree) in
    ``RUN/data/pseudo/``, and every ``pseudo_every``-th iteration adds ``pseudo_weight`` times the
    supervised loss (depth, and confidence with ``conf_weight``) of a batch of their crops, batch
    norm on its running statistics as for the self-supervised batches.
    """
    c = _settings(conf, {"iterations": iterations, "num_depths": num_depths, "crop": crop,
                         "batch_size": batch_size, "optimizer": optimizer, "lr": lr,
                         "num_scenes": num_scenes, "conf_weight": conf_weight,
                         "grow_scenes": grow_scenes, "scene_family": scene_family, "val_every": val_every,
                         "texture_dir": None if texture_dir is None else str(texture_dir)},
                  variant=variant, seed=seed, data=data, ema=ema, self_supervised=self_supervised,
                  self_every=self_every, self_weight=self_weight,
                  self_sparse_weight=self_sparse_weight, real_val=real_val, pseudo_labels=pseudo_labels,
                  pseudo_every=pseudo_every, pseudo_weight=pseudo_weight)
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    dev = pick_device(device)
    seed_everything(seed)
    train_set, val = _datasets(run, data, c, seed, progress)
    real = _self_supervised_data(self_supervised, c)
    pseudo = _pseudo_data(run, c, seed)
    val.real_samples = _real_validation_samples(real_val, c, seed)
    t = _build_training(c, variant, init_checkpoint, ema, dev)
    it, best = _resume_or_start(run, t, c, seed, resume)
    with open(run / "log.jsonl", "a") as log:
        t_start = time.time()
        it, best = _train(run, t, train_set, val, real, c, seed, it, best, log, t_start, dev,
                          progress, max_minutes, pseudo)
        best, final = _finish(run, t, val, c, it, best, log, dev)
    return {"iterations": it, "best_val_within_1": best, "final_val": final,
            "seconds": time.time() - t_start, "run": str(run)}


def _settings(conf: str, overrides: dict, *, variant: str, seed: int, data: str, ema: float,
              self_supervised, self_every: int, self_weight: float, self_sparse_weight: float,
              real_val, pseudo_labels=None, pseudo_every: int = 2, pseudo_weight: float = 1.0) -> dict:
    """The preset ``conf`` with the given overrides and the run's options (recorded in
    ``last.pt`` and ``best.pt``)."""
    if conf not in confs:
        raise CiderError(f"unknown training preset {conf!r} (choose from {', '.join(confs)})")
    c = dict(confs[conf])
    for k, v in overrides.items():
        if v is not None:
            c[k] = v
    c["variant"], c["seed"], c["data"] = variant, seed, data
    if int(c["val_every"]) < 1:
        raise CiderError(f"--val-every must be >= 1, got {c['val_every']}")
    if not 0 <= ema < 1:
        raise CiderError(f"--ema must be in [0, 1), got {ema}")
    if ema:
        c["ema"] = float(ema)
    if self_supervised:
        c["self_supervised"] = [str(p) for p in self_supervised]
        c["self_every"], c["self_weight"] = int(self_every), float(self_weight)
        c["self_sparse_weight"] = float(self_sparse_weight)
        if c["self_every"] < 1 or c["self_weight"] < 0:
            raise CiderError("--self-every must be >= 1 and --self-weight >= 0")
    if real_val:
        c["real_val"] = [str(p) for p in real_val]
    if pseudo_labels:
        c["pseudo_labels"] = [str(p) for p in pseudo_labels]
        c["pseudo_every"], c["pseudo_weight"] = int(pseudo_every), float(pseudo_weight)
        if c["pseudo_every"] < 1 or c["pseudo_weight"] < 0:
            raise CiderError("--pseudo-every must be >= 1 and --pseudo-weight >= 0")
        overlap = set(map(_same_path, c["pseudo_labels"])) & set(map(_same_path, c.get("real_val", [])))
        if overlap:
            raise CiderError(f"{sorted(overlap)[0]}: a workspace cannot be both trained on (--pseudo-labels) "
                             "and held out (--real-val)")
    return c


def _same_path(p) -> str:
    return str(Path(p).resolve())


def _pseudo_data(run: Path, c: dict, seed: int) -> MVSDataset | None:
    """The pseudo-labelled scenes of ``c["pseudo_labels"]`` (made or kept in ``RUN/data/pseudo/``),
    as random augmented crops; None without them."""
    if not c.get("pseudo_labels"):
        return None
    scenes = []
    for k, p in enumerate(c["pseudo_labels"]):
        out = run / "data" / "pseudo" / f"{k:02d}_{Path(p).resolve().name}"
        long_side = max(max(v.camera.width, v.camera.height) for v in ws.load_views(p))
        reduce = max(1, round(long_side / max(c["image_size"])))
        pseudolabels.build_scene(p, out, pseudolabels.PseudoSettings(reduce=reduce))
        scenes.append(out)
    ds = MVSDataset(scenes, num_views=c["num_views"], num_depths=c["num_depths"], crop=tuple(c["crop"]),
                    augment=True, seed=seed + 2, top_k=c.get("top_k"))
    if len(ds) == 0:
        raise CiderError(f"{c['pseudo_labels'][0]}: no pseudo-labelled views with sources")
    return ds


@dataclass
class _Validation:
    """What a validation runs on: the synthetic (or MVSNet) validation loader, and the held-out
    real workspaces' samples (``--real-val``) as (path, settings, samples)."""
    loader: torch.utils.data.DataLoader | None = None
    real_samples: list = field(default_factory=list)

    def __bool__(self) -> bool:
        return self.loader is not None or bool(self.real_samples)


def _datasets(run: Path, data: str, c: dict, seed: int, progress: bool):
    """The training set (random crops, augmented) and the validation (full images)."""
    train_dir, val_dir = _prepare_data(run, data, c, seed, progress)
    train_set = training_set(train_dir, c, seed)
    if len(train_set) == 0:
        raise CiderError(f"{train_dir}: no training samples")
    val = _Validation()
    if val_dir is not None:
        val_set = MVSDataset(val_dir, num_views=c["num_views"], num_depths=c["num_depths"],
                             crop=None, augment=False, seed=seed)
        val.loader = torch.utils.data.DataLoader(val_set, batch_size=1, shuffle=False)
    return train_set, val


def training_set(train_dir: Path, c: dict, seed: int) -> MVSDataset:
    """The scenes in ``train_dir`` now, as random augmented crops."""
    return MVSDataset(train_dir, num_views=c["num_views"], num_depths=c["num_depths"],
                      crop=tuple(c["crop"]), augment=True, seed=seed, top_k=c.get("top_k"))


def _self_supervised_data(self_supervised, c: dict) -> list:
    """The real workspaces whose crops give the self-supervised batches (none without the option)."""
    real = []
    if self_supervised:
        ac = dict(REAL_DATA_DEFAULTS, crop=list(c["crop"]), num_views=c["num_views"],
                  sparse=c["self_sparse_weight"])
        for p in self_supervised:
            d = AdaptData(Path(p), ac)
            if len(d.usable) == 0:
                raise CiderError(f"{p}: no view with overlapping sources for self-supervised batches")
            real.append(d)
    return real


def _real_validation_samples(real_val, c: dict, seed: int) -> list:
    """(path, settings, samples) of each ``--real-val`` workspace: 2 crops per usable view."""
    real_samples = []
    if real_val:
        rc = dict(REAL_DATA_DEFAULTS, num_views=c["num_views"], num_depths=REAL_VAL_NUM_DEPTHS)
        for p in real_val:
            d = AdaptData(Path(p), rc)
            if len(d.usable) == 0:
                raise CiderError(f"{p}: no view with overlapping sources for --real-val")
            real_samples.append((str(p), rc, d.validation_samples(sorted(d.usable), 2, seed)))
    return real_samples


@dataclass
class _Training:
    """The model, its optimizer and learning-rate schedule, and its moving average (``--ema``)."""
    config: ModelConfig
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.StepLR
    shadow: torch.nn.Module | None
    ema: float

    @property
    def judged(self) -> torch.nn.Module:
        """The weights that are validated and written: the moving average with ``ema``, else the model."""
        return self.model if self.shadow is None else self.shadow


def _build_training(c: dict, variant: str, init_checkpoint, ema: float, dev) -> _Training:
    """A fresh model (or one started from ``init_checkpoint``), its optimizer, schedule and average."""
    config = PRESETS[variant]
    model = CIDER(config)
    if init_checkpoint is not None:
        init, _ = load_checkpoint(init_checkpoint)
        model.load_state_dict(init.state_dict())
    model = model.to(dev)
    opt = _make_optimizer(c["optimizer"], model.parameters(), c["lr"])
    shadow = copy.deepcopy(model) if ema else None
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=c["lr_decay_every"], gamma=c["lr_decay"])
    return _Training(config, model, opt, sched, shadow, ema)


def _resume_or_start(run: Path, t: _Training, c: dict, seed: int, resume: bool) -> tuple[int, float]:
    """The iteration and best validation score to start from: those of ``last.pt`` (with its
    model, optimizer, schedule, average and RNG states) on ``resume``, else 0 and -inf."""
    last = run / "last.pt"
    if resume and last.exists():
        state = torch.load(last, map_location="cpu", weights_only=True)
        if state.get("format") != "cider-train-state":
            raise CiderError(f"{last}: not a training state file")
        t.model.load_state_dict(state["model"])
        t.opt.load_state_dict(state["optimizer"])
        t.sched.load_state_dict(state["scheduler"])
        it, best = int(state["iteration"]), float(state["best_val"])
        if state["settings"].get("real_val") != c.get("real_val"):
            best = float("-inf")  # best.pt is now chosen by another yardstick: start its comparison afresh
            logger.info("resuming with other --real-val workspaces: best.pt is chosen afresh")
        if t.shadow is not None and "ema_model" in state:
            t.shadow.load_state_dict(state["ema_model"])
        elif t.shadow is not None:
            t.shadow.load_state_dict(state["model"])  # the run had no average: it starts here
        torch.set_rng_state(state["torch_rng"])
        np.random.seed((seed + it) % (2 ** 32))
        random.seed(seed + it)
        logger.info("resuming %s at iteration %d", run, it)
        return it, best
    if last.exists():
        raise CiderError(f"{run}: holds an earlier run (last.pt); pass --resume to continue it "
                         "or choose another folder")
    return 0, float("-inf")


def _train(run: Path, t: _Training, train_set, val: _Validation, real: list, c: dict, seed: int,
           it: int, best: float, log, t_start: float, dev, progress: bool,
           max_minutes: float | None, pseudo: MVSDataset | None = None) -> tuple[int, float]:
    """Step from iteration ``it`` to ``c["iterations"]`` (or until ``max_minutes``), logging,
    validating and saving ``last.pt`` on their schedules; returns the iteration and best score.
    A run that grows its scene cache (``grow_scenes``) reads the cache afresh every epoch."""
    gen = torch.Generator().manual_seed(seed + it)
    grower = start_growing(run / "data" / "train", c, seed)
    t.model.train()
    bar = tqdm(total=c["iterations"], initial=it, desc="train", unit="it", disable=not progress)
    stop = False
    loss_avg = None
    try:
        while it < c["iterations"] and not stop:
            if grower is not None:
                train_set = training_set(run / "data" / "train", c, seed)
                log.write(json.dumps({"iter": it, "scenes": len(train_set.scenes),
                                      "samples": len(train_set)}) + "\n")
            loader = torch.utils.data.DataLoader(train_set, batch_size=c["batch_size"], shuffle=True,
                                                 drop_last=True, generator=gen, num_workers=0)
            for b in loader:
                step = _train_step(t, b, real, c, seed, it, dev, pseudo)
                if step is None:
                    continue
                it += 1
                bar.update(1)
                loss_avg = _log_step(log, bar, step, t, c, it, loss_avg, t_start)
                if val and it % c["val_every"] == 0:
                    best = _validate_and_keep_best(run, t, val, c, it, best, log, dev)
                if it % c["save_every"] == 0:
                    _save_state(run / "last.pt", t.model, t.config, t.opt, t.sched, it, best, c, t.shadow)
                if max_minutes is not None and time.time() - t_start > 60 * max_minutes:
                    stop = True
                if it >= c["iterations"] or stop:
                    break
    finally:
        if grower is not None:
            grower.terminate()
            grower.join(10)
    bar.close()
    return it, best


def _train_step(t: _Training, b: dict, real: list, c: dict, seed: int, it: int, dev,
                pseudo: MVSDataset | None = None) -> dict | None:
    """One optimizer step on batch ``b`` (every ``self_every``-th adds the self-supervised loss of
    a real crop, every ``pseudo_every``-th the supervised loss of a pseudo-labelled batch) and the
    average's update; None when the batch has no valid pixel."""
    D = random.choice(c["depth_choices"]) if c.get("depth_choices") else c["num_depths"]
    sup = _supervised_loss(t.model, b, c, D, dev)
    if sup is None:
        return None
    loss, out, gt, mask, conf_terms = sup
    ss_terms = None
    if real and (it + 1) % c["self_every"] == 0:
        loss_ss, ss_terms = _self_supervised_loss(t.model, real, seed, it, D, dev)
        loss = loss + c["self_weight"] * loss_ss
    pseudo_terms = None
    if pseudo is not None and (it + 1) % c["pseudo_every"] == 0:
        pl = _pseudo_loss(t.model, pseudo, c, seed, it, D, dev)
        if pl is not None:
            loss = loss + c["pseudo_weight"] * pl[0]
            pseudo_terms = pl[1]
    t.opt.zero_grad(set_to_none=True)
    loss.backward()
    t.opt.step()
    t.sched.step()
    if t.shadow is not None:
        update_ema(t.shadow, t.model, t.ema, buffers=True)  # training moves batch norm's statistics
    return {"loss": float(loss.detach()), "depth": out["depth"], "gt": gt, "mask": mask,
            "self_supervised": ss_terms, "confidence": conf_terms, "pseudo": pseudo_terms}


def _supervised_loss(model, b: dict, c: dict, D: int, dev):
    """(loss, output, GT, mask, confidence terms) of a batch with depth labels: the heads' depth
    loss (normalised by the depth range with ``normalize_loss``) plus ``conf_weight`` times the
    confidence loss; None when the batch has no pixel to learn from."""
    out = model(b["images"].to(dev), b["K"].to(dev), b["R"].to(dev), b["t"].to(dev),
                b["depth_min"].to(dev), b["depth_max"].to(dev), D)
    gt, mask = b["depth_gt"].to(dev), b["mask"].to(dev)
    depth_mask = mask & b["visible"].to(dev) if c.get("depth_visible_only") else mask
    if depth_mask.sum() == 0:
        return None
    if c["normalize_loss"]:
        scale = (b["depth_max"] - b["depth_min"]).to(dev).float().view(-1, 1, 1)
        loss, _ = cider_loss([d / scale for d in out["depths"]], gt / scale, depth_mask)
    else:
        loss, _ = cider_loss(out["depths"], gt, depth_mask)
    conf_terms = None
    if c.get("conf_weight"):
        loss_c, conf_terms = _confidence_term(out, b, gt, mask, D, dev)
        loss = loss + c["conf_weight"] * loss_c
    return loss, out, gt, mask, conf_terms


def _pseudo_loss(model, pseudo: MVSDataset, c: dict, seed: int, it: int, D: int, dev):
    """(loss, logged terms) of a batch of pseudo-labelled crops chosen from seed and iteration, batch
    norm on its running statistics (as :func:`_self_supervised_loss`); None without labels in it."""
    rng = np.random.default_rng([seed, it, 2])
    idx = rng.integers(len(pseudo), size=c["batch_size"])
    b = torch.utils.data.default_collate([pseudo[int(i)] for i in idx])
    bns = batchnorm_modules(model)
    modes = [m.training for m in bns]
    for m in bns:
        m.eval()
    try:
        sup = _supervised_loss(model, b, c, D, dev)
    finally:
        for m, mode in zip(bns, modes):
            m.training = mode
    if sup is None:
        return None
    loss, out, gt, mask, conf_terms = sup
    m = depth_metrics(out["depth"].detach().cpu(), gt.cpu(), mask.cpu())
    return loss, {"loss": float(loss.detach()), "within_1": m["within_1"], "confidence": conf_terms}


def _confidence_term(out: dict, b: dict, gt, mask, D: int, dev):
    """The confidence loss of the last head (:func:`cider_pipeline.model.confidence_loss`) and
    what is logged of it: the loss, the share of confident targets, the mean confidence on the
    targets and off them."""
    dmin, dmax = b["depth_min"].to(dev), b["depth_max"].to(dev)
    k_gt = depth_to_ordinal(torch.where(mask, gt, torch.ones_like(gt)), dmin, dmax, D)
    target, sup = confidence_targets(out["ordinal"], k_gt, mask, b["visible"].to(dev),
                                     b["textured"].to(dev), b["background"].to(dev))
    loss = confidence_loss(out["confidence"], target, sup)
    conf = out["confidence"].detach()
    on, off = target & sup, ~target & sup
    terms = {"loss": float(loss.detach()), "target_share": float(on.sum() / sup.sum().clamp(min=1)),
             "conf_on": float(conf[on].mean()) if on.any() else None,
             "conf_off": float(conf[off].mean()) if off.any() else None}
    return loss, terms


def _log_step(log, bar, step: dict, t: _Training, c: dict, it: int, loss_avg: float | None,
              t_start: float) -> float:
    """The loss's running average; every ``log_every``-th iteration, a log line and the bar's figures."""
    lv = step["loss"]
    loss_avg = lv if loss_avg is None else 0.95 * loss_avg + 0.05 * lv
    if it % c["log_every"] == 0:
        m = depth_metrics(step["depth"].detach().cpu(), step["gt"].cpu(), step["mask"].cpu())
        rec = {"iter": it, "loss": lv, "loss_ema": loss_avg, "lr": t.sched.get_last_lr()[0],
               "within_1": m["within_1"], "abs_rel_median": m["rel_median"],
               "elapsed_s": time.time() - t_start}
        if step["self_supervised"] is not None:
            rec["self_supervised"] = step["self_supervised"]
        if step.get("confidence") is not None:
            rec["confidence"] = step["confidence"]
        if step.get("pseudo") is not None:
            rec["pseudo"] = step["pseudo"]
        log.write(json.dumps(rec) + "\n")
        log.flush()
        bar.set_postfix(loss=f"{loss_avg:.4f}", w1=f"{m['within_1']:.2f}")
    return loss_avg


def _validation(t: _Training, val: _Validation, c: dict, dev) -> tuple[dict, float]:
    """The synthetic validation, the real one, and the score that picks best.pt (of the judged weights)."""
    v = evaluate(t.judged, val.loader, c["num_depths"], dev) if val.loader is not None else {}
    if not val.real_samples:
        return {"val": v}, v.get("within_1", float("-inf"))
    rv = {p: validate(t.judged, smp, rc, dev) for p, rc, smp in val.real_samples}
    n = sum(r["keypoints"] for r in rv.values())
    score = sum(r["keypoint_within_1"] * r["keypoints"] for r in rv.values() if r["keypoints"]) / max(n, 1)
    return {"val": v, "real_val": rv, "real_val_within_1": score}, score


def _validate_and_keep_best(run: Path, t: _Training, val: _Validation, c: dict, it: int, best: float,
                            log, dev) -> float:
    """Validate, log it, and write ``best.pt`` when the score beats ``best``; returns the best score."""
    rec, score = _validation(t, val, c, dev)
    log.write(json.dumps({"iter": it, **rec}) + "\n")
    log.flush()
    if score > best:
        best = score
        save_checkpoint(run / "best.pt", t.judged, t.config,
                        {"iteration": it, **rec, "settings": json.loads(json.dumps(c))})
    return best


def _finish(run: Path, t: _Training, val: _Validation, c: dict, it: int, best: float, log,
            dev) -> tuple[float, dict]:
    """Save ``last.pt``, validate the final weights and write ``best.pt`` when they beat ``best``
    (or nothing validates, or none exists yet), then ``last.pt`` again with that best score, so a
    resumed run compares its validations with it; returns the best score and the final validation."""
    _save_state(run / "last.pt", t.model, t.config, t.opt, t.sched, it, best, c, t.shadow)
    final, score = _validation(t, val, c, dev) if val else ({}, float("-inf"))
    if final:
        log.write(json.dumps({"iter": it, **final}) + "\n")
    if not final or score > best or not (run / "best.pt").exists():
        best = score if final else best
        save_checkpoint(run / "best.pt", t.judged, t.config,
                        {"iteration": it, **final, "settings": json.loads(json.dumps(c))})
        _save_state(run / "last.pt", t.model, t.config, t.opt, t.sched, it, best, c, t.shadow)
    return best, final.get("val", {})


def export_last(run_dir, output) -> dict:
    """Write the weights of ``RUN/last.pt`` (the latest iteration; their moving average when the
    run has one, ``--ema``) as a cider checkpoint."""

    last = Path(run_dir) / "last.pt"
    if not last.exists():
        raise CiderError(f"{last}: no training state to export")
    state = torch.load(last, map_location="cpu", weights_only=True)
    if state.get("format") != "cider-train-state":
        raise CiderError(f"{last}: not a training state file")
    config = ModelConfig.from_dict(state["config"])
    model = CIDER(config)
    model.load_state_dict(state.get("ema_model", state["model"]))
    extra = {"iteration": int(state["iteration"]), "settings": json.loads(json.dumps(state["settings"])),
             "exported_from": str(last), "ema": "ema_model" in state}
    save_checkpoint(output, model, config, extra)
    return extra
