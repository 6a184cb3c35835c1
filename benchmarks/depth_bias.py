"""The signed error of the network's 1/4 depth on the generator's held-out scenes, per plane count.

For each ``--num-depths`` D: the network (N = 3, whole images) on the held-out scenes that
`benchmarks/synthetic_dense.py` made (``--data``), and over the pixels that are roughly right
(|error| < 2 %) on smooth surfaces (GT relative gradient under 1 % per pixel, GT at the 4
neighbours): the signed median relative error, and a least-squares fit

    signed error = a_u g_u + a_v g_v + c

with ``g`` the GT depth's relative gradient per full-resolution pixel.  ``a`` (pixels) is how far
from the pixel that the ground truth samples (``docs/MODEL.md``, the feature-pixel offset) the
network's depth seems to be measured; ``c`` is the bias that no such offset explains.

    python benchmarks/synthetic_dense.py --scenes 12 --checkpoints cider=cider_pipeline/weights/cider.pt
    python benchmarks/depth_bias.py --data bench/synthetic_dense/mixed_0 --views 30 --num-depths 48 96 192
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cider_pipeline.model.checkpoint import load_checkpoint  # noqa: E402
from cider_pipeline.train.dataset import MVSDataset  # noqa: E402

RIGHT = 0.02      # pixels within this relative error enter the fit
SMOOTH = 0.01     # relative GT gradient per full-resolution pixel under which a surface is smooth


def samples(model, ds, views: int, num_depths: int) -> np.ndarray:
    """(P, 3): g_u, g_v, signed relative error of the fitted pixels."""
    rows = []
    with torch.no_grad():
        for i in range(0, len(ds), max(1, len(ds) // views)):
            b = ds[i]
            out = model(b["images"][None], b["K"][None], b["R"][None], b["t"][None],
                        b["depth_min"][None], b["depth_max"][None], num_depths)
            d = out["depth"][0].double().numpy()
            gt = b["depth_gt"].double().numpy()
            m = (b["mask"] & (b["depth_gt"] > 0)).numpy()
            gu, gv = np.zeros_like(gt), np.zeros_like(gt)
            gu[:, 1:-1] = (gt[:, 2:] - gt[:, :-2]) / 2
            gv[1:-1, :] = (gt[2:, :] - gt[:-2, :]) / 2
            ok = m.copy()
            ok[:, [0, -1]] = False
            ok[[0, -1], :] = False
            ok[:, 1:-1] &= m[:, 2:] & m[:, :-2]
            ok[1:-1, :] &= m[2:, :] & m[:-2, :]
            g = np.stack([gu, gv], -1) / np.maximum(gt, 1e-12)[..., None] / 4  # quarter pixel = 4 pixels
            s = (d - gt) / np.maximum(gt, 1e-12)
            ok &= (np.abs(g).max(-1) < SMOOTH) & (np.abs(s) < RIGHT)
            rows.append(np.concatenate([g[ok], s[ok][:, None]], 1))
    return np.concatenate(rows)


def fit(a: np.ndarray) -> dict:
    X = np.concatenate([a[:, :2], np.ones((len(a), 1))], 1)
    coef, *_ = np.linalg.lstsq(X, a[:, 2], rcond=None)
    return {"pixels": int(len(a)), "signed_median_pct": 100 * float(np.median(a[:, 2])),
            "offset_u_px": float(coef[0]), "offset_v_px": float(coef[1]), "unexplained_pct": 100 * float(coef[2])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=REPO / "bench" / "synthetic_dense" / "mixed_0")
    ap.add_argument("--checkpoint", default=str(REPO / "cider_pipeline" / "weights" / "cider.pt"))
    ap.add_argument("--views", type=int, default=30, help="reference views, spread over the scenes")
    ap.add_argument("--num-depths", type=int, nargs="+", default=[48, 96, 192])
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "depth_bias.json")
    args = ap.parse_args()
    model, _ = load_checkpoint(args.checkpoint)
    model.eval()
    ds = MVSDataset(args.data, num_views=3, crop=None, augment=False)
    res = {"data": str(args.data), "checkpoint": args.checkpoint, "by_num_depths": {}}
    print("| D | pixels | signed median (%) | offset u / v (px) | unexplained (%) |")
    print("|---|---|---|---|---|")
    for D in args.num_depths:
        r = fit(samples(model, ds, args.views, D))
        res["by_num_depths"][D] = r
        print(f"| {D} | {r['pixels']} | {r['signed_median_pct']:+.3f} | {r['offset_u_px']:+.2f} / "
              f"{r['offset_v_px']:+.2f} | {r['unexplained_pct']:+.3f} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
