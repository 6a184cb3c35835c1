"""The packaged checkpoint loads safely and predicts depth on a synthetic scene it never saw."""
import numpy as np
import pytest
import torch

from cider_pipeline import weights
from cider_pipeline.model.engine.optimize import for_inference
from cider_pipeline.train.dataset import quarter_depth
from cider_pipeline.train.synthetic import SceneConfig, generate_scene

MAX_MEDIAN_REL_ERROR = 0.025  # shipped weights: 1.45 %; random weights: 28 % (docs/TRAINING.md)
MIN_WITHIN_2PCT = 0.5       # shipped weights: 61.7 %; random weights: 4.7 %


@pytest.mark.skipif(not weights.PACKAGED.exists(), reason="no checkpoint packaged")
def test_packaged_checkpoint_predicts_depth_on_a_new_synthetic_scene():
    model, meta = weights.load_network()
    assert not meta["random"]
    model = for_inference(model.eval())
    errs = []
    for seed in (123456, 654321):  # far from the training seeds (0..599, the validation 10,000,000+)
        scene = generate_scene(seed, SceneConfig(num_views=3, width=320, height=256, rig="ring"))
        imgs = torch.stack([torch.from_numpy(im).permute(2, 0, 1).float() / 255 for im in scene.images])[None]
        K = torch.stack([torch.from_numpy(c.K).float() for c in scene.cameras])[None]
        R = torch.stack([torch.from_numpy(c.R).float() for c in scene.cameras])[None]
        t = torch.stack([torch.from_numpy(c.t).float() for c in scene.cameras])[None]
        lo, hi = scene.depth_ranges[0]
        with torch.no_grad():
            out = model(imgs, K, R, t, torch.tensor([lo]), torch.tensor([hi]), 96)
        gt, valid = quarter_depth(scene.depths[0])
        pred = out["depth"][0].numpy()
        errs.append(np.abs(pred[valid] - gt[valid]) / gt[valid])
    rel = np.concatenate(errs)
    assert np.median(rel) < MAX_MEDIAN_REL_ERROR, np.median(rel)
    assert np.mean(rel < 0.02) > MIN_WITHIN_2PCT, np.mean(rel < 0.02)
