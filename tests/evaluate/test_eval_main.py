"""The entry points of `cider eval` (cider_pipeline.evaluate.main) on templeSparseRing.

Workspaces are written with the GT cameras, or with the GT cameras in another frame
(``X_gt = s R X + t``); their depth maps and clouds are made from the sparse reference itself,
so every measurement has a known answer.
"""
import json
from pathlib import Path

import numpy as np
import pytest

from cider_pipeline import evaluate
from cider_pipeline import workspace as ws
from cider_pipeline.evaluate.cloud import eval_cloud
from cider_pipeline.evaluate.reference import build_sparse_reference
from cider_pipeline.io import mvsnet
from cider_pipeline.io.gtcams import read_gt_cameras
from cider_pipeline.io.images import write_image
from cider_pipeline.io.pfm import write_pfm
from cider_pipeline.io.ply import read_ply, write_ply
from cider_pipeline.utils import CiderError
from eval_scenes import R_TRUE, S_TRUE, T_TRUE, to_other_frame

TEMPLE = Path(__file__).resolve().parents[2] / "examples" / "templeSparseRing"
GT, IMAGES = TEMPLE / "templeSR_par.txt", TEMPLE / "images"
IDENTITY = (1.0, np.eye(3), np.zeros(3))

pytestmark = pytest.mark.slow  # the reference: SIFT and matching of the 16 temple photos


@pytest.fixture(scope="module")
def temple(tmp_path_factory):
    """The GT cameras and the sparse reference, cached where main_depth / main_cloud are told to look."""
    gt = read_gt_cameras(GT, IMAGES)
    cache = tmp_path_factory.mktemp("reference") / "eval_reference.npz"
    ref = build_sparse_reference({n: IMAGES / n for n in gt}, gt, cache=cache)
    return gt, ref, cache


def write_workspace(root: Path, gt: dict, ref=None, frame=IDENTITY) -> Path:
    """A workspace of the GT views with cameras in the frame ``X_gt = s R X + t``; with ``ref``,
    full-resolution depth maps holding the reference depths (in workspace units) at its pixels."""
    s = frame[0]
    for sub in (ws.IMAGES, ws.CAMS, ws.DEPTH):
        (root / sub).mkdir(parents=True, exist_ok=True)
    names = sorted(gt)
    for i, n in enumerate(names):
        cam = to_other_frame(gt[n], *frame)
        write_image(root / ws.IMAGES / n, np.full((cam.height, cam.width, 3), 128, np.uint8))
        mvsnet.write_cam(root / ws.CAMS / mvsnet.cam_filename(i), cam.extrinsic, cam.K, 0.4 / s, 0.8 / s)
        if ref is not None:
            depth = np.zeros((cam.height, cam.width), np.float32)
            o = ref.obs[n]
            depth[np.floor(o[:, 1]).astype(int), np.floor(o[:, 0]).astype(int)] = o[:, 2] / s
            p = ws.depth_paths(root, i)
            write_pfm(p["depth"], depth)
            mvsnet.write_cam(p["cam"], cam.extrinsic, cam.K, 0.4 / s, 0.8 / s)
    (root / ws.NAMES).write_text("".join(n + "\n" for n in names))
    mvsnet.write_pair(root / ws.PAIR, [[((i + 1) % len(names), 1.0)] for i in range(len(names))])
    return root


def test_main_poses_recovers_the_frame_and_writes_json(tmp_path, temple):
    gt, _, _ = temple
    root = write_workspace(tmp_path / "ws", gt, frame=(S_TRUE, R_TRUE, T_TRUE))
    rep = evaluate.main_poses(root, GT, image_dir=IMAGES, output=tmp_path / "poses.json")
    assert rep["registered"] == rep["total"] == 16 and rep["missing"] == []
    assert rep["sim3"]["scale"] == pytest.approx(S_TRUE, rel=1e-6)
    np.testing.assert_allclose(rep["sim3"]["R"], R_TRUE, atol=1e-6)
    # cam files hold 10 digits, and the angle of a rotation this close to the identity is
    # ill-conditioned (arccos near 1): about 1e-3 degrees is the floor
    assert rep["rotation_error_deg"]["max"] < 0.01 and rep["center_error_rel"]["max"] < 1e-6
    assert json.loads((tmp_path / "poses.json").read_text()) == json.loads(json.dumps(rep))
    with pytest.raises(CiderError, match="neither a workspace nor a COLMAP sparse model"):
        evaluate.main_poses(tmp_path / "nothing", GT, image_dir=IMAGES)


@pytest.mark.parametrize("frame", [IDENTITY, (S_TRUE, R_TRUE, T_TRUE)], ids=["gt-cameras", "sfm-frame"])
def test_main_depth_scores_the_reference_depths_as_exact(tmp_path, temple, frame):
    gt, ref, cache = temple
    root = write_workspace(tmp_path / "ws", gt, ref, frame)
    rep = evaluate.main_depth(root, GT, image_dir=IMAGES, progress=False, reference_cache=cache,
                              output=tmp_path / "depth.json")
    assert rep["aligned"] == (frame is not IDENTITY)
    assert rep["views"] == 16 and rep["missing"] == [] and rep["unmatched"] == []
    assert rep["reference"] == {"points": len(ref.points), "observations": sum(len(o) for o in ref.obs.values())}
    o = rep["overall"]
    assert o["count"] == rep["reference"]["observations"]
    assert o["no_depth"] < 0.01 and o["within_0.5pct"] > 0.99   # two observations may share a pixel
    assert o["median_rel_error"] < 1e-6
    assert (tmp_path / "depth.json").is_file()


def test_main_depth_reads_its_reference_from_the_workspace_records(tmp_path, temple):
    gt, ref, cache = temple
    root = write_workspace(tmp_path / "ws", gt, ref)
    (root / ws.RECORDS).mkdir()
    kept = root / ws.RECORDS / "eval_reference.npz"
    kept.write_bytes(cache.read_bytes())
    rep = evaluate.main_depth(root, GT, image_dir=IMAGES, progress=False)
    assert kept.read_bytes() == cache.read_bytes()   # loaded, not rebuilt and written again
    assert rep["reference"]["points"] == len(ref.points)
    assert rep["overall"]["within_0.5pct"] > 0.99


@pytest.mark.parametrize("frame", [IDENTITY, (S_TRUE, R_TRUE, T_TRUE)], ids=["gt-cameras", "sfm-frame"])
def test_main_cloud_scores_the_reference_cloud_as_exact(tmp_path, temple, frame):
    gt, ref, cache = temple
    root = write_workspace(tmp_path / "ws", gt, frame=frame)
    s, R, t = frame
    write_ply(root / ws.FUSED, (ref.points - t) @ R / s)   # the reference points in the workspace frame
    rep = evaluate.main_cloud(root / ws.FUSED, GT, image_dir=IMAGES, progress=False, reference_cache=cache)
    assert rep["aligned"] == (frame is not IDENTITY)
    assert rep["points"] == rep["reference_points"] == len(ref.points)
    assert rep["threshold"] == pytest.approx(0.005 * rep["scene_size"])
    assert rep["fscore"] == 1.0 and rep["mean_accuracy"] < 1e-5 * rep["scene_size"]
    if frame is not IDENTITY:  # unaligned, the workspace-frame cloud misses the reference
        assert eval_cloud(read_ply(root / ws.FUSED)[0], ref.points, rep["threshold"])["fscore"] == 0.0
    # an explicit threshold replaces the default
    assert evaluate.main_cloud(root / ws.FUSED, GT, image_dir=IMAGES, progress=False, reference_cache=cache,
                               threshold=0.01)["threshold"] == 0.01


def test_main_cloud_needs_masks_named_by_image_index(tmp_path, temple):
    gt, ref, cache = temple
    root = write_workspace(tmp_path / "ws", gt)
    write_ply(root / ws.FUSED, ref.points)
    masks = tmp_path / "masks"
    masks.mkdir()
    write_image(masks / "001.png", np.full((480, 640, 3), 255, np.uint8))
    with pytest.raises(CiderError, match="no mask matches a GT camera"):   # the temple's names are not indices
        evaluate.main_cloud(root / ws.FUSED, GT, image_dir=IMAGES, mask_dir=masks, progress=False,
                            reference_cache=cache)
    with pytest.raises(CiderError, match="no such point cloud"):
        evaluate.main_cloud(root / "missing.ply", GT, image_dir=IMAGES, progress=False, reference_cache=cache)
