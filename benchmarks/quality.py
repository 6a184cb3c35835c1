"""Quality on the real photo sets with GT cameras: poses of our SfM, depth and clouds per method.

For each set in ../shared/data with GT cameras:
  1. our SfM on the photos, scored by `cider eval poses` against the GT cameras;
  2. a workspace from the GT cameras (`cider sfm --cameras`), then for each depth method:
     depth maps, fusion, `cider eval depth` and `cider eval cloud` (DTU: with its masks).
Prints one table (set x method x metrics) and writes everything as JSON.

    python benchmarks/quality.py --out bench/quality            # every set, both methods
    python benchmarks/quality.py --sets templeSparseRing --methods planesweep --max-size 640
    python benchmarks/quality.py --methods cider-adapt --num-depths 96   # `cider adapt` first
    python benchmarks/quality.py --methods cider --resolution full --tag full --skip-sfm

Methods: ``planesweep``, ``cider`` (the given or packaged weights), ``cider-adapt`` (`cider adapt`
on the workspace first, all loss terms), ``cider-adapt-photo`` (adapt without the keypoint term:
no SfM points used, photometric and smoothness only).
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cider_pipeline import adapt, depth, evaluate, fuse, sfm  # noqa: E402
from cider_pipeline.utils import write_json  # noqa: E402

DATA = REPO.parent / "shared" / "data"

SETS = {
    "templeSparseRing": {"images": "templeSparseRing", "gt": "templeSparseRing/templeSR_par.txt"},
    "dinoSparseRing": {"images": "dinoSparseRing", "gt": "dinoSparseRing/dinoSR_par.txt"},
    "dtu_scan37": {"images": "dtu_scan37/images", "gt": "dtu_scan37/cameras.npz", "masks": "dtu_scan37/mask",
                   "recall_at": (0.5, 1.0)},  # mm: the share of reference points with a cloud point that near
    "fountain-P11": {"images": "fountain-P11/images", "gt": "fountain-P11/gt_dense_cameras"},
}


def run_set(name: str, spec: dict, out: Path, methods, args) -> dict:
    images, gt = DATA / spec["images"], DATA / spec["gt"]
    masks = DATA / spec["masks"] if "masks" in spec else None
    res: dict = {"set": name}
    if not args.skip_sfm:
        t = time.time()
        s = sfm.main(images, out / "sfm", args.sfm_preset, progress=False)
        res["sfm"] = {"seconds": time.time() - t, "registered": s.get("registered"), "images": s.get("images"),
                      "stage_times": s.get("stage_times")}
        p = evaluate.main_poses(out / "sfm", gt, image_dir=images)
        res["poses"] = {k: p[k] for k in ("registered", "total", "rotation_error_deg", "center_error",
                                          "center_error_rel", "scene_size")}
    gt_ws = out / "gt"
    sfm.main(images, gt_ws, args.sfm_preset, cameras=gt, progress=False)
    res["methods"] = {}
    for m in methods:
        key = f"{m}-{args.tag}" if args.tag else m
        ws = out / key
        if not ws.exists():
            shutil.copytree(gt_ws, ws, ignore=shutil.ignore_patterns("depth", "stereo", "fused.ply", "sfm"))
        adapted = None
        if m.startswith("cider-adapt"):
            t = time.time()
            adapted = adapt.main(ws, args.adapt_preset, checkpoint=args.checkpoint, progress=False,
                                 ema=args.adapt_ema, sparse_weight=0.0 if m == "cider-adapt-photo" else None)
            adapted["wall_seconds"] = time.time() - t
        t = time.time()
        ck = None if adapted is not None and not adapted["kept_original"] else args.checkpoint
        d = depth.main(ws, "default", method="cider" if m.startswith("cider") else m, checkpoint=ck, max_size=args.max_size,
                       num_depths=args.num_depths, num_views=args.num_views,
                       min_source_score=args.min_source_score, resolution=args.resolution, progress=False)
        t_depth = time.time() - t
        t = time.time()
        f = fuse.main(ws, min_source_score=args.min_source_score, progress=False)
        t_fuse = time.time() - t
        ref = out / "reference.npz"  # one sparse reference per set, shared by the methods
        de = evaluate.main_depth(ws, gt, image_dir=images, progress=False, reference_cache=ref)
        cl = evaluate.main_cloud(ws / "fused.ply", gt, workspace=ws, image_dir=images, mask_dir=masks,
                                 progress=False, reference_cache=ref)
        recall_at = {}
        for thr in spec.get("recall_at", ()):
            r_thr = evaluate.main_cloud(ws / "fused.ply", gt, workspace=ws, image_dir=images, threshold=thr,
                                        progress=False, reference_cache=ref)
            recall_at[str(thr)] = r_thr["recall"]
        cloud_keys = ("precision", "recall", "fscore", "mean_accuracy", "mean_completeness", "hull_precision",
                      "silhouette_consistency", "silhouette_points",
                      "hull_precision_tol", "hull_tolerance_px", "threshold", "points")
        masked = None
        if masks is not None:  # the same depth maps fused with the object masks (`cider fuse --masks`)
            fm = fuse.main(ws, output=ws / "fused_masked.ply", masks=masks, min_source_score=args.min_source_score,
                           overwrite=True, progress=False)
            cm = evaluate.main_cloud(ws / "fused_masked.ply", gt, workspace=ws, image_dir=images, mask_dir=masks,
                                     progress=False, reference_cache=ref)
            masked = {"fused_points": fm.get("num_points"), **{k: cm.get(k) for k in cloud_keys}}
        res["methods"][key] = {"depth_seconds": t_depth, "fuse_seconds": t_fuse, "recall_at": recall_at,
                               "resolution": d.get("resolution"), "depth_views_computed": d.get("computed"), "views": d["views"], "random_weights": d["random_weights"],
                             "fused_points": f.get("num_points"), "depth": de["overall"],
                               "cloud": {k: cl.get(k) for k in cloud_keys}, "checkpoint": args.checkpoint}
        if masked is not None:
            res["methods"][key]["cloud_masked"] = masked
        if adapted is not None:
            res["methods"][key]["adapt"] = adapted
    return res


def table(results: list[dict]) -> str:
    head = ("set", "method", "w/in 0.5%", "w/in 1%", "w/in 2%", "med rel", "signed", "no depth", "points",
            "F-score", "hull prec", "hull 2px", "masked hull", "masked 2px", "depth s")
    rows = [head]
    for r in results:
        for m, v in r["methods"].items():
            d, c = v["depth"], v["cloud"]
            cm = v.get("cloud_masked", {})

            def pct(x):
                return "-" if x is None else f"{100 * x:.1f}"

            def pct3(x):
                return "-" if x is None else f"{100 * x:+.3f}"
            rows.append((r["set"], m, pct(d["within_0.5pct"]), pct(d["within_1pct"]), pct(d["within_2pct"]),
                         pct(d["median_rel_error"]), pct3(d.get("median_signed_rel_error")), pct(d["no_depth"]), str(v["fused_points"]),
                         pct(c["fscore"]), pct(c["hull_precision"]), pct(c.get("hull_precision_tol")),
                         pct(cm.get("hull_precision")), pct(cm.get("hull_precision_tol")), f"{v['depth_seconds']:.0f}"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    lines = ["| " + " | ".join(x.ljust(w) for x, w in zip(row, widths)) + " |" for row in rows]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    poses = ["", "| set | registered | rot. median (deg) | rot. max | centre median (rel) | centre max (rel) | sfm s |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        if "poses" in r:
            p = r["poses"]
            poses.append(f"| {r['set']} | {p['registered']}/{p['total']} | {p['rotation_error_deg']['median']:.3f} | "
                         f"{p['rotation_error_deg']['max']:.3f} | {100 * p['center_error_rel']['median']:.2f} % | "
                         f"{100 * p['center_error_rel']['max']:.2f} % | {r['sfm']['seconds']:.0f} |")
    return "\n".join(lines + (poses if len(poses) > 3 else []))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "quality")
    ap.add_argument("--sets", nargs="*", default=list(SETS))
    ap.add_argument("--methods", nargs="*", default=["cider", "planesweep"])
    ap.add_argument("--sfm-preset", default="default")
    ap.add_argument("--skip-sfm", action="store_true", help="Skip the pose check of our SfM.")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--max-size", type=int, default=None)
    ap.add_argument("--num-depths", type=int, default=None)
    ap.add_argument("--num-views", type=int, default=None)
    ap.add_argument("--resolution", default=None, help="`cider depth --resolution` (quarter, half, full).")
    ap.add_argument("--min-source-score", type=float, default=None,
                    help="`cider depth` and `cider fuse --min-source-score` (default: theirs, 0.05).")
    ap.add_argument("--adapt-preset", default="default", help="`cider adapt` preset for cider-adapt*.")
    ap.add_argument("--adapt-ema", type=float, default=None, help="`cider adapt --ema` for cider-adapt*.")
    ap.add_argument("--tag", default=None, help="Name the results METHOD-TAG (workspace OUT/SET/METHOD-TAG), "
                                                "e.g. to measure another --checkpoint beside the shipped one.")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    results = []
    previous = {}
    if (args.out / "quality.json").exists():  # merge with earlier runs (other methods or sets)
        for r in json.loads((args.out / "quality.json").read_text())["results"]:
            previous[r["set"]] = r
    for name in args.sets:
        if name not in SETS:
            ap.error(f"unknown set {name} (choose from {', '.join(SETS)})")
        if not (DATA / SETS[name]["gt"]).exists():
            print(f"skipping {name}: not in {DATA}")
            continue
        t = time.time()
        r = run_set(name, SETS[name], args.out / name, args.methods, args)
        if name in previous:
            merged = previous.pop(name)
            for k, v in r["methods"].items():  # depth maps that were up to date keep their measured time
                old = merged["methods"].get(k, {})
                if v.get("depth_views_computed") == 0 and "depth_seconds" in old:
                    v["depth_seconds"] = old["depth_seconds"]
                    v["depth_views_computed"] = old.get("depth_views_computed")
            merged["methods"].update(r["methods"])
            merged.update({k: v for k, v in r.items() if k != "methods"})
            r = merged
        results.append(r)
        print(f"{name}: done in {time.time() - t:.0f} s", flush=True)
    results += list(previous.values())
    text = table(results)
    print(text)
    write_json(args.out / "quality.json", {"args": {k: str(v) for k, v in vars(args).items()},
                                           "results": results})
    (args.out / "quality.md").write_text(text + "\n")


if __name__ == "__main__":
    main()
