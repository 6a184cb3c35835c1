"""CIDER multi-view-stereo network (Xu & Tao, AAAI 2020): reference implementation.

Camera convention: world-to-camera ``x_cam = R X + t``; ``K`` in pixels with
the centre of the top-left pixel at (0.5, 0.5) (COLMAP); depth is ``z`` along
the optical axis. See :mod:`cider_pipeline.model.geometry` and docs/MODEL.md.
"""

from .config import PRESETS, ModelConfig
from .cost_volume import build_cost_volume, group_correlation
from .geometry import (depth_hypotheses, depth_to_ordinal, homography_warp, ordinal_to_depth,
                       scale_intrinsics, feature_intrinsics, FEATURE_OFFSET)
from .loss import DEFAULT_LOSS_WEIGHTS, cider_loss, confidence_loss, confidence_targets
from .network import CIDER, count_parameters
from .regression import confidence_from_prob, regress_depth

__all__ = [
    "CIDER", "ModelConfig", "PRESETS", "depth_hypotheses", "ordinal_to_depth", "depth_to_ordinal",
    "homography_warp", "cider_loss", "confidence_from_prob", "count_parameters", "build_cost_volume",
    "group_correlation", "scale_intrinsics", "feature_intrinsics", "FEATURE_OFFSET", "regress_depth", "DEFAULT_LOSS_WEIGHTS",
    "confidence_loss", "confidence_targets",
]
