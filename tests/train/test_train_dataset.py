"""MVSDataset: layouts, cropping, camera consistency and the quarter-resolution ground truth."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from cider_pipeline.geometry import Camera
from cider_pipeline.io.images import write_image
from cider_pipeline.io.mvsnet import write_cam, write_pair
from cider_pipeline.io.pfm import write_pfm
from cider_pipeline.model import feature_intrinsics
from cider_pipeline.train.dataset import MVSDataset, intrinsics_for_image, quarter_depth
from cider_pipeline.train.synthetic import SceneConfig, generate_scene, write_scene_mvsnet
from cider_pipeline.utils import CiderError


@pytest.fixture(scope="module")
def scene():
    return generate_scene(4, SceneConfig(width=160, height=128, num_views=4, rig="ring",
                                         appearance_changes=False))


@pytest.fixture(scope="module")
def scene_dir(scene, tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_scene_mvsnet(scene, root / "scene_00000")
    return root


def _offset(sample_K, cam: Camera):
    """Crop offset of a sample view from its K (must be a pure principal-point shift)."""
    K = sample_K.double().numpy()
    dx, dy = cam.K[0, 2] - K[0, 2], cam.K[1, 2] - K[1, 2]
    np.testing.assert_allclose(K[[0, 1, 0], [0, 1, 1]], cam.K[[0, 1, 0], [0, 1, 1]], rtol=1e-6)
    assert abs(dx - round(dx)) < 1e-3 and abs(dy - round(dy)) < 1e-3
    return int(round(dx)), int(round(dy))


def test_round_trip_crop_and_geometry(scene, scene_dir):
    ds = MVSDataset(scene_dir, num_views=3, num_depths=32, crop=(100, 70), augment=True, seed=1,
                    color_jitter=False)
    assert len(ds) == 4
    for i in range(4):
        b = ds[i]
        assert b["images"].shape == (3, 3, 64, 96)  # crop rounded down to multiples of 32
        assert b["images"].dtype == torch.float32 and 0 <= b["images"].min() and b["images"].max() <= 1
        assert b["K"].shape == (3, 3, 3) and b["R"].shape == (3, 3, 3) and b["t"].shape == (3, 3)
        assert b["depth_gt"].shape == (16, 24) and b["mask"].shape == (16, 24)
        assert b["mask"].dtype == torch.bool and b["mask"].float().mean() > 0.5
        assert b["depth_values"].shape == (32,)
        views = b["view_ids"].tolist()
        ref = views[0]
        assert ref == i and len(set(views)) == 3
        assert set(views[1:]) <= {s for s, _ in scene.pairs[ref]}
        lo, hi = scene.depth_ranges[ref]
        assert float(b["depth_min"]) == pytest.approx(lo, rel=1e-6)
        assert float(b["depth_max"]) == pytest.approx(hi, rel=1e-6)
        # every view: the image is the original window at the offset its K says
        offs = []
        for k, v in enumerate(views):
            cam = scene.cameras[v]
            x0, y0 = _offset(b["K"][k], cam)
            offs.append((x0, y0))
            img = (b["images"][k].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)
            np.testing.assert_array_equal(img, scene.images[v][y0:y0 + 64, x0:x0 + 96])
            np.testing.assert_allclose(b["R"][k].numpy(), cam.R, atol=1e-6)
        assert offs[0][0] % 4 == 0 and offs[0][1] % 4 == 0
        # GT: a 3D point from the sample's reference depth lands on the original surfaces
        m = b["mask"].numpy()
        r, c = np.nonzero(m)
        d = b["depth_gt"].numpy()[r, c].astype(np.float64)
        uv = np.stack([4 * c + 0.5, 4 * r + 0.5], -1)  # where output pixels look, crop coordinates
        Kr = b["K"][0].double().numpy()
        cam_crop = Camera(Kr, b["R"][0].double().numpy(), b["t"][0].double().numpy(), 96, 64)
        X = cam_crop.backproject(uv, d)
        uv_full, z = scene.cameras[ref].project(X)  # in the original reference image
        np.testing.assert_allclose(uv_full, uv + offs[0], atol=1e-3)
        # the depth of that pixel of the original map, exactly
        D = scene.depths[ref].astype(np.float64)
        rr, cc = r * 4 + offs[0][1], c * 4 + offs[0][0]
        np.testing.assert_allclose(z, D[rr, cc], rtol=1e-6)
        # and projects into each source consistently with that source's crop
        for k, v in enumerate(views[1:], start=1):
            Ks = b["K"][k].double().numpy()
            cs = Camera(Ks, b["R"][k].double().numpy(), b["t"][k].double().numpy(), 96, 64)
            uv_s, _ = cs.project(X)
            uv_o, _ = scene.cameras[v].project(X)
            np.testing.assert_allclose(uv_o - uv_s, np.broadcast_to(offs[k], uv_s.shape), atol=1e-3)


def test_photo_consistency_of_a_sample(scene_dir):
    """Warp a sample's source into its reference with depth_gt and K/R/t of the sample."""
    ds = MVSDataset(scene_dir, num_views=2, crop=None, augment=False)
    b = ds[0]
    assert b["images"].shape[-2:] == (128, 160)
    m = b["mask"].numpy()
    r, c = np.nonzero(m)
    d = b["depth_gt"].numpy()[r, c].astype(np.float64)
    cams = [Camera(b["K"][k].double().numpy(), b["R"][k].double().numpy(), b["t"][k].double().numpy(),
                   160, 128) for k in range(2)]
    imgs = [b["images"][k].numpy().transpose(1, 2, 0) * 255 for k in range(2)]

    def diff(factor):
        X = cams[0].backproject(np.stack([4 * c + 2.0, 4 * r + 2.0], -1), d * factor)
        uv, _ = cams[1].project(X)
        src = cv2.remap(imgs[1].astype(np.float32), (uv[:, 0] - 0.5).astype(np.float32)[None],
                        (uv[:, 1] - 0.5).astype(np.float32)[None], cv2.INTER_LINEAR)[0]
        # the reference at the quarter-pixel centre (the corner of 4 pixels): their mean
        ref = cv2.remap(imgs[0].astype(np.float32), (4 * c + 1.5).astype(np.float32)[None],
                        (4 * r + 1.5).astype(np.float32)[None], cv2.INTER_LINEAR)[0]
        inside = (uv[:, 0] > 1) & (uv[:, 1] > 1) & (uv[:, 0] < 159) & (uv[:, 1] < 127)
        return np.median(np.abs(src - ref).mean(-1)[inside])

    assert diff(1.0) < 3.0
    assert diff(1.1) > 2 * diff(1.0)


def test_quarter_depth_rule():
    # a plane: the quarter map holds the depth at image coordinates (4c + 0.5, 4r + 0.5),
    # where the network's output pixels look (feature_intrinsics)
    H, W = 32, 48
    a, bb, cc = 0.0008, 0.0006, 0.25
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    z = 1.0 / (a * u + bb * v + cc)
    q, valid = quarter_depth(z)
    Kf = feature_intrinsics(torch.eye(3, dtype=torch.float64)).numpy()
    c, r = np.meshgrid(np.arange(W // 4) + 0.5, np.arange(H // 4) + 0.5)
    uq, vq = (c - Kf[0, 2]) / Kf[0, 0], (r - Kf[1, 2]) / Kf[1, 1]
    np.testing.assert_allclose(q, 1.0 / (a * uq + bb * vq + cc), rtol=1e-6)
    assert valid.all()
    # the plain K/4 rule (centre 4c + 2) would give other depths
    assert np.abs(1.0 / (a * (4 * c) + bb * (4 * r) + cc) - q).max() / q.max() > 1e-3
    # a pixel without depth makes its quarter pixel invalid
    z2 = z.copy()
    z2[4, 4] = 0.0
    q2, valid2 = quarter_depth(z2)
    assert not valid2[1, 1] and valid2.sum() == valid2.size - 1
    assert np.all(q2[~valid2] == 0)


def test_sampling_rules(scene_dir, scene):
    fixed = MVSDataset(scene_dir, num_views=3, augment=False)
    b1, b2 = fixed[1], fixed[1]
    assert b1["view_ids"].tolist() == b2["view_ids"].tolist() == [1] + [s for s, _ in scene.pairs[1][:2]]
    torch.testing.assert_close(b1["images"], b2["images"])
    aug = MVSDataset(scene_dir, num_views=2, augment=True, seed=0, crop=(96, 64), top_k=3)
    seen = {tuple(aug[0]["view_ids"].tolist()) for _ in range(30)}
    assert len(seen) >= 2 and all(v[1] in [s for s, _ in scene.pairs[0][:3]] for v in seen)
    crops = {tuple(aug[0]["K"][0, :2, 2].tolist()) for _ in range(10)}
    assert len(crops) > 1  # random crop windows
    # more views than sources: sources repeat
    many = MVSDataset(scene_dir, num_views=6, augment=False)
    ids = many[0]["view_ids"].tolist()
    assert len(ids) == 6 and set(ids[1:]) == {s for s, _ in scene.pairs[0]}
    # batches collate
    loader = torch.utils.data.DataLoader(aug, batch_size=2)
    batch = next(iter(loader))
    assert batch["images"].shape == (2, 2, 3, 64, 96) and batch["depth_min"].shape == (2,)
    with pytest.raises(CiderError, match="image 160x128 is smaller than the crop 320x256"):
        MVSDataset(scene_dir, crop=(320, 256))[0]


def test_blendedmvs_layout(scene, tmp_path):
    d = tmp_path / "5a3ca9cb270f0e3f14d0eddb"
    for i, (img, dep, cam) in enumerate(zip(scene.images, scene.depths, scene.cameras)):
        write_image(d / "blended_images" / f"{i:08d}.jpg", img)
        write_image(d / "blended_images" / f"{i:08d}_masked.jpg", img * 0)
        write_pfm(d / "rendered_depth_maps" / f"{i:08d}.pfm", dep)
        write_cam(d / "cams" / f"{i:08d}_cam.txt", cam.extrinsic, cam.K, *scene.depth_ranges[i])
    write_pair(d / "cams" / "pair.txt", scene.pairs)
    ds = MVSDataset(tmp_path, num_views=3, augment=False, crop=(128, 96))
    assert len(ds) == 4 and ds.scenes[0].layout == "blendedmvs" and ds.scene_folder(3) == d
    assert all(not str(v.image).endswith("_masked.jpg") for v in ds.scenes[0].views.values())
    b = ds[2]
    assert b["images"].shape == (3, 3, 96, 128) and b["images"].mean() > 0.05
    # same GT as our own layout
    own = tmp_path / "own"
    write_scene_mvsnet(scene, own / "s")
    b_own = MVSDataset(own, num_views=3, augment=False, crop=(128, 96))[2]
    torch.testing.assert_close(b["depth_gt"], b_own["depth_gt"])
    torch.testing.assert_close(b["K"], b_own["K"])


def test_dtu_training_layout(scene, tmp_path):
    """MVSNet's dtu_training: quarter-resolution cameras and depth maps."""
    root = tmp_path / "dtu"
    for i, (img, cam) in enumerate(zip(scene.images, scene.cameras)):
        for light in range(7):
            write_image(root / "Rectified" / "scan3_train" / f"rect_{i + 1:03d}_{light}_r5000.png",
                        np.clip(img.astype(int) + 3 * light, 0, 255).astype(np.uint8))
        q = cam.scaled(0.25)
        lo, hi = scene.depth_ranges[i]
        write_cam(root / "Cameras" / "train" / f"{i:08d}_cam.txt", cam.extrinsic, q.K, lo, hi)
        qd, _ = quarter_depth(scene.depths[i])
        write_pfm(root / "Depths" / "scan3_train" / f"depth_map_{i:04d}.pfm", qd)
    write_pair(root / "Cameras" / "pair.txt", scene.pairs)
    ds = MVSDataset(root, num_views=2, augment=False, crop=(128, 96))
    assert len(ds) == 4 and ds.scenes[0].name == "scan3" and ds.scenes[0].layout == "dtu"
    assert ds.scene_folder(0) == root / "Rectified" / "scan3_train"
    b = ds[0]
    x0, y0 = _offset(b["K"][0], scene.cameras[0])  # K rescaled to the full-resolution image
    assert (x0, y0) == (16, 16)
    img = (b["images"][0].numpy().transpose(1, 2, 0) * 255).round().astype(int)
    np.testing.assert_array_equal(img, np.clip(scene.images[0][16:112, 16:144].astype(int) + 9, 0, 255))  # light 3
    expect, _ = quarter_depth(scene.depths[0][16:112, 16:144])
    np.testing.assert_allclose(b["depth_gt"].numpy(), expect, rtol=1e-6)


def test_intrinsics_rescale_rule():
    K = np.array([[361.5, 0, 82.9], [0, 360.4, 66.4], [0, 0, 1]])
    np.testing.assert_allclose(intrinsics_for_image(K, 640)[:2], K[:2] * 4)
    K2 = np.array([[500.0, 0, 300.0], [0, 500, 250], [0, 0, 1]])  # off-centre, same resolution
    np.testing.assert_array_equal(intrinsics_for_image(K2, 640), K2)


def test_missing_files_are_skipped(scene, tmp_path):
    d = tmp_path / "s"
    write_scene_mvsnet(scene, d)
    (d / "depths" / "00000003.pfm").unlink()
    ds = MVSDataset(tmp_path, num_views=3, augment=False)
    assert sorted(ref for _, ref, _ in ds.samples) == [0, 1, 2]
    assert all(3 not in srcs for _, _, srcs in ds.samples)


# --- what the confidence is trained on: visibility, texture, background -------------------------

def _plane_pair(W=64, H=48, f=50.0, z=2.0, tx=0.5):
    """A reference at the origin and a source moved ``tx`` along x, both facing a plane at ``z``."""
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    ref = Camera(K=K, R=np.eye(3), t=np.zeros(3), width=W, height=H)
    src = Camera(K=K, R=np.eye(3), t=np.array([-tx, 0.0, 0.0]), width=W, height=H)
    return ref, src, np.full((H, W), z, np.float32)


def test_visible_mask_is_the_part_of_the_plane_inside_the_source():
    from cider_pipeline.train.dataset import visible_mask
    ref, src, plane = _plane_pair()
    q, _ = quarter_depth(plane)
    vis = visible_mask(q, ref, [(plane, src)])
    # source pixel u' = u - f tx / z = u - 12.5: inside where u >= 12.5
    u = 4 * np.arange(q.shape[1]) + 0.5
    expected = np.broadcast_to(u - 12.5 >= 0, q.shape)
    np.testing.assert_array_equal(vis, expected)
    assert 0 < vis.mean() < 1


def test_visible_mask_occluded_and_missing_sources_see_nothing():
    from cider_pipeline.train.dataset import visible_mask
    ref, src, plane = _plane_pair()
    q, _ = quarter_depth(plane)
    occluded = plane.copy()
    occluded[:, 30:40] = 1.0  # something nearer in front of the plane, in the source
    vis = visible_mask(q, ref, [(occluded, src)])
    u_src = 4 * np.arange(q.shape[1]) + 0.5 - 12.5
    hidden = (u_src >= 30) & (u_src < 40)
    assert hidden.any()
    assert not vis[:, hidden].any() and vis[:, (u_src >= 0) & ~hidden].all()
    assert not visible_mask(q, ref, [(None, src)]).any()
    # a second source that sees everything makes every pixel visible
    both = visible_mask(q, ref, [(occluded, src), (plane, ref)])
    assert both.all()


def test_textured_mask_flat_noise_is_not_texture_a_pattern_is():
    from cider_pipeline.train.dataset import textured_mask
    rng = np.random.default_rng(0)
    flat = 0.4 + rng.normal(0, 2.5 / 255, (48, 64, 3))   # sensor noise of 2.5 grey levels
    assert not textured_mask(flat.astype(np.float32)).any()
    stripes = np.zeros((48, 64, 3), np.float32)
    stripes[:, ::4] = 0.3                                  # a weak pattern: 0.3 every 4th column
    assert textured_mask(stripes).all()


def test_samples_carry_visibility_texture_and_background(tmp_path):
    sc = generate_scene(4, SceneConfig(width=160, height=128, num_views=3, rig="ring",
                                       appearance_changes=False))
    root = write_scene_mvsnet(sc, tmp_path / "scene_00000")
    (root / "masks").mkdir()
    m = np.zeros((128, 160), np.uint8)
    m[:, :40] = 255
    for i in range(3):
        cv2.imwrite(str(root / "masks" / f"{i:08d}.png"), m)
    s = MVSDataset(tmp_path, num_views=3, augment=False)[0]
    for k in ("visible", "textured", "background"):
        assert s[k].shape == s["depth_gt"].shape and s[k].dtype == torch.bool
    assert s["visible"].float().mean() > 0.3        # neighbouring ring views see most of it
    assert not (s["visible"] & ~s["mask"]).any()    # no GT depth, nothing to see
    # the mask's background is reported only where there is no GT depth (here: nowhere)
    assert not s["background"].any()
    d = root / "depths" / "00000000.pfm"
    from cider_pipeline.io.pfm import read_pfm
    dep = read_pfm(d)
    dep[:, :40] = 0
    write_pfm(d, dep)
    s = MVSDataset(tmp_path, num_views=3, augment=False)[0]
    assert s["background"][:, :8].all() and not s["background"][:, 12:].any()
