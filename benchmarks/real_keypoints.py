"""Label-free checks of checkpoints on real photos without GT cameras: agreement with their own SfM points.

Two measures, for workspaces made by `cider sfm` (e.g. bench/sfm/kermit, bench/sfm/sacre_coeur):

* ``depth``: a copy of each workspace (without depth maps) gets `cider depth --num-depths 96` with the checkpoint;
  the share of the workspace's SfM points whose depth map value (nearest pixel at the depth resolution) is within
  1 % / 2 % of the point's depth, over all views;
* ``crops``: what `cider train --real-val` scores: 2 crops per view at the `cider adapt` default crop, N = 3,
  D = 96, share of keypoints within 1 % (:func:`cider_pipeline.train.realdata.validate`), pooled over the workspaces.

    python benchmarks/real_keypoints.py depth --workspaces bench/sfm/kermit bench/sfm/sacre_coeur \\
        --checkpoints cider=cider_pipeline/weights/cider.pt syn1=/tmp/exp/syn1_600.pt --out bench/real_kp_depth.json
    python benchmarks/real_keypoints.py crops --workspaces bench/sfm/kermit bench/sfm/sacre_coeur \\
        --checkpoints cider=cider_pipeline/weights/cider.pt --out bench/real_kp_crops.json

``swap-bn A B OUT`` writes A's weights with B's batch-norm running statistics (the mix1 diagnosis in
docs/TRAINING.md).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cider_pipeline import workspace as ws  # noqa: E402
from cider_pipeline.utils import write_json  # noqa: E402


def depth_agreement(root: Path) -> dict:
    """Share of the workspace's SfM points within 1 % / 2 % of its depth maps."""
    from cider_pipeline.geometry import camera_from_mvsnet
    from cider_pipeline.io import mvsnet
    from cider_pipeline.io.colmap import read_model
    from cider_pipeline.io.pfm import read_pfm

    views = {v.name: v for v in ws.load_views(root)}
    model = read_model(root / ws.SPARSE)
    rel = []
    for name, vis in zip(model.names, model.visibility):
        v = views.get(name)
        if v is None or len(vis) == 0:
            continue
        p = ws.depth_paths(root, v.index)
        if not p["depth"].exists():
            continue
        d = read_pfm(p["depth"])
        E, K, rng = mvsnet.read_cam(p["cam"])
        cam = camera_from_mvsnet(E, K, d.shape[1], d.shape[0], depth_range=rng)
        uv, z = cam.project(model.points[vis])
        c, r = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        ok = (z > 0) & (c >= 0) & (r >= 0) & (c < d.shape[1]) & (r < d.shape[0])
        rel.append(np.abs(d[r[ok], c[ok]] - z[ok]) / z[ok])
    rel = np.concatenate(rel)
    return {"points": int(rel.size), "within_1": float(np.mean(rel < 0.01)), "within_2": float(np.mean(rel < 0.02)),
            "median_rel": float(np.median(rel))}


def run_depth(args) -> dict:
    from cider_pipeline import depth

    out = {}
    for tag, ck in args.checkpoints:
        for src in args.workspaces:
            dst = Path(args.scratch) / f"{src.name}-{tag}"
            if not dst.exists():
                shutil.copytree(src, dst, ignore=shutil.ignore_patterns("depth", "stereo", "fused.ply"))
            depth.main(dst, "default", checkpoint=ck, num_depths=96, progress=False)
            out[f"{src.name}/{tag}"] = m = depth_agreement(dst)
            print(f"| {src.name} | {tag} | {m['points']} | {100 * m['within_1']:.1f} | {100 * m['within_2']:.1f} |",
                  flush=True)
    return out


def run_crops(args) -> dict:
    import torch

    from cider_pipeline.adapt import confs
    from cider_pipeline.train.realdata import AdaptData, validate
    from cider_pipeline.model.checkpoint import load_checkpoint
    from cider_pipeline.train.loop import REAL_VAL_NUM_DEPTHS

    rc = dict(confs["default"], num_views=3, num_depths=REAL_VAL_NUM_DEPTHS)
    samples = []
    for p in args.workspaces:
        d = AdaptData(p, rc)
        samples.append((p.name, d.validation_samples(sorted(d.usable), 2, 0)))  # as `cider train` (seed 0)
    out = {}
    with torch.no_grad():
        for tag, ck in args.checkpoints:
            model, _ = load_checkpoint(ck)
            rv = {name: validate(model, s, rc, "cpu") for name, s in samples}
            n = sum(r["keypoints"] for r in rv.values())
            pooled = sum(r["keypoint_within_1"] * r["keypoints"] for r in rv.values() if r["keypoints"]) / max(n, 1)
            out[tag] = {"within_1": pooled, "keypoints": n, "per_workspace": rv}
            print(f"| {tag} | {n} | {100 * pooled:.1f} | "
                  + " | ".join(f"{k} {100 * r['keypoint_within_1']:.1f}" for k, r in rv.items()) + " |", flush=True)
    return out


def swap_bn(a, b, out) -> None:
    from cider_pipeline.model.checkpoint import load_checkpoint, save_checkpoint

    model, _ = load_checkpoint(a)
    stats, _ = load_checkpoint(b)
    sa, sb = model.state_dict(), stats.state_dict()
    sa.update({k: sb[k] for k in sa if k.endswith(("running_mean", "running_var"))})
    model.load_state_dict(sa)
    save_checkpoint(out, model, model.config, {"note": f"weights of {a}, batch-norm statistics of {b}"})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("depth", "crops"):
        p = sub.add_parser(name)
        p.add_argument("--workspaces", nargs="+", type=Path, required=True)
        p.add_argument("--checkpoints", nargs="+", required=True, help="TAG=PATH")
        p.add_argument("--scratch", default="bench/real_kp", help="(depth) where the workspace copies go")
        p.add_argument("--out", type=Path, default=None)
    s = sub.add_parser("swap-bn")
    s.add_argument("weights")
    s.add_argument("stats")
    s.add_argument("output")
    args = ap.parse_args(argv)
    if args.cmd == "swap-bn":
        swap_bn(args.weights, args.stats, args.output)
        return
    args.checkpoints = [c.split("=", 1) for c in args.checkpoints]
    res = run_depth(args) if args.cmd == "depth" else run_crops(args)
    if args.out:
        write_json(args.out, {"command": args.cmd, "results": res})


if __name__ == "__main__":
    main()
