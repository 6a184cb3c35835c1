"""The depth and confidence previews (cider_pipeline.preview)."""
import numpy as np

from cider_pipeline.preview import confidence_preview, depth_preview


def test_depth_preview():
    depth = np.array([[1.0, 2.0, 4.0, 0.0], [1.0, np.nan, 4.0, -1.0]], np.float32)
    img = depth_preview(depth)
    assert img.shape == (2, 4, 3) and img.dtype == np.uint8
    assert np.all(img[:, 3] == 0) and np.all(img[1, 1] == 0)  # invalid: black
    near, far = img[0, 0].astype(int), img[0, 2].astype(int)
    assert near[0] > near[2] and far[2] > far[0]  # TURBO: near red, far blue
    # a fixed range gives the same colour to the same depth whatever else is in the map
    a = depth_preview(np.array([[2.0, 3.0]]), dmin=1.0, dmax=4.0)
    b = depth_preview(np.array([[2.0, 100.0]]), dmin=1.0, dmax=4.0)
    assert np.array_equal(a[0, 0], b[0, 0])
    assert not np.any(depth_preview(np.zeros((3, 3))))


def test_confidence_preview():
    conf = np.array([[0.0, 0.5, 1.0, np.nan]], np.float32)
    img = confidence_preview(conf)
    assert img.shape == (1, 4, 3) and img.dtype == np.uint8
    assert np.all(img[0, 3] == 0)
    assert len({tuple(p) for p in img[0, :3]}) == 3
    assert img[0, 2].astype(int).sum() > img[0, 0].astype(int).sum()  # confident is brighter
