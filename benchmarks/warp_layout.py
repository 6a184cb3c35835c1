"""Cost-volume build time (the inference path's) with the warp sampling plain (NCHW) or
channels-last source features.

    python benchmarks/warp_layout.py [--size 1600x1200] [--depths 192] [--views 5] [--out bench/warp_layout.json]

One process, the two layouts alternating (two rounds), AGC and variance volumes of random
features seen by a row of cameras (the same rig as ``speed.py inference``). Prints a table
and writes JSON.
"""
import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from cider_pipeline.model.engine import InferenceOptions  # noqa: E402
from cider_pipeline.model.engine.volume import cost_volume  # noqa: E402
from cider_pipeline.model.geometry import FEATURE_STRIDE, depth_hypotheses  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="1600x1200")
    ap.add_argument("--depths", type=int, default=192)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    W, H = (int(x) // FEATURE_STRIDE for x in a.size.split("x"))
    S = a.views - 1
    g = torch.Generator().manual_seed(0)
    ref = torch.randn(1, 32, H, W, generator=g)
    srcs = [torch.randn(1, 32, H, W, generator=g) for _ in range(S)]
    f = 0.8 * W
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])[None]
    R = torch.eye(3)[None]
    t_src = torch.zeros(1, S, 3)
    for i in range(1, S + 1):
        t_src[0, i - 1, 0] = 0.15 * ((i + 1) // 2) * (1 if i % 2 else -1)
    depths = depth_hypotheses(torch.tensor([2.0]), torch.tensor([6.0]), a.depths, inverse=True)
    times = {}
    with torch.inference_mode():
        for _ in range(2):
            for layout in ("nchw", "channels_last"):
                options = InferenceOptions(channels_last_sampling=layout == "channels_last")
                for sim in ("agc", "variance"):
                    t0 = time.perf_counter()
                    v = cost_volume(ref, srcs, K, R, torch.zeros(1, 3), K[:, None].expand(1, S, 3, 3),
                                    R[:, None].expand(1, S, 3, 3), t_src, depths, similarity=sim, options=options)
                    times.setdefault(f"{sim}/{layout}", []).append(time.perf_counter() - t0)
                    del v
    res = {"size": a.size, "depths": a.depths, "views": a.views, "threads": a.threads,
           "seconds": {k: min(v) for k, v in times.items()}, "all_seconds": times}
    print("| volume | NCHW s | channels-last s | ratio |")
    print("|---|---|---|---|")
    for sim in ("agc", "variance"):
        p, c = res["seconds"][f"{sim}/nchw"], res["seconds"][f"{sim}/channels_last"]
        print(f"| {sim} | {p:.2f} | {c:.2f} | {p / c:.2f} x |")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
