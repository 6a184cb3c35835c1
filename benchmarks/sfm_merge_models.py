"""What merging an SfM run's models would give: the poses of ``OUT/sfm/models/N`` put into
model 0's frame through a photo each shares with model 0, scored with
``cider eval poses``' pose errors (``evaluate.eval_poses``) against GT cameras.

A measurement, not a pipeline step: the scale between two models comes from the depths, in the
shared photo's camera, of the points both models triangulated from the same keypoints of that
photo (their median ratio); rotation and translation from the shared photo's two poses.  No
bundle adjustment follows.

    python benchmarks/sfm_merge_models.py OUT/sfm/models ../shared/data/dinoSparseRing/dinoSR_par.txt
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap: their PNG libraries clash the other way round)
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cider_pipeline.evaluate import eval_poses  # noqa: E402
from cider_pipeline.geometry import camera_from_colmap  # noqa: E402
from cider_pipeline.io.gtcams import read_gt_cameras  # noqa: E402
from cider_pipeline.utils import import_pycolmap  # noqa: E402


def _points_in_camera(rec, image) -> dict[int, np.ndarray]:
    """{keypoint index: its 3D point in the image's camera frame} of ``image``'s triangulated keypoints."""
    T = image.cam_from_world()
    return {k: T * rec.points3D[p.point3D_id].xyz for k, p in enumerate(image.points2D) if p.has_point3D()}


def into_frame(tgt, src):
    """``src`` moved into ``tgt``'s frame through their shared photo with most shared points; returns
    (the shared photo, the number of points the scale came from), or None without a shared photo."""
    pycolmap = import_pycolmap()
    posed = {im.name: im for im in tgt.images.values() if im.has_pose}
    best = None
    for im in src.images.values():
        if im.has_pose and im.name in posed:
            a, b = _points_in_camera(tgt, posed[im.name]), _points_in_camera(src, im)
            shared = sorted(set(a) & set(b))
            if len(shared) and (best is None or len(shared) > len(best[2])):
                best = (posed[im.name], im, shared, a, b)
    if best is None:
        return None
    ia, ib, shared, a, b = best
    s = float(np.median([a[k][2] / b[k][2] for k in shared]))
    Ta, Tb = ia.cam_from_world(), ib.cam_from_world()
    Ra, Rb = Ta.rotation.matrix(), Tb.rotation.matrix()
    # x_tgt = Ta^-1 (s Tb x_src) = s Ra^T Rb x + Ra^T (s tb - ta)
    sim = pycolmap.Sim3d(s, pycolmap.Rotation3d(Ra.T @ Rb), Ra.T @ (s * Tb.translation - Ta.translation))
    src.transform(sim)
    return ia.name, len(shared)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", type=Path, help="a folder of COLMAP models 0, 1, ... (OUT/sfm/models)")
    ap.add_argument("gt", type=Path, help="GT cameras (as cider eval poses takes them)")
    args = ap.parse_args(argv)
    pycolmap = import_pycolmap()
    recs = [pycolmap.Reconstruction(str(d)) for d in sorted(args.models.iterdir(), key=lambda d: int(d.name))
            if d.is_dir() and d.name.isdigit()]
    merged, cameras, joins = recs[0], {}, []
    for im in merged.images.values():
        if im.has_pose:
            cameras[im.name] = camera_from_colmap(merged.cameras[im.camera_id], im)
    for k, rec in enumerate(recs[1:], 1):
        join = into_frame(merged, rec)
        joins.append({"model": k, "through": None if join is None else join[0],
                      "scale_points": None if join is None else join[1]})
        if join is None:
            continue
        for im in rec.images.values():
            if im.has_pose and im.name not in cameras:
                cameras[im.name] = camera_from_colmap(rec.cameras[im.camera_id], im)
    p = eval_poses(cameras, read_gt_cameras(args.gt))
    print(json.dumps({"models": [r.num_reg_images() for r in recs], "joins": joins, "registered": len(cameras),
                      "rotation_error_deg": p["rotation_error_deg"], "center_error_rel": p["center_error_rel"]}))


if __name__ == "__main__":
    main()
