"""Where a CIDER forward's time goes, and what the plane blocks and the plane-wise heads save.

    python benchmarks/inference_parts.py --size 800x576 --depths 192 --out bench/inference_parts.json

Four measurements in one process (random weights, ``for_inference`` applied, N views, batch 1):

* ``warp``: ``grid_sample`` of a 32-channel channels-last feature map (the size of the input's
  1/4 features) at ``--chunk`` planes, as one batch element against the planes in one block per
  thread (``cost_volume.plane_blocks``), with 1 thread and with all; fastest of 3.
* ``head``: one output head (16 -> 1 channels, 3x3x3) on a channels-last-3D volume of D planes,
  as the 3D convolution against ``ops.head_by_planes``; warm, fastest of 3.
* ``forward``: the whole forward, alternating ``--rounds`` times between the engine without either
  rewrite, with the plane blocks, and with both (``InferenceOptions(plane_blocks=...,
  plane_heads=...)``); fastest of each.
* ``profile``: ``torch.profiler`` of one forward of the current code: self CPU time of the
  convolutions, of ``grid_sampler_2d`` and of everything else.

Prints a table and writes JSON.  Compare within one run: the machine may be shared.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))


def _best(fn, repeats: int = 3) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def warp(w: int, h: int, planes: int) -> dict:
    import torch
    import torch.nn.functional as F

    from cider_pipeline.model.engine.volume import plane_blocks

    g = torch.Generator().manual_seed(0)
    src = torch.randn(1, 32, h, w, generator=g).contiguous(memory_format=torch.channels_last)
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    us = u[None] + torch.linspace(-20, 20, planes)[:, None, None] + 0.3   # a sweep along the rows
    vs = v[None] + torch.linspace(-3, 3, planes)[:, None, None] + 0.2
    grid = torch.stack((2 * us / w - 1, 2 * vs / h - 1), -1).view(1, planes * h, w, 2)
    threads = torch.get_num_threads()
    res = {"map": f"{w}x{h}", "planes": planes}
    with torch.inference_mode():
        for th in sorted({1, threads}):
            torch.set_num_threads(th)
            k = plane_blocks(planes, 1, torch.device("cpu"))
            blocks = src.expand(k, -1, -1, -1).contiguous(memory_format=torch.channels_last)
            res[f"one_batch_element_s_{th}t"] = _best(lambda: F.grid_sample(src, grid, align_corners=False))
            res[f"blocks_s_{th}t"] = _best(lambda: F.grid_sample(blocks, grid.view(k, -1, w, 2), align_corners=False))
            res[f"blocks_{th}t"] = k
        torch.set_num_threads(threads)
    return res


def head(w: int, h: int, D: int) -> dict:
    import torch

    from cider_pipeline.model.engine import InferenceOptions
    from cider_pipeline.model.engine.ops import head_by_planes

    conv = torch.nn.Conv3d(16, 1, 3, padding=1, bias=False).to(memory_format=torch.channels_last_3d)
    x = torch.randn(1, 16, D, h, w).contiguous(memory_format=torch.channels_last_3d)
    with torch.inference_mode():
        return {"volume": f"16x{D}x{h}x{w}", "conv3d_s": _best(lambda: conv(x)),
                "by_planes_s": _best(lambda: head_by_planes(conv, x, InferenceOptions()))}


def forward(model, inp, D: int, rounds: int) -> dict:
    """``model`` with the engine's plane blocks and plane-wise heads off and on (a copy of it for
    inference with each setting)."""
    import torch

    from cider_pipeline.model.engine import InferenceOptions, for_inference

    cfgs = {"before": (False, False), "plane blocks": (True, False), "plane blocks + 2D heads": (True, True)}
    variants = {name: for_inference(model, InferenceOptions(plane_blocks=blocks, plane_heads=heads))
                for name, (blocks, heads) in cfgs.items()}
    times = {k: [] for k in cfgs}
    with torch.inference_mode():
        for _ in range(rounds):
            for name, m in variants.items():
                t = time.perf_counter()
                m(*inp, D)
                times[name].append(time.perf_counter() - t)
    return {k: {"best_s": min(v), "all_s": v} for k, v in times.items()}


def profile(model, inp, D: int) -> dict:
    import torch
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    with torch.inference_mode(), torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        model(*inp, D)
    self_s = {e.key: e.self_cpu_time_total / 1e6 for e in prof.key_averages()}
    conv = sum(v for k, v in self_s.items() if "convolution" in k)
    grid = self_s.get("aten::grid_sampler_2d", 0.0)
    total = sum(self_s.values())
    return {"total_s": total, "convolutions_s": conv, "grid_sample_s": grid, "other_s": total - conv - grid}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="800x576", help="input WxH (multiples of 4)")
    ap.add_argument("--depths", type=int, default=192)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--chunk", type=int, default=48, help="planes warped at once (the depth stage's D / 4)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default=None, help="JSON output path")
    args = ap.parse_args(argv)

    import torch
    from speed import synthetic_input

    from cider_pipeline.model import CIDER, PRESETS
    from cider_pipeline.model.engine import for_inference

    W, H = (int(x) for x in args.size.split("x"))
    torch.manual_seed(0)
    model = for_inference(CIDER(PRESETS["cider"]).eval())
    inp = synthetic_input(W, H, args.views)
    with torch.inference_mode():
        model(*synthetic_input(160, 128, args.views), 16)   # warm-up: oneDNN primitives, allocator
    res = {"size": args.size, "num_depths": args.depths, "views": args.views, "threads": torch.get_num_threads(),
           "warp": warp(W // 4, H // 4, args.chunk), "head": head(W // 4, H // 4, args.depths),
           "forward": forward(model, inp, args.depths, args.rounds), "profile": profile(model, inp, args.depths)}

    wp, hd, pf = res["warp"], res["head"], res["profile"]
    print(f"{args.size}, D = {args.depths}, N = {args.views}, {res['threads']} threads")
    print("| measurement | before | after | ratio |\n|---|---|---|---|")
    for th in sorted({1, res["threads"]}):
        a, b = wp[f"one_batch_element_s_{th}t"], wp[f"blocks_s_{th}t"]
        print(f"| grid_sample {wp['map']} x {wp['planes']} planes, {th} thread(s), {wp[f'blocks_{th}t']} block(s) "
              f"| {a:.3f} s | {b:.3f} s | {a / b:.2f} x |")
    print(f"| head {hd['volume']} | {hd['conv3d_s']:.3f} s | {hd['by_planes_s']:.3f} s | "
          f"{hd['conv3d_s'] / hd['by_planes_s']:.2f} x |")
    fw = res["forward"]
    base = fw["before"]["best_s"]
    for name, v in fw.items():
        print(f"| forward, {name} | {base:.2f} s | {v['best_s']:.2f} s | {base / v['best_s']:.2f} x |")
    print(f"\nprofile of one forward (self CPU): {pf['total_s']:.2f} s; convolutions {pf['convolutions_s']:.2f} s, "
          f"grid_sample {pf['grid_sample_s']:.2f} s, other {pf['other_s']:.2f} s")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
