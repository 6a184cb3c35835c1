"""The entry points of `cider eval`: poses, depth maps and a fused cloud against GT cameras.

Each reads the GT cameras, aligns the workspace's cameras to them (:func:`eval_poses`; the
identity for a workspace made with the GT cameras), builds or loads the sparse reference where
it needs one (cached in the workspace's ``records/eval_reference.npz``), measures, and returns
the report (also written as JSON with ``output``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import workspace as ws
from ..geometry import Camera
from ..io.gtcams import read_colmap_cameras, read_dtu_masks, read_gt_cameras
from ..io.ply import read_ply
from ..utils import CiderError, write_json
from .align import apply_sim3, eval_poses, is_identity_sim3
from .cloud import eval_cloud
from .depth import eval_depth
from .reference import build_sparse_reference


def find_gt_images(gt_path, names, image_dir=None) -> dict[str, Path]:
    """The GT photos ``{name: path}``: in ``image_dir``, else beside the camera file or in an
    ``images/`` folder next to it or its folder (the layouts of the benchmark sets, e.g.
    examples/templeSparseRing)."""
    gt_path = Path(gt_path)
    base = gt_path if gt_path.is_dir() else gt_path.parent
    dirs = [Path(image_dir)] if image_dir is not None else [base, base / "images", base.parent / "images",
                                                            base.parent]
    for d in dirs:
        if d.is_dir():
            found = {n: d / n for n in names if (d / n).is_file()}
            if len(found) >= 3:
                return found
    raise CiderError(f"{gt_path}: cannot find the GT cameras' images (looked in "
                     f"{', '.join(str(d) for d in dirs)}); pass --images DIR")


def workspace_cameras(path) -> dict[str, Camera]:
    """``{name: Camera}`` of a workspace (its cams/) or of a COLMAP sparse model folder."""
    path = Path(path)
    if (path / ws.CAMS).is_dir() and (path / ws.PAIR).exists():
        return {v.name: v.camera for v in ws.load_views(path)}
    for sub in (path, path / "sparse", path / "sparse" / "0"):
        if sub.is_dir() and any((sub / f).exists() for f in ("cameras.bin", "cameras.txt")):
            return read_colmap_cameras(sub)
    raise CiderError(f"{path}: neither a workspace nor a COLMAP sparse model")


def main_poses(sparse, gt, *, image_dir=None, output=None) -> dict:
    """`cider eval poses`: pose errors of a workspace or sparse model against GT cameras."""
    rep = eval_poses(workspace_cameras(sparse), read_gt_cameras(gt, image_dir))
    if output:
        write_json(output, rep)
    return rep


def _reference(workspace, gt_path, gt, image_dir, progress, cache=None):
    images = find_gt_images(gt_path, list(gt), image_dir)
    cache = Path(cache) if cache is not None else Path(workspace) / ws.RECORDS / "eval_reference.npz"
    return build_sparse_reference(images, gt, cache=cache, progress=progress)


def _alignment(workspace, gt) -> dict | None:
    """The Sim3 from the workspace's frame to GT's, or None when the workspace uses GT cameras."""
    rep = eval_poses(workspace_cameras(workspace), gt)
    return None if is_identity_sim3(rep) else rep


def main_depth(workspace, gt_path, *, image_dir=None, min_confidence=None, output=None,
               progress=True, reference_cache=None) -> dict:
    """`cider eval depth`: a workspace's depth maps against the sparse GT-camera reference."""
    gt = read_gt_cameras(gt_path, image_dir)
    ref = _reference(workspace, gt_path, gt, image_dir, progress, reference_cache)
    align = _alignment(workspace, gt)
    rep = eval_depth(workspace, ref, sim3=align, min_confidence=min_confidence)
    rep["aligned"] = align is not None
    rep["reference"] = {"points": int(len(ref.points)), "observations": int(sum(len(o) for o in ref.obs.values()))}
    if output:
        write_json(output, rep)
    return rep


def main_cloud(ply, gt_path, *, workspace=None, image_dir=None, mask_dir=None, threshold=None,
               output=None, progress=True, reference_cache=None) -> dict:
    """`cider eval cloud`: a fused cloud against the sparse GT reference (and DTU masks).

    The cloud is brought into the GT frame by the Sim3 of its workspace's cameras (the PLY's
    folder unless ``workspace`` is given).  ``threshold`` defaults to 0.5 % of the scene size
    (the median distance of the GT camera centres to their centroid).
    """
    ply = Path(ply)
    if not ply.is_file():
        raise CiderError(f"{ply}: no such point cloud")
    workspace = Path(workspace) if workspace is not None else ply.parent
    gt = read_gt_cameras(gt_path, image_dir)
    pts, _, _ = read_ply(ply)
    align = _alignment(workspace, gt)
    if align is not None:
        pts = apply_sim3((align["sim3"]["scale"], np.asarray(align["sim3"]["R"]), np.asarray(align["sim3"]["t"])), pts)
    ref = _reference(workspace, gt_path, gt, image_dir, progress, reference_cache)
    centres = np.array([c.center for c in gt.values()])
    scene = float(np.median(np.linalg.norm(centres - centres.mean(0), axis=1)))
    thr = threshold if threshold is not None else 0.005 * scene
    masks_and_cams = None
    if mask_dir is not None:
        masks = read_dtu_masks(mask_dir)
        masks_and_cams = [(cam, masks[int(Path(n).stem)]) for n, cam in gt.items()
                          if Path(n).stem.isdigit() and int(Path(n).stem) in masks]
        if not masks_and_cams:
            raise CiderError(f"{mask_dir}: no mask matches a GT camera (expected NNN.png by image index)")
    rep = eval_cloud(pts, ref.points, thr, masks_and_cams)
    rep.update({"points": int(len(pts)), "reference_points": int(len(ref.points)), "threshold": thr,
                "scene_size": scene, "aligned": align is not None})
    if output:
        write_json(output, rep)
    return rep
