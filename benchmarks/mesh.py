"""How closely `cider mesh` keeps to the fused cloud, per setting, and what mesh and report cost.

For a workspace with a ``fused.ply`` (e.g. the DTU scan's, whose world unit is the millimetre),
each variant of the mesh settings is run through ``cider_pipeline.mesh.main`` on a scratch
workspace beside the output (the cloud linked in, nothing of the source workspace changed), and
measured:

* **vertices within T of the cloud**: the share of the mesh's vertices whose nearest cloud point
  is at most ``--threshold`` T away (issue 23's target on DTU: >= 95 % within 1 mm), with the
  median and 95th percentile of that distance;
* **cloud covered**: the share of the cloud's points within T of the mesh's surface (open3d's
  exact point-to-triangle distance), so that a setting that trims the surface away cannot look
  good on the first figure alone;
* vertices, triangles, and the mesh stage's time and peak memory (its record's ``run``).

``--report`` also writes the report of a copy of the workspace (with the default mesh) and gives
its time.  Prints a table, writes JSON.

    python benchmarks/mesh.py bench/dtu_scan37/cider --threshold 1 --json bench/mesh_dtu.json \\
        --variant default --variant trim=0.05 --variant depth=11
    python benchmarks/mesh.py bench/temple/cider --report --json bench/mesh_temple.json
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import open3d as o3d  # noqa: E402

from cider_pipeline import mesh, report  # noqa: E402
from cider_pipeline import workspace as ws  # noqa: E402


def parse_variant(text: str) -> tuple[str, str, dict]:
    """``"fast"`` / ``"trim=0.05,depth=9"`` / ``"high:trim=0.05"`` -> (label, preset, overrides)."""
    if ":" in text:
        preset, rest = text.split(":", 1)
    elif "=" in text:
        preset, rest = "default", text
    else:
        preset, rest = text, ""
    overrides = {}
    for part in filter(None, rest.split(",")):
        key, value = part.split("=")
        overrides[key] = None if value == "none" else (int(value) if key in ("depth", "max_triangles") else float(value))
    return text, preset, overrides


def measure(workspace: Path, scratch: Path, preset: str, overrides: dict, threshold: float,
            points: np.ndarray) -> dict:
    if scratch.exists():
        shutil.rmtree(scratch)
    scratch.mkdir(parents=True)
    os.link(workspace / ws.FUSED, scratch / ws.FUSED)  # the same file: meshing reads it only
    t = time.perf_counter()
    summary = mesh.main(scratch, preset, progress=False, **overrides)
    seconds = time.perf_counter() - t
    m = o3d.io.read_triangle_mesh(str(scratch / "mesh.ply"))
    vertices = np.asarray(m.vertices)
    dist = mesh.nearest(points, vertices)[1]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    to_surface = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    run = ws.read_record(scratch, "mesh").get("run", {})
    return {"preset": preset, "overrides": overrides, "settings": summary["settings"],
            "vertices": len(vertices), "triangles": len(m.triangles),
            "within": float(np.mean(dist <= threshold)), "median": float(np.median(dist)),
            "p95": float(np.percentile(dist, 95)), "covered": float(np.mean(to_surface <= threshold)),
            "seconds": round(seconds, 2), "peak_rss_mib": run.get("peak_rss_mib")}


def time_report(workspace: Path, scratch: Path) -> dict:
    """The report of a copy of ``workspace`` meshed with the defaults: its time and size."""
    copy = scratch / "report"
    if copy.exists():
        shutil.rmtree(copy)
    shutil.copytree(workspace, copy, ignore=shutil.ignore_patterns("mesh.*", "report.html", ".cider.lock"))
    for name in ("mesh.json", "report.json"):
        (copy / ws.RECORDS / name).unlink(missing_ok=True)
    t = time.perf_counter()
    mesh.main(copy, progress=False)
    mesh_s = time.perf_counter() - t
    t = time.perf_counter()
    r = report.main(copy, progress=False)
    return {"mesh_s": round(mesh_s, 2), "report_s": round(time.perf_counter() - t, 2), "bytes": r["bytes"],
            "views": r["views"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--variant", action="append", default=None,
                    help="'default', 'fast', 'trim=0.05,depth=9', 'high:trim=0.05' (repeatable; default: default)")
    ap.add_argument("--threshold", type=float, default=1.0, help="distance in the world's unit (DTU: mm)")
    ap.add_argument("--report", action="store_true", help="also time `cider report` (a copy of the workspace)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    points = mesh.read_cloud(args.workspace / ws.FUSED)[0].astype(np.float64)
    spacing = mesh.median_spacing(points)
    print(f"{args.workspace}: {len(points):,} points, median spacing {spacing:.3g}", flush=True)
    results = {"workspace": str(args.workspace), "threshold": args.threshold, "points": len(points),
               "median_spacing": spacing, "variants": {}}
    parent = args.json.parent if args.json else Path("bench")
    parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="cider-mesh-", dir=parent) as tmp:
        for text in args.variant or ["default"]:
            label, preset, overrides = parse_variant(text)
            r = measure(args.workspace, Path(tmp) / "mesh", preset, overrides, args.threshold, points)
            results["variants"][label] = r
            print(f"{label}: {r['within']:.1%} of {r['vertices']:,} vertices within {args.threshold:g}, "
                  f"{r['covered']:.1%} of the cloud covered ({r['seconds']:.1f} s)", flush=True)
        if args.report:
            results["report"] = time_report(args.workspace, Path(tmp))
    t = args.threshold
    print(f"\n| variant | vertices | triangles | vertices within {t:g} | median | 95th pct | cloud within {t:g} "
          "of the mesh | time | peak |")
    print("|---|---|---|---|---|---|---|---|---|")
    for label, r in results["variants"].items():
        print(f"| {label} | {r['vertices']:,} | {r['triangles']:,} | {r['within']:.1%} | {r['median']:.3g} | "
              f"{r['p95']:.3g} | {r['covered']:.1%} | {r['seconds']:.1f} s | {r['peak_rss_mib'] or 0:,.0f} MiB |")
    if "report" in results:
        r = results["report"]
        print(f"\nmesh (defaults) {r['mesh_s']:.1f} s + report {r['report_s']:.1f} s "
              f"({r['bytes'] / 1e6:.1f} MB, {r['views']} views)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
