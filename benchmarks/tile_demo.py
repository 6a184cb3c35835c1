"""One view of a workspace through `cider depth` with a memory budget; prints the summary, wall time, peak RSS.

    python benchmarks/tile_demo.py WS VIEW [--max-size 3072] [--num-depths 192] [--num-views 5] [--max-memory 8G]
"""
import argparse
import json
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from cider_pipeline import depth  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("workspace")
ap.add_argument("view", type=int)
ap.add_argument("--max-size", type=int, default=3072)
ap.add_argument("--num-depths", type=int, default=192)
ap.add_argument("--num-views", type=int, default=5)
ap.add_argument("--max-memory", default=None)
a = ap.parse_args()
t = time.time()
s = depth.main(a.workspace, max_size=a.max_size, num_depths=a.num_depths, num_views=a.num_views,
               views_subset=[a.view], progress=False, overwrite=True, max_memory=a.max_memory)
s["wall"] = time.time() - t
s["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
print(json.dumps(s))
