"""Where DTU's visual-hull precision is lost: how far outside the object masks the fused points lie.

For a DTU workspace with depth maps (e.g. bench/quality/dtu_scan37/cider from benchmarks/quality.py):

1. the fused cloud's visual-hull precision (inside the mask in every view it projects into) against masks
   dilated by r pixels: if most of the loss disappears at a few pixels, the lost points are a halo at the
   silhouettes (edge fattening of 1/4-resolution depth, or table right beside the object), not floaters;
2. the same fusion with extra per-pixel filters, to see whether cheap filtering recovers the precision:
   a texture filter (local grey-level std at the depth map's resolution) and a depth-edge filter (the
   relative depth range in a window);
3. fusion with the object masks (`cider fuse --masks`): the old nearest-neighbour downsampling of the
   masks against :func:`cider_pipeline.raster.read_mask` (a depth pixel only when its whole footprint is object);
4. with ``--reference`` (the sparse reference of benchmarks/quality.py, SfM points triangulated with the GT
   cameras): the same test on those points that lie on the object (inside the masks in most views), the
   ceiling that accurate points reach against these masks.

    python benchmarks/hull_halo.py bench/quality/dtu_scan37/cider --reference bench/quality/dtu_scan37/reference.npz \
        --out bench/hull_halo.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cider_pipeline import fuse  # noqa: E402
from cider_pipeline import raster  # noqa: E402
from cider_pipeline import workspace as ws  # noqa: E402
from cider_pipeline.evaluate import hull_counts  # noqa: E402
from cider_pipeline.geometry import camera_from_mvsnet  # noqa: E402
from cider_pipeline.io import mvsnet  # noqa: E402
from cider_pipeline.io.gtcams import read_dtu_masks, read_gt_cameras  # noqa: E402
from cider_pipeline.io.images import read_image  # noqa: E402
from cider_pipeline.io.pfm import read_pfm  # noqa: E402

DTU = REPO.parent / "shared" / "data" / "dtu_scan37"


def hull(points, gt, masks, dilate: int = 0) -> dict:
    mc = []
    for name, cam in gt.items():
        m = masks[int(Path(name).stem)].astype(np.uint8)
        if dilate:
            m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate + 1, 2 * dilate + 1)))
        mc.append((cam, m.astype(bool)))
    n_img, n_mask = hull_counts(points, mc)
    return {"hull_precision": float(np.mean(n_mask == n_img)),
            "hull_precision_majority": float(np.mean(2 * n_mask > n_img))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--reference", type=Path, default=None, help="quality.py's reference.npz of the set")
    args = ap.parse_args(argv)
    gt = read_gt_cameras(DTU / "cameras.npz", DTU / "images")
    masks = read_dtu_masks(DTU / "mask")
    root = args.workspace
    views = ws.load_views(root)
    pos = {v.index: i for i, v in enumerate(views)}
    depths, confs, cams, cols, srcs, mask_near, mask_whole = [], [], [], [], [], [], []
    for v in views:
        p = ws.depth_paths(root, v.index)
        d, c = read_pfm(p["depth"]), read_pfm(p["conf"])
        E, K, rng = mvsnet.read_cam(p["cam"])
        cam = camera_from_mvsnet(E, K, d.shape[1], d.shape[0], name=v.name, depth_range=rng)
        depths.append(d)
        confs.append(c)
        cams.append(cam)
        cols.append(raster.colors_at_depth_resolution(read_image(v.image_path), v.camera, cam))
        srcs.append([pos[s] for s, _ in v.sources if s in pos][:fuse.confs["default"]["num_sources"]])
        m = masks[int(Path(v.name).stem)].astype(np.uint8)
        mask_near.append(cv2.resize(m, (d.shape[1], d.shape[0]), interpolation=cv2.INTER_NEAREST) > 0)
        mask_whole.append(raster.read_mask(DTU / "mask" / f"{int(Path(v.name).stem):03d}.png", v.camera, cam))

    def fused(masks_=None):
        return fuse.fuse_views(depths, confs, cams, cols, srcs, masks=masks_).points

    base = fused()
    rows = [{"filter": "none", "dilate_px": r, "points": len(base), **hull(base, gt, masks, r)}
            for r in (0, 1, 2, 4, 8, 16, 32)]
    for win, t in ((5, 2.0), (5, 4.0), (5, 8.0)):
        tm = []
        for c in cols:
            g = cv2.cvtColor(c, cv2.COLOR_RGB2GRAY).astype(np.float32)
            m, m2 = cv2.blur(g, (win, win)), cv2.blur(g * g, (win, win))
            tm.append(np.sqrt(np.maximum(m2 - m * m, 0)) >= t)
        P = fused(tm)
        rows.append({"filter": f"texture std >= {t} ({win}x{win})", "dilate_px": 0, "points": len(P),
                     **hull(P, gt, masks)})
    for win, t in ((3, 0.02), (5, 0.02), (7, 0.03)):
        tm = []
        k = np.ones((win, win), np.uint8)
        for d in depths:
            mx = cv2.dilate(np.where(d > 0, d, 0).astype(np.float32), k)
            mn = -cv2.dilate(-np.where(d > 0, d, 1e9).astype(np.float32), k)
            tm.append((mx - mn) / np.maximum(d, 1e-6) < t)
        P = fused(tm)
        rows.append({"filter": f"depth range < {t} ({win}x{win})", "dilate_px": 0, "points": len(P),
                     **hull(P, gt, masks)})
    for label, ml in (("fused with the masks, nearest downsampling", mask_near),
                      ("fused with the masks, whole footprint (raster.read_mask)", mask_whole)):
        P = fused(ml)
        rows += [{"filter": label, "dilate_px": r, "points": len(P), **hull(P, gt, masks, r)} for r in (0, 1, 2)]
    if args.reference is not None:
        P = np.load(args.reference)["points"]
        n_img, n_mask = hull_counts(P, [(cam, masks[int(Path(n).stem)]) for n, cam in gt.items()])
        P = P[2 * n_mask > n_img]
        rows += [{"filter": "reference SfM points on the object (GT cameras)", "dilate_px": r, "points": len(P),
                  **hull(P, gt, masks, r)} for r in (0, 1, 2)]
    print("| filter | masks dilated (px) | points | hull precision | majority of views |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['filter']} | {r['dilate_px']} | {r['points']} | {100 * r['hull_precision']:.1f} | "
              f"{100 * r['hull_precision_majority']:.1f} |")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"workspace": str(root), "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
