"""Measuring a reconstruction against ground truth: poses, depth maps, point clouds.

A library (the CLI is cli/main.py); every report is a plain, JSON-ready dict.  The story, one
module per step:

* :mod:`.align`: match estimated cameras to GT cameras by name, align their centres with a robust
  similarity (Sim3) and report the pose errors (:func:`eval_poses`).  The Sim3 brings an SfM
  workspace's depths and cloud into GT units for the other metrics.
* :mod:`.reference`: no benchmark has GT depth, so a sparse reference is triangulated from SIFT
  matches with the GT cameras held fixed (:func:`build_sparse_reference`, :class:`SparseReference`).
* :mod:`.depth`: each depth map sampled at the reference's observations (:func:`eval_depth`), or
  against a dense GT depth map (:func:`eval_depth_dense`).
* :mod:`.cloud`: a cloud's accuracy, completeness, F-score and visual-hull precision
  (:func:`eval_cloud`).
* :mod:`.main`: the entry points of `cider eval poses|depth|cloud` (:func:`main_poses`,
  :func:`main_depth`, :func:`main_cloud`), which chain the above.
"""
from .align import (angle_between_rotations, apply_sim3, eval_poses, is_identity_sim3, match_names,
                    robust_sim3, umeyama_sim3)
from .cloud import HULL_TOLERANCE_PX, eval_cloud, hull_counts
from .depth import DEPTH_THRESHOLDS, eval_depth, eval_depth_dense
from .main import find_gt_images, main_cloud, main_depth, main_poses, workspace_cameras
from .reference import SIFT_OFFSET, SparseReference, build_sparse_reference, fundamental_from_cameras, select_pairs

__all__ = [
    "main_poses", "main_depth", "main_cloud", "find_gt_images", "workspace_cameras",
    "eval_poses", "match_names", "umeyama_sim3", "robust_sim3", "apply_sim3", "angle_between_rotations",
    "is_identity_sim3",
    "SparseReference", "build_sparse_reference", "select_pairs", "fundamental_from_cameras", "SIFT_OFFSET",
    "eval_depth", "eval_depth_dense", "DEPTH_THRESHOLDS",
    "eval_cloud", "hull_counts", "HULL_TOLERANCE_PX",
]
