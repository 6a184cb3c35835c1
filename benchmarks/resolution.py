"""The time and memory of `cider depth --resolution`: the network alone against network + refinement.

For a few views of a workspace (its cameras and pair.txt) each view's network input is made as
`cider depth` makes it, optionally enlarged by ``--upscale`` (images resized, cameras scaled: the
shared DTU copy is 800x600, the paper's DTU is 1600x1200), and in the same process:

1. the network's forward (the packaged weights, `cider depth`'s tiling and memory rules), timed;
2. the refinement to ``half`` and ``full`` (:func:`cider_pipeline.refine.refine`), timed, with the
   growth of the process's peak RSS it caused.

Reported per resolution: seconds per view and the ratio (network + refinement) / network, the
depth stage's per-view cost against `--resolution quarter`.

    python benchmarks/resolution.py bench/quality/dtu_scan37/cider --views 3 --upscale 2 --out bench/resolution.json
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from cider_pipeline import depth, refine  # noqa: E402
from cider_pipeline import workspace as ws  # noqa: E402
from cider_pipeline.device import pick_device  # noqa: E402
from cider_pipeline.views import select_sources  # noqa: E402


def peak_rss() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def upscaled(inp: depth.NetworkInput, s: int) -> depth.NetworkInput:
    if s == 1:
        return inp
    _, N, C, H, W = inp.images.shape
    images = F.interpolate(inp.images[0], scale_factor=s, mode="bilinear", align_corners=False)[None]
    K = inp.K.clone()
    K[..., :2, :] *= s
    cam = inp.ref_camera.scaled(s, s)
    return depth.NetworkInput(images=images, K=K, R=inp.R, t=inp.t, depth_min=inp.depth_min,
                              depth_max=inp.depth_max, ref_camera=cam, size=(inp.size[0] * s, inp.size[1] * s))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--upscale", type=int, default=1)
    ap.add_argument("--num-depths", type=int, default=192)
    ap.add_argument("--num-views", type=int, default=5)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    depth.deterministic_torch()
    views = ws.load_views(args.workspace, args.num_depths)
    dev = pick_device("cpu")
    est = depth.load_estimator(args.workspace, "cider", None, False, dev)
    rows = []
    for v in views[: args.views]:
        srcs = select_sources(v.sources, args.num_views - 1, 0.05)
        inp = upscaled(depth.prepare_input(views, v.index, srcs, 1600), args.upscale)
        t = time.perf_counter()
        d4, c4, cam4, tiled = depth.estimate_view(est, inp, args.num_depths, dev, None, v.index, 1600)
        row = {"view": v.index, "size": list(inp.size), "network_s": time.perf_counter() - t, "tiled": tiled}
        for res in ("half", "full"):
            before = peak_rss()
            t = time.perf_counter()
            d, c, cam = refine.refine(inp, d4, c4, cam4, args.num_depths, res)
            row[f"{res}_s"] = time.perf_counter() - t
            row[f"{res}_peak_growth_bytes"] = peak_rss() - before
            row[f"{res}_shape"] = list(d.shape)
        rows.append(row)
        print(json.dumps(row), flush=True)
    net = sum(r["network_s"] for r in rows)
    summary = {"views": len(rows), "size": rows[0]["size"], "threads": torch.get_num_threads(),
               "network_s_per_view": net / len(rows)}
    for res in ("half", "full"):
        extra = sum(r[f"{res}_s"] for r in rows)
        summary[f"{res}_s_per_view"] = extra / len(rows)
        summary[f"{res}_ratio"] = (net + extra) / net
    print(f"| size | network s/view | half: refine s/view (ratio) | full: refine s/view (ratio) |\n"
          f"|---|---|---|---|\n| {summary['size'][0]}x{summary['size'][1]} | {summary['network_s_per_view']:.2f} | "
          f"{summary['half_s_per_view']:.2f} ({summary['half_ratio']:.3f}x) | "
          f"{summary['full_s_per_view']:.2f} ({summary['full_ratio']:.3f}x) |")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"summary": summary, "views": rows}, indent=1))


if __name__ == "__main__":
    main()
