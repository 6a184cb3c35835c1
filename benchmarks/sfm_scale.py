"""SfM on a long image sequence: where pycolmap's time goes and which matcher / mapper to pick.

A generated room scene (`cider_pipeline.train.synthetic`) seen by ``--views`` cameras along one
path (``--rig sideways`` or ``forward``: the frames of a walk-through video), ``--size`` pixels,
its GT cameras written as a Middlebury ``*_par.txt``; then `cider sfm` (``sfm.main``) once per
``--variants`` entry ``MATCHER:MAPPER`` (``sequential:incremental``, ``exhaustive:global``, ...),
each timed per stage (the record's ``stage_times``) and scored by `cider eval poses`.

    python benchmarks/sfm_scale.py --views 200 --variants sequential:incremental sequential:global

Not yet run at that size: the generator keeps a whole scene in memory, and 200 views of 640x480 grew past 22 GB
and were killed (2026-12-23); a 20-view trial at 320x240 registered 20 of 20. Long sequences need the scene
rendered and written view by view first.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cider_pipeline import evaluate, sfm  # noqa: E402
from cider_pipeline.io import mvsnet  # noqa: E402
from cider_pipeline.train.synthetic import SceneConfig, generate_dataset  # noqa: E402


def make_sequence(out: Path, views: int, size: tuple[int, int], rig: str, seed: int) -> tuple[Path, Path]:
    """The scene's images folder and its GT cameras (Middlebury ``gt_par.txt``)."""
    cfg = SceneConfig(num_views=views, width=size[0], height=size[1], rig=rig, family="room",
                      appearance_changes=True)
    scene = generate_dataset(out, 1, seed, cfg, progress=True)[0]
    images = scene / "images"
    lines = []
    for img in sorted(images.iterdir()):
        E, K, _ = mvsnet.read_cam(scene / "cams" / f"{img.stem}_cam.txt")
        R, t = E[:3, :3], E[:3, 3]
        lines.append(" ".join([img.name] + [f"{x:.12g}" for x in np.concatenate([K.ravel(), R.ravel(), t])]))
    par = scene / "gt_par.txt"
    par.write_text(f"{len(lines)}\n" + "\n".join(lines) + "\n")
    return images, par


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=200)
    ap.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    ap.add_argument("--rig", default="sideways", choices=("sideways", "forward"))
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--variants", nargs="+", default=["sequential:incremental", "sequential:global"])
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "sfm_scale")
    args = ap.parse_args()
    images, par = make_sequence(args.out / f"{args.rig}_{args.views}_{args.seed}", args.views, tuple(args.size),
                                args.rig, args.seed)
    res = {"views": args.views, "size": list(args.size), "rig": args.rig, "seed": args.seed, "runs": {}}
    for v in args.variants:
        matcher, mapper = v.split(":")
        ws_dir = args.out / f"{args.rig}_{args.views}_{args.seed}_ws" / v.replace(":", "_")
        t = time.time()
        s = sfm.main(images, ws_dir, matcher=matcher, mapper=mapper, progress=False, overwrite=True)
        seconds = time.time() - t
        p = evaluate.main_poses(ws_dir, par, image_dir=images)
        res["runs"][v] = {"seconds": seconds, "registered": s.get("registered"), "images": s.get("images"),
                          "stage_times": s.get("stage_times"),
                          **{k: p.get(k) for k in ("rotation_error_deg", "center_error_rel")}}
        print(json.dumps({v: res["runs"][v]}, default=str), flush=True)
    (args.out / f"{args.rig}_{args.views}_{args.seed}.json").write_text(json.dumps(res, indent=1, default=str))


if __name__ == "__main__":
    main()
