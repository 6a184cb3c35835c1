"""SfM on a long image sequence: where pycolmap's time goes and which matcher / mapper to pick.

A generated room scene (`cider_pipeline.train.synthetic`) seen by ``--views`` cameras along one
path (``--rig sideways`` or ``forward``: the frames of a walk-through video), ``--size`` pixels,
its GT cameras written as a Middlebury ``gt_par.txt``; then `cider sfm` (``sfm.main``, the
``default`` preset, ``--overlap`` for the sequential matcher's) once per ``--variants`` entry
``MATCHER:MAPPER`` (``sequential:incremental``, ``exhaustive:global``, ...), each timed per stage
(the record's ``stage_times``, with the process's CPU seconds and the load average before and
after) and scored by `cider eval poses`.  Results go to ``OUT/RIG_VIEWS_SEED[_WxH].json``, merged
with those of earlier calls (a variant run again replaces its entry); the scene is generated once
and reused.

    python benchmarks/sfm_scale.py --views 200 \\
        --variants sequential:incremental sequential:global exhaustive:incremental

The scene is written view by view without view selection (``generate_dataset(...,
view_selection=False)``, no ``pair.txt``), so its memory does not grow with the views: 200
views of 640x480 peaked at 439 MB and took 8.4 min on the EPYC.  Figures: docs/BENCHMARKS.md,
"SfM at scale".
"""
from __future__ import annotations

import argparse
import json
import os
import resource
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
    scene = generate_dataset(out, 1, seed, cfg, progress=True, view_selection=False)[0]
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
    ap.add_argument("--overlap", type=int, default=None, help="sequential_overlap (default: the preset's)")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "sfm_scale")
    args = ap.parse_args()
    for v in args.variants:
        if v.count(":") != 1:
            ap.error(f"variant {v!r} is not MATCHER:MAPPER")
    name = f"{args.rig}_{args.views}_{args.seed}" + ("" if tuple(args.size) == (640, 480) else
                                                     f"_{args.size[0]}x{args.size[1]}")
    t = time.time()
    images, par = make_sequence(args.out / name, args.views, tuple(args.size), args.rig, args.seed)
    print(f"[sfm_scale] sequence ready in {time.time() - t:.0f} s", file=sys.stderr, flush=True)
    result = args.out / f"{name}.json"  # runs of earlier calls are kept
    res = json.loads(result.read_text()) if result.is_file() else \
        {"views": args.views, "size": list(args.size), "rig": args.rig, "seed": args.seed, "runs": {}}
    for v in args.variants:
        matcher, mapper = v.split(":")
        key = v if args.overlap is None else f"{v}:overlap{args.overlap}"
        conf = "default" if args.overlap is None else {"matching": {"sequential_overlap": args.overlap}}
        ws_dir = args.out / f"{name}_ws" / key.replace(":", "_")
        load = os.getloadavg()[0]
        cpu = resource.getrusage(resource.RUSAGE_SELF)
        t = time.time()
        s = sfm.main(images, ws_dir, conf, matcher=matcher, mapper=mapper, progress=False, overwrite=True)
        seconds = time.time() - t
        cpu_after = resource.getrusage(resource.RUSAGE_SELF)
        cpu_seconds = (cpu_after.ru_utime + cpu_after.ru_stime) - (cpu.ru_utime + cpu.ru_stime)
        p = evaluate.main_poses(ws_dir, par, image_dir=images)
        res["runs"][key] = {"seconds": seconds, "registered": s.get("registered"), "images": s.get("images"),
                            "stage_times": s.get("stage_times"), "cpu_seconds": cpu_seconds, "load_before": load,
                            "load_after": os.getloadavg()[0],
                            **{k: p.get(k) for k in ("rotation_error_deg", "center_error_rel")}}
        print(json.dumps({key: res["runs"][key]}, default=str), flush=True)
        result.write_text(json.dumps(res, indent=1, default=str))


if __name__ == "__main__":
    main()
