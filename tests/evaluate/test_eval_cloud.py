"""Cloud metrics (cider_pipeline.evaluate.cloud) on planar grids and cameras looking down at them."""
import cv2
import numpy as np
import pytest

from cider_pipeline.evaluate.cloud import HULL_TOLERANCE_PX, eval_cloud, hull_counts
from cider_pipeline.geometry import Camera, look_at


def grid(n=60, spacing=0.01):
    x, y = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    return np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)


def test_eval_cloud_shifted_copy():
    ref = grid()
    d = 0.003
    pred = ref + [0, 0, d]
    hi = eval_cloud(pred, ref, threshold=0.004)
    lo = eval_cloud(pred, ref, threshold=0.002)
    assert hi["fscore"] == 1.0 and hi["precision"] == 1.0 and hi["recall"] == 1.0
    assert lo["fscore"] == 0.0
    assert hi["mean_accuracy"] == pytest.approx(d) and hi["mean_completeness"] == pytest.approx(d)
    assert hi["overall"] == pytest.approx(d)
    assert hi["median_accuracy"] == pytest.approx(d) and hi["median_completeness"] == pytest.approx(d)
    # half the cloud missing: precision stays, recall halves
    half = pred[pred[:, 0] < 0.295]
    r = eval_cloud(half, ref, threshold=0.004)
    assert r["precision"] == 1.0 and r["recall"] == pytest.approx(0.5)
    assert r["fscore"] == pytest.approx(2 * 0.5 / 1.5)
    # outliers: a far point lowers precision; max_dist keeps it out of the DTU mean
    out = np.vstack([pred, [[5.0, 5.0, 5.0]]])
    r = eval_cloud(out, ref, threshold=0.004, max_dist=0.02)
    assert r["precision"] == pytest.approx(len(pred) / len(out))
    assert r["mean_accuracy"] == pytest.approx(d)
    assert eval_cloud(out, ref, threshold=0.004)["mean_accuracy"] > 0.001
    empty = eval_cloud(np.zeros((0, 3)), ref, threshold=0.004)
    assert empty["fscore"] == 0.0 and empty["recall"] == 0.0 and empty["points"] == 0
    assert empty["mean_accuracy"] is None and empty["overall"] is None
    with pytest.raises(ValueError, match="threshold"):
        eval_cloud(pred, ref, threshold=0)


def test_visual_hull_precision():
    # three cameras looking down at the plane z = 0 from above; masks keep x < 0.3 (world)
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    cams = []
    for cx in (0.2, 0.3, 0.4):
        R, t = look_at([cx, 0.3, 2.0], [cx, 0.3, 0.0], up=(0, 1, 0))
        cams.append(Camera(K, R, t, 100, 100))
    def mask_x_below(c, xmax):
        return c.backproject(c.pixel_grid(), np.full((100, 100), 2.0))[..., 0] < xmax

    masks = [mask_x_below(cams[0], 0.3), mask_x_below(cams[1], 0.3), mask_x_below(cams[2], 0.35)]
    pts = np.array([[0.25, 0.3, 0.0],   # inside all three masks
                    [0.32, 0.3, 0.0],   # inside only the third
                    [0.5, 0.3, 0.0],    # outside all
                    [50.0, 0.3, 0.0]])  # seen by no camera
    n_img, n_mask = hull_counts(pts, list(zip(cams, masks)))
    np.testing.assert_array_equal(n_img, [3, 3, 3, 0])
    np.testing.assert_array_equal(n_mask, [3, 1, 0, 0])
    r = eval_cloud(pts, pts, threshold=0.01, masks_and_cams=list(zip(cams, masks)))
    assert r["hull_precision"] == pytest.approx(1 / 4)
    assert r["hull_seen"] == pytest.approx(3 / 4)
    # 1 px = 0.02 world units here: the point at x = 0.32 is a pixel outside two masks, so it passes
    # the tolerant test (2 px); x = 0.5 is 10 px outside and fails it
    np.testing.assert_array_equal(hull_counts(pts, list(zip(cams, masks)), tolerance_px=2)[1], [3, 3, 0, 0])
    assert r["hull_tolerance_px"] == HULL_TOLERANCE_PX == 2
    assert r["hull_precision_tol"] == pytest.approx(2 / 4)
    assert eval_cloud(pts, pts, threshold=0.01, masks_and_cams=zip(cams, masks),
                      hull_tolerance_px=0)["hull_precision_tol"] == pytest.approx(1 / 4)
    pts2 = np.array([[0.25, 0.3, 0.0], [0.32, 0.3, 0.0]])
    masks[1] = mask_x_below(cams[1], 0.35)  # now the second point is inside 2 of 3
    r = eval_cloud(pts2, pts2, threshold=0.01, masks_and_cams=list(zip(cams, masks)))
    assert r["hull_precision"] == pytest.approx(0.5)
    assert r["hull_precision_majority"] == pytest.approx(1.0)
    # masks at half the camera resolution are handled
    small = [(c, cv2.resize(m.astype(np.uint8), (50, 50), interpolation=cv2.INTER_NEAREST) > 0)
             for c, m in zip(cams, masks)]
    assert hull_counts(pts2, small)[1].tolist() == [3, 2]


def test_silhouette_consistency_counts_only_points_on_the_object_of_their_nearest_view():
    """Ten cameras above the plane z = 0 at x = 0.0 .. 0.45; masks keep x < 0.3 (world), except
    the last camera's, which misses the whole object.  A point at x = 0.2 nearest to a camera
    whose mask has it counts and is consistent when inside >= 90 % of its views' masks; a table
    point (x = 0.5, outside its nearest view's mask) is not counted at all."""
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    cams, masks = [], []
    for cx in np.arange(10) * 0.05:
        R, t = look_at([cx, 0.3, 5.0], [cx, 0.3, 0.0], up=(0, 1, 0))
        c = Camera(K, R, t, 100, 100)
        cams.append(c)
        masks.append(c.backproject(c.pixel_grid(), np.full((100, 100), 5.0))[..., 0] < 0.3)
    pts = np.array([[0.2, 0.3, 0.0], [0.5, 0.3, 0.0]])
    r = eval_cloud(pts, pts, threshold=0.01, masks_and_cams=list(zip(cams, masks)))
    assert r["silhouette_points"] == pytest.approx(0.5)     # the table point is not on the object
    assert r["silhouette_consistency"] == pytest.approx(1.0)  # inside 10 of 10 masks
    masks[-1][:] = False                                     # one view of ten misses it: 9 / 10 = 90 %
    r = eval_cloud(pts, pts, threshold=0.01, masks_and_cams=list(zip(cams, masks)))
    assert r["silhouette_consistency"] == pytest.approx(1.0)
    masks[-2][:] = False                                     # 8 / 10: below 90 %
    r = eval_cloud(pts, pts, threshold=0.01, masks_and_cams=list(zip(cams, masks)))
    assert r["silhouette_consistency"] == pytest.approx(0.0)
    nearest_out = [m.copy() for m in masks]
    for i in range(3, 6):                                    # the views nearest x = 0.2 miss it:
        nearest_out[i][:] = False                            # the point is not counted
    r = eval_cloud(pts, pts, threshold=0.01, masks_and_cams=list(zip(cams, nearest_out)))
    assert r["silhouette_points"] == 0.0 and r["silhouette_consistency"] is None
