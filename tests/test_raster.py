"""Images on a depth map's pixel grid (cider_pipeline.raster): colours of a scaled and cropped
depth camera, JPEGs decoded reduced, object masks found by name and kept only where a depth
pixel is wholly inside."""
import cv2
import numpy as np
import pytest

from cider_pipeline import raster
from cider_pipeline.geometry import Camera
from cider_pipeline.io.images import read_image, write_image
from cider_pipeline.utils import CiderError

from conftest import EXAMPLE


def test_colors_follow_a_scaled_and_cropped_depth_camera():
    H, W = 48, 64
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = 2 * np.arange(W)[None, :]
    img[..., 1] = 2 * np.arange(H)[:, None]
    cam = Camera(np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]]), np.eye(3), np.zeros(3), W, H)
    # plain half-size: depth pixel c averages image columns 2c, 2c+1
    half = raster.colors_at_depth_resolution(img, cam, cam.scaled(0.5))
    assert half.shape == (24, 32, 3)
    assert np.allclose(half[0, :, 0], 4 * np.arange(32) + 1, atol=1)
    # half size, then cropped by (3, 2) depth pixels: depth pixel (r, c) is image pixel (2r+4.5, 2c+6.5)
    crop = raster.colors_at_depth_resolution(img, cam, cam.scaled(0.5).cropped(3, 2, 20, 16))
    assert crop.shape == (16, 20, 3)
    assert np.allclose(crop[..., 0], (4 * np.arange(20) + 13)[None, :], atol=1)
    assert np.allclose(crop[..., 1], (4 * np.arange(16) + 9)[:, None], atol=1)


def test_jpeg_colours_decoded_reduced_match_full_decoding(tmp_path):
    """colors_of_view decodes a JPEG at 1/2, 1/4 or 1/8 (libjpeg's DCT scaling) where the depth
    map is that small: within 8 grey levels (mean < 0.5) of decoding whole + INTER_AREA; a PNG
    is decoded whole, identical."""
    rgb = read_image(sorted(EXAMPLE.iterdir())[0])  # 640x480
    jpg, png = tmp_path / "a.jpg", tmp_path / "a.png"
    cv2.imwrite(str(jpg), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    write_image(png, rgb)
    K = np.array([[700.0, 0, 320], [0, 700, 240], [0, 0, 1]])
    image_cam = Camera(K, np.eye(3), np.zeros(3), 640, 480)
    for depth_cam, factor in [(image_cam.scaled(0.25), 4), (image_cam.scaled(0.3), 1), (image_cam.scaled(1 / 6), 2),
                              (image_cam.scaled(0.125), 8), (image_cam.scaled(0.6), 1),
                              (image_cam.scaled(0.25).cropped(0.375, 0.375, 159, 119), 4)]:
        assert raster.jpeg_reduction(jpg, image_cam, depth_cam) == factor
        full = raster.colors_at_depth_resolution(read_image(jpg), image_cam, depth_cam).astype(int)
        diff = np.abs(raster.colors_of_view(jpg, image_cam, depth_cam).astype(int) - full)
        assert diff.max() <= 8 and diff.mean() < 0.5, (factor, diff.max(), diff.mean())
        assert raster.jpeg_reduction(png, image_cam, depth_cam) == 1
        assert np.array_equal(raster.colors_of_view(png, image_cam, depth_cam),
                              raster.colors_at_depth_resolution(rgb, image_cam, depth_cam))


def test_read_mask_keeps_only_depth_pixels_wholly_inside(tmp_path):
    # a 32x16 image whose object is the columns x < 13: at 1/4 resolution (8x4 depth pixels of 4x4
    # image pixels) depth columns 0-2 (image x 0-11) are wholly object, column 3 (x 12-15)
    # straddles the silhouette and is dropped, as are all columns beyond
    img = np.zeros((16, 32, 3), np.uint8)
    img[:, :13] = 255
    write_image(tmp_path / "m.png", img)
    cam = Camera(np.array([[40.0, 0, 16], [0, 40.0, 8], [0, 0, 1]]), np.eye(3), np.zeros(3), 32, 16)
    m = raster.read_mask(tmp_path / "m.png", cam, cam.scaled(0.25))
    assert m.shape == (4, 8)
    np.testing.assert_array_equal(m[0], [1, 1, 1, 0, 0, 0, 0, 0])
    assert (m == m[0]).all()
    # a depth grid cropped by one depth pixel on the left sees the same columns shifted by one
    crop = raster.read_mask(tmp_path / "m.png", cam, cam.scaled(0.25).cropped(1, 0, 6, 4))
    np.testing.assert_array_equal(crop[0], [1, 1, 0, 0, 0, 0])
    # a mask file at twice the image size gives the same result; soft grey >= 128 is object
    big = np.repeat(np.repeat(img, 2, 0), 2, 1)
    big[:, 26:] = 127
    write_image(tmp_path / "big.png", big)
    np.testing.assert_array_equal(raster.read_mask(tmp_path / "big.png", cam, cam.scaled(0.25)), m)


def test_find_masks_matches_by_name_stem_or_number(tmp_path):
    """A mask by the image's file name, else its stem with any image extension, else a numeric
    stem of the same value (DTU's 000.png for 00000000.png); images without one are left out."""
    for name in ("a.png", "b.png", "007.png", "notes.txt"):
        (tmp_path / name).write_bytes(b"")
    found = raster.find_masks(tmp_path, ["a.png", "b.jpg", "00000007.png", "00000008.png", "c.png"])
    assert found == {"a.png": tmp_path / "a.png", "b.jpg": tmp_path / "b.png",
                     "00000007.png": tmp_path / "007.png"}
    (tmp_path / "7.png").write_bytes(b"")
    with pytest.raises(CiderError, match="several masks match image 00000007.png"):
        raster.find_masks(tmp_path, ["00000007.png"])
    with pytest.raises(CiderError, match="does not exist"):
        raster.find_masks(tmp_path / "nope", ["a.png"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(CiderError, match="no mask images"):
        raster.find_masks(tmp_path / "empty", ["a.png"])
