"""How many feature pixels of disparity a view's depth range spans: the planes D needs for about one a pixel.

    python benchmarks/disparity_span.py WS [WS ...]

For each view of each workspace: 25 pixels (a 5 x 5 grid over the image) back-projected at the view's
depth range ends and projected into each of its best 4 sources; the median length of those epipolar
segments at the network's 1/4 feature resolution (inputs fitted to 1600 px), for its widest source.
Prints the median, min and max over the views.
"""
import sys

import numpy as np
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from cider_pipeline import workspace as ws  # noqa: E402
for root in sys.argv[1:]:
    views = ws.load_views(root)
    by = {v.index: v for v in views}
    spans = []
    for v in views:
        c = v.camera; dmin, dmax = c.depth_range
        scale = min(1600 / max(c.width, c.height), 1.0)
        Kinv = np.linalg.inv(c.K)
        # grid of pixels
        us, vs = np.meshgrid(np.linspace(0.1, 0.9, 5) * c.width, np.linspace(0.1, 0.9, 5) * c.height)
        pix = np.stack([us.ravel(), vs.ravel(), np.ones(25)])
        rays = Kinv @ pix
        best = []
        for s, score in v.sources[:4]:
            sc = by[s].camera
            pts = []
            for d in (dmin, dmax):
                Xc = rays * d
                Xw = c.R.T @ (Xc - c.t[:, None])
                p = sc.K @ (sc.R @ Xw + sc.t[:, None]); p = p[:2] / p[2]
                pts.append(p)
            best.append(np.median(np.linalg.norm(pts[0] - pts[1], axis=0)) * scale / 4)
        spans.append(max(best) if best else 0)
    spans = np.array(spans)
    print(root, "w", views[0].camera.width, "feature-px disparity span of the widest of 4 sources: median %.1f  min %.1f max %.1f" % (np.median(spans), spans.min(), spans.max()))
