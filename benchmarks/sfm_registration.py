"""SfM registration on the shared sets with GT cameras: images registered, pose errors, time.

For each set: ``cider sfm`` (``sfm.main`` with the given options, ``overwrite``), then
``cider eval poses`` (``evaluate.main_poses``) against the GT cameras.  One JSON line per set
is printed and all of them are written to ``--out``.

    python benchmarks/sfm_registration.py --out bench/sfm_reg/after.json
    python benchmarks/sfm_registration.py --sets templeSparseRing --kw '{"second_pass": false}'
    python benchmarks/sfm_registration.py --sets templeSparseRing \\
        --kw '{"conf": {"features": {"domain_size_pooling": true}}}'    # a preset dict

``--kw`` is a JSON object of ``sfm.main`` keyword arguments (``conf`` may be a preset name or a
dict of sections over the default preset, as :func:`cider_pipeline.sfm.resolve_conf` takes).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cider_pipeline import evaluate, sfm  # noqa: E402
from cider_pipeline.utils import write_json  # noqa: E402

from quality import SETS  # noqa: E402  (the sets and their GT cameras, one list for every benchmark)


def run_set(name: str, data: Path, out: Path, kw: dict) -> dict:
    spec = SETS[name]
    images, gt = data / spec["images"], data / spec["gt"]
    kw = dict(kw)
    conf = kw.pop("conf", "default")
    t = time.perf_counter()
    s = sfm.main(images, out, conf, overwrite=True, progress=False, **kw)
    seconds = time.perf_counter() - t
    p = evaluate.main_poses(out, gt, image_dir=images)
    return {"set": name, "seconds": round(seconds, 2), "registered": s["registered"], "images": s["images"],
            "skipped": [x["name"] for x in s.get("images_skipped", [])],
            "stage_times": s.get("stage_times"), "passes": s.get("passes"),
            "rotation_error_deg": p["rotation_error_deg"], "center_error_rel": p["center_error_rel"]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", nargs="*", default=list(SETS))
    ap.add_argument("--data", type=Path, default=Path("/work/shared/data"))
    ap.add_argument("--out-dir", type=Path, default=REPO / "bench" / "sfm_reg")
    ap.add_argument("--tag", default="run", help="workspaces OUT_DIR/SET/TAG")
    ap.add_argument("--kw", default="{}", help="sfm.main keyword arguments, a JSON object")
    ap.add_argument("--out", type=Path, default=None, help="JSON of all sets")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    kw = json.loads(args.kw)
    results = []
    for name in args.sets:
        r = run_set(name, args.data, args.out_dir / name / args.tag, kw)
        r["kw"] = kw
        results.append(r)
        print(json.dumps(r), flush=True)
    if args.out:
        write_json(args.out, {"results": results})


if __name__ == "__main__":
    main()
