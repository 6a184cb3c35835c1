"""The free-space check of fusion (cider_pipeline/fuse/consistency.py, step 5) on a workspace with depth maps:
its margin and number of views against the paper's rules alone and the normal check.

Each variant is fused with `fuse.main` into WS/fused_fs_<variant>.ply (the workspace's fused.ply is left alone)
and measured by `cider eval cloud` (threshold 0.5 % of the scene size; with the DTU masks: the visual-hull
precision and the silhouette consistency, and the share of reference points within 0.5 and 1 mm):

    python benchmarks/free_space.py bench/quality/dtu_scan37/cider-base --set dtu_scan37 \\
        --reference bench/quality/dtu_scan37/reference.npz --out bench/free_space_dtu.json
    python benchmarks/free_space.py bench/quality/templeSparseRing/cider-base --set templeSparseRing \\
        --reference bench/quality/templeSparseRing/reference.npz --out bench/free_space_temple.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cider_pipeline import evaluate, fuse  # noqa: E402

DATA = REPO.parent / "shared" / "data"
SETS = {  # images, GT cameras, masks, recall at (GT units)
    "templeSparseRing": ("templeSparseRing", "templeSparseRing/templeSR_par.txt", None, ()),
    "dtu_scan37": ("dtu_scan37/images", "dtu_scan37/cameras.npz", "dtu_scan37/mask", (0.5, 1.0)),
    "fountain-P11": ("fountain-P11/images", "fountain-P11/gt_dense_cameras", None, ()),
}
#: name -> (preset, overrides)
VARIANTS = {
    "paper": ("paper", {}),
    "default": ("default", {}),
    "margin_0.005": ("default", {"free_space_margin": 0.005}),
    "margin_0.01": ("default", {"free_space_margin": 0.01}),
    "views_1": ("default", {"free_space_views": 1}),
    "views_3": ("default", {"free_space_views": 3}),
    "normals": ("normals", {}),
    "normals_alone": ("normals", {"free_space_margin": 0}),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--set", required=True, choices=sorted(SETS))
    ap.add_argument("--reference", type=Path, default=None, help="quality.py's reference.npz of the set")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--data", type=Path, default=DATA, help="the shared data folder (default: %(default)s)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    images, gt, masks, recall_at = SETS[args.set]
    images, gt, masks = args.data / images, args.data / gt, (args.data / masks if masks else None)
    rows = []
    for name in args.variants:
        preset, over = VARIANTS[name]
        ply = args.workspace / f"fused_fs_{name}.ply"
        t = time.time()
        f = fuse.main(args.workspace, preset, output=ply, overwrite=True, progress=False, **over)
        seconds = time.time() - t
        kw = dict(workspace=args.workspace, image_dir=images, progress=False, reference_cache=args.reference)
        c = evaluate.main_cloud(ply, gt, mask_dir=masks, **kw)
        row = {"variant": name, "preset": preset, "overrides": over, "settings": f["settings"],
               "points": f["num_points"], "free_space_dropped": f["free_space_dropped"], "fuse_seconds": seconds,
               **{k: c.get(k) for k in ("precision", "recall", "fscore", "hull_precision", "hull_precision_tol",
                                        "silhouette_consistency", "silhouette_points")},
               "recall_at": {str(thr): evaluate.main_cloud(ply, gt, threshold=thr, **kw)["recall"] for thr in recall_at}}
        rows.append(row)
        print(json.dumps(row), flush=True)
    pct = lambda x: "-" if x is None else f"{100 * x:.1f}"  # noqa: E731
    print("| variant | points | dropped | P / R / F | hull precision (2 px) | silhouette consistency | "
          "reference points within " + " / ".join(str(t) for t in recall_at) + " | fuse s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['variant']} | {r['points']:,} | {r['free_space_dropped'] or 0:,} | {pct(r['precision'])} / "
              f"{pct(r['recall'])} / {pct(r['fscore'])} | {pct(r['hull_precision'])} ({pct(r['hull_precision_tol'])}) "
              f"| {pct(r['silhouette_consistency'])} | {' / '.join(pct(v) for v in r['recall_at'].values()) or '-'} "
              f"| {r['fuse_seconds']:.1f} |")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"workspace": str(args.workspace), "set": args.set, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
