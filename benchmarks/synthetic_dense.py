"""Dense depth and confidence on held-out synthetic scenes: every pixel with GT depth is scored.

The generator's own held-out scenes (seeds ``[SEED_OFFSET + seed, i]``, never used by `cider
train`, whose training seeds are ``[seed, i]`` and validation ``[seed + 10,000,000, i]``), each
view as the reference with its best ``--num-views - 1`` sources of pair.txt, the whole image,
the network at ``--num-depths`` planes; its 1/4 map against the GT of the same pixels
(``cider_pipeline.train.dataset``).  Per checkpoint: the share of pixels within 1 % (of all
pixels with GT depth: textureless, occluded and unseen ones included), the share with
confidence >= 0.8 and, among those, the share off by 5 % or more; the same split by family
(room, tabletop) and for the pixels no source sees; the signed median relative error of the
pixels within 5 % (the bias of the depth where it is roughly right).

    python benchmarks/synthetic_dense.py --scenes 12 --checkpoints cider=cider_pipeline/weights/cider.pt v2=runs/v2a/best.pt
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cider_pipeline.model.checkpoint import load_checkpoint  # noqa: E402
from cider_pipeline.train.dataset import MVSDataset  # noqa: E402
from cider_pipeline.train.synthetic import SceneConfig, generate_dataset  # noqa: E402

SEED_OFFSET = 20_000_000


def score(model, ds, num_depths: int) -> dict:
    acc: dict = {}
    signed: dict = {}

    def add(key, n_all, within, confident, wrong, s):
        a = acc.setdefault(key, [0, 0, 0, 0])
        for i, x in enumerate((n_all, within, confident, wrong)):
            a[i] += int(x)
        signed.setdefault(key, []).append(s)

    with torch.no_grad():
        for i in range(len(ds)):
            b = ds[i]
            out = model(b["images"][None], b["K"][None], b["R"][None], b["t"][None],
                        b["depth_min"][None], b["depth_max"][None], num_depths)
            d, c = out["depth"][0].double(), out["confidence"][0]
            gt, m = b["depth_gt"].double(), b["mask"] & (b["depth_gt"] > 0)
            srel = (d - gt) / gt.clamp(min=1e-12)
            rel = srel.abs()
            conf = (c >= 0.8) & m
            fam = json.loads((ds.scene_folder(i) / "scene.json").read_text()).get("family", "room")
            for key, sel in (("all", m), (fam, m), ("unseen", m & ~b["visible"])):
                add(key, sel.sum(), ((rel < 0.01) & sel).sum(), (conf & sel).sum(),
                    ((rel >= 0.05) & conf & sel).sum(), srel[sel & (rel < 0.05)])
    return {k: {"pixels": n, "within_1": w / max(n, 1), "confident": c / max(n, 1),
                "confident_wrong": x / max(c, 1),
                "signed_median_within_5": float(torch.cat(signed[k]).median()) if n else None}
            for k, (n, w, c, x) in acc.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", nargs="+", required=True, help="NAME=PATH")
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--family", default="mixed")
    ap.add_argument("--num-depths", type=int, default=192)
    ap.add_argument("--num-views", type=int, default=3)
    ap.add_argument("--data", type=Path, default=REPO / "bench" / "synthetic_dense")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "synthetic_dense.json")
    args = ap.parse_args()
    data = args.data / f"{args.family}_{args.seed}"
    generate_dataset(data, args.scenes, args.seed + SEED_OFFSET, SceneConfig(family=args.family), progress=False)
    ds = MVSDataset(data, num_views=args.num_views, crop=None, augment=False)
    res = {"scenes": args.scenes, "family": args.family, "num_depths": args.num_depths,
           "num_views": args.num_views, "views": len(ds), "checkpoints": {}}
    for spec in args.checkpoints:
        name, path = spec.split("=", 1)
        model, _ = load_checkpoint(path)
        model.eval()
        t = time.time()
        res["checkpoints"][name] = {"path": path, **score(model, ds, args.num_depths),
                                    "seconds": time.time() - t}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1))
    print(f"{args.scenes} held-out {args.family} scenes, {len(ds)} reference views, D = {args.num_depths}, "
          f"N = {args.num_views}")
    print("| weights | pixels | within 1 % | confident (>= 0.8) | confident and >= 5 % off | "
          "room: within 1 % / conf. wrong | tabletop: within 1 % / conf. wrong | unseen: confident | "
          "signed median (%) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, r in res["checkpoints"].items():
        a = r["all"]

        def pair(k):
            return f"{100 * r[k]['within_1']:.1f} / {100 * r[k]['confident_wrong']:.1f}" if k in r else "-"
        unseen = f"{100 * r['unseen']['confident']:.1f}" if "unseen" in r else "-"
        print(f"| {name} | {a['pixels']} | {100 * a['within_1']:.1f} | {100 * a['confident']:.1f} | "
              f"{100 * a['confident_wrong']:.1f} | {pair('room')} | {pair('tabletop')} | {unseen} | "
              f"{100 * a['signed_median_within_5']:+.3f} |")


if __name__ == "__main__":
    main()
