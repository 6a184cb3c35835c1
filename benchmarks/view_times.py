"""Where one view's depth time goes: reading the inputs, the network, the refinement.

    python benchmarks/view_times.py WS [--views 3] [--num-depths 192]

For the first ``--views`` views of the workspace WS (after `cider sfm`) at `cider depth`'s default
settings (D from ``--num-depths``): seconds of ``depth.prepare_input``, ``depth.estimate_view``
(the network) and ``refine.refine`` (the full-resolution refinement), one line a view.  Nothing is
written to WS.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cider_pipeline import depth as D  # noqa: E402
from cider_pipeline import refine  # noqa: E402
from cider_pipeline import workspace as ws  # noqa: E402
from cider_pipeline.stage import Stage  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--num-depths", type=int, default=None)
    args = ap.parse_args()
    c = D.resolve_settings("default", "cider", {"num_depths": args.num_depths})
    dev = torch.device("cpu")
    est = D.load_estimator(args.workspace, "cider", None, True, dev)
    views = ws.load_views(args.workspace, c["num_depths"])
    stage = Stage(args.workspace, "depth", {"method": "cider", "weights": est.weights, **c}, overwrite=True)
    todo, _, _ = D.plan_views(stage, views, c, None, {}, {})
    cache: dict = {}
    print(c)
    for v, srcs, _ in todo[: args.views]:
        t0 = time.perf_counter()
        inp = D.prepare_input(views, v.index, srcs, c["max_size"], cache)
        t1 = time.perf_counter()
        depth, conf, cam, _ = D.estimate_view(est, inp, c["num_depths"], dev, None, v.index, c["max_size"])
        t2 = time.perf_counter()
        depth, conf, cam = refine.refine(inp, depth, conf, cam, c["num_depths"], c["resolution"])
        t3 = time.perf_counter()
        print(f"view {v.index}: input {t1 - t0:.2f} s, network {t2 - t1:.2f} s, refinement {t3 - t2:.2f} s; "
              f"network input {tuple(inp.images.shape)}, map {depth.shape}", flush=True)


if __name__ == "__main__":
    main()
