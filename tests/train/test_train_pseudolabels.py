"""Pseudo-labels from a workspace's depth maps: the forward-backward check, the block reduction and the
scene, on analytic planes."""
import json

import numpy as np
import pytest

from cider_pipeline import workspace as ws
from cider_pipeline.geometry import Camera
from cider_pipeline.io import mvsnet
from cider_pipeline.io.images import write_image
from cider_pipeline.io.pfm import read_pfm, write_pfm
from cider_pipeline.train import pseudolabels as pl
from cider_pipeline.train.dataset import MVSDataset
from cider_pipeline.utils import CiderError

W, H, F, Z = 64, 64, 60.0, 5.0


def _cam(cx: float, w: int = W, h: int = H) -> Camera:
    """Looking down +z from (cx, 0, 0): a fronto-parallel plane z = Z is at depth Z everywhere."""
    K = np.array([[F, 0, w / 2], [0, F, h / 2], [0, 0, 1.0]])
    return Camera(K, np.eye(3), np.array([-cx, 0.0, 0.0]), w, h, depth_range=(4.0, 6.0))


def _plane(w: int = W, h: int = H) -> np.ndarray:
    return np.full((h, w), Z, np.float32)


def test_consistent_count_on_a_plane_is_the_overlap():
    ref, src = _cam(0.0), _cam(0.5)  # the source sees the plane shifted by F * 0.5 / Z = 6 px
    count = pl.consistent_count(_plane(), ref, [(_plane(), src)])
    u = np.arange(W) + 0.5
    inside = (u - 6.0 >= 0) & (u - 6.0 < W)  # where the pixel's point projects into the source
    assert (count == inside[None, :].astype(np.int32)).all()


def test_consistent_count_rejects_a_source_that_disagrees():
    ref, src = _cam(0.0), _cam(0.5)
    off = _plane()
    off[:, 20:40] *= 1.02  # 2 % too far in the source's columns 20..39
    count = pl.consistent_count(_plane(), ref, [(off, src), (_plane(), _cam(-0.5))])
    u = np.arange(W) + 0.5
    hits_off = (u - 6.0 >= 20) & (u - 6.0 < 40)  # ref columns landing on the disagreeing ones
    in_a, in_b = (u - 6.0 >= 0) & (u - 6.0 < W), (u + 6.0 < W)
    expected = (in_a & ~hits_off).astype(int) + in_b.astype(int)
    assert (count == expected[None, :]).all()
    assert pl.consistent_count(np.zeros((H, W), np.float32), ref, [(_plane(), src)]).sum() == 0


def test_reduce_labels_keeps_only_whole_agreeing_blocks():
    lab = np.full((4, 6), 2.0, np.float32)
    lab[0, 0] = 0.0  # block (0, 0): one pixel unlabelled
    lab[0:2, 2:4] = [[2.0, 3.0], [2.0, 2.0]]  # block (0, 1): an edge
    lab[2:4, 4:6] = [[2.0, 2.01], [2.0, 2.01]]  # block (1, 2): within 1 %
    out = pl.reduce_labels(lab, 2, 0.01)
    assert out.shape == (2, 3)
    assert out[0, 0] == 0 and out[0, 1] == 0
    assert out[0, 2] == 2.0 and out[1, 0] == 2.0
    assert out[1, 2] == pytest.approx(2.005)


def test_reduce_image_averages_blocks():
    img = np.zeros((4, 4, 3), np.uint8)
    img[:2, :2] = 200
    img[0, 0] = 0
    out = pl.reduce_image(img, 2)
    assert out.shape == (2, 2, 3) and out[0, 0, 0] == 150 and out[1, 1, 0] == 0


def _workspace(root, conf_low=None):
    """An MVSNet-format workspace of 3 views of the plane, with depth stage outputs."""
    cams = [_cam(0.0), _cam(0.5), _cam(-0.5)]
    (root / "images").mkdir(parents=True)
    rng = np.random.default_rng(0)
    pairs = [[(1, 1.0), (2, 0.9)], [(0, 1.0), (2, 0.5)], [(0, 1.0), (1, 0.5)]]
    mvsnet.write_pair(root / "pair.txt", pairs)
    for i, cam in enumerate(cams):
        img = rng.integers(0, 255, (H, W, 3)).astype(np.uint8)
        write_image(root / "images" / f"{i:08d}.png", img)
        mvsnet.write_cam(root / "cams" / f"{i:08d}_cam.txt", cam.extrinsic, cam.K, 4.0, 6.0)
        p = ws.depth_paths(root, i)
        p["depth"].parent.mkdir(parents=True, exist_ok=True)
        conf = np.full((H, W), 0.9, np.float32)
        if conf_low is not None and i == 0:
            conf[conf_low] = 0.1
        write_image(p["color"], img)
        mvsnet.write_cam(p["cam"], cam.extrinsic, cam.K, 4.0, 6.0)
        write_pfm(p["conf"], conf)
        write_pfm(p["depth"], _plane())
    return cams


def test_build_scene_labels_the_agreeing_confident_pixels(tmp_path):
    low = (slice(0, 16), slice(0, 64))
    _workspace(tmp_path / "ws", conf_low=low)
    info = pl.build_scene(tmp_path / "ws", tmp_path / "scene", pl.PseudoSettings(min_consistent=2, reduce=2))
    lab = read_pfm(tmp_path / "scene" / "depths" / "00000000.pfm")
    assert lab.shape == (H // 2, W // 2)
    # view 0 is seen by both sources where both shifts stay inside: full-res columns 6..57
    u = np.arange(W) + 0.5
    both = (u - 6 >= 0) & (u + 6 < W)
    block_ok = both.reshape(-1, 2).all(1)
    expected = np.where(block_ok[None, :], Z, 0.0) * np.ones((H // 2, 1))
    expected[:8] = 0  # the low-confidence rows
    assert np.array_equal(lab > 0, expected > 0)
    assert np.allclose(lab[lab > 0], Z)
    assert info["labelled_share"]["00000000"] == pytest.approx(float((expected > 0).mean()), abs=1e-4)
    E, K, rng = mvsnet.read_cam(tmp_path / "scene" / "cams" / "00000000_cam.txt")
    assert np.allclose(K, _cam(0.0).K / np.array([[2], [2], [1]])) and rng == (4.0, 6.0)
    # the dataset reads it, and the label is where the network's quarter pixels look
    ds = MVSDataset(tmp_path / "scene", num_views=3, num_depths=16, crop=(32, 32), augment=False)
    assert len(ds) == 3
    s = ds[0]
    assert s["images"].shape == (3, 3, 32, 32) and s["mask"].any()
    assert np.allclose(s["depth_gt"].numpy()[s["mask"].numpy()], Z)


def test_build_scene_is_kept_when_up_to_date_and_needs_depth(tmp_path):
    _workspace(tmp_path / "ws")
    pl.build_scene(tmp_path / "ws", tmp_path / "scene")
    f = tmp_path / "scene" / "depths" / "00000001.pfm"
    before = f.stat().st_mtime_ns
    pl.build_scene(tmp_path / "ws", tmp_path / "scene")
    assert f.stat().st_mtime_ns == before
    (tmp_path / "scene" / "pseudo.json").unlink()  # an incomplete scene is made again
    pl.build_scene(tmp_path / "ws", tmp_path / "scene")
    assert json.loads((tmp_path / "scene" / "pseudo.json").read_text())["key"]["version"] == pl.VERSION
    for i in range(3):
        ws.depth_paths(tmp_path / "ws", i)["depth"].unlink()
    with pytest.raises(CiderError, match="cider depth"):
        pl.build_scene(tmp_path / "ws", tmp_path / "scene2")
