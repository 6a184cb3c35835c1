"""Training loss of CIDER: weighted sum of per-head masked L1 depth errors."""

from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import Tensor

#: Weights of the three heads of the cascade model (paper). Models with fewer
#: heads use the last ``len(heads)`` weights, e.g. (0.5, 0.7) for ``single``.
DEFAULT_LOSS_WEIGHTS = (0.5, 0.5, 0.7)


def cider_loss(depths_list: Sequence[Tensor], depth_gt: Tensor, mask: Optional[Tensor] = None,
               weights: Optional[Sequence[float]] = None) -> tuple[Tensor, list[Tensor]]:
    """``total = sum_q w_q * mean_{valid} |d_gt - d_q|``.

    Args:
        depths_list: per-head depth maps, each (B, H, W) (``out['depths']``).
        depth_gt: (B, H, W) ground-truth depth; pixels with ``gt > 0`` are
            valid (so zeros and NaNs are ignored).
        mask: optional (B, H, W) bool/0-1 mask, ANDed with ``gt > 0``.
        weights: per-head weights; default: the last ``len(depths_list)`` of
            :data:`DEFAULT_LOSS_WEIGHTS`.

    Returns:
        ``(total, per_head)`` where ``per_head`` holds the unweighted mean
        absolute errors. The mean is over all valid pixels of the batch; with
        no valid pixel every term is 0 (and still differentiable).
    """
    depths_list = list(depths_list)
    if not depths_list:
        raise ValueError("depths_list is empty")
    if weights is None:
        if len(depths_list) > len(DEFAULT_LOSS_WEIGHTS):
            raise ValueError(f"{len(depths_list)} heads but only {len(DEFAULT_LOSS_WEIGHTS)} default weights")
        weights = DEFAULT_LOSS_WEIGHTS[len(DEFAULT_LOSS_WEIGHTS) - len(depths_list):]
    weights = list(weights)
    if len(weights) != len(depths_list):
        raise ValueError(f"{len(weights)} weights for {len(depths_list)} heads")
    valid = depth_gt > 0
    if mask is not None:
        if mask.shape != depth_gt.shape:
            raise ValueError(f"mask shape {tuple(mask.shape)} != depth_gt shape {tuple(depth_gt.shape)}")
        valid = valid & mask.bool()
    n_valid = valid.sum().clamp(min=1).to(depths_list[0].dtype)
    gt = torch.where(valid, depth_gt, torch.zeros_like(depth_gt))
    per_head = []
    total = None
    for w, d in zip(weights, depths_list):
        if d.shape != depth_gt.shape:
            raise ValueError(f"depth map shape {tuple(d.shape)} != depth_gt shape {tuple(depth_gt.shape)}")
        err = torch.where(valid, (d - gt).abs(), torch.zeros_like(d)).sum() / n_valid
        per_head.append(err)
        total = w * err if total is None else total + w * err
    return total, per_head


#: A depth is "right" for the confidence when its ordinal is this close to the GT's: the
#: confidence is the mass of the 4 ordinals floor(k)-1 .. floor(k)+2, which holds the GT's
#: ordinal exactly when |k - k_gt| is below about 2.
RIGHT_ORDINALS = 2.0


def confidence_targets(ordinal: Tensor, ordinal_gt: Tensor, valid: Tensor, visible: Tensor,
                       textured: Tensor, background: Tensor) -> tuple[Tensor, Tensor]:
    """``(target, supervised)`` of :func:`confidence_loss`, both (B, H, W) bool.

    Supervised: pixels with GT depth (``valid``) and background pixels (real geometry beyond
    the depth range, no GT depth).  Target 1 (confident) where the pixel has GT depth, some
    source sees it, the reference has texture there and the estimate is within
    :data:`RIGHT_ORDINALS` of the GT ordinal; 0 everywhere else it is supervised: unseen,
    textureless, wrong, and background.
    """
    valid, background = valid.bool(), background.bool() & ~valid.bool()
    right = (ordinal.detach() - ordinal_gt).abs() < RIGHT_ORDINALS
    target = valid & visible.bool() & textured.bool() & right
    return target, valid | background


def confidence_loss(confidence: Tensor, target: Tensor, supervised: Tensor, eps: float = 1e-4) -> Tensor:
    """Binary cross-entropy of the confidence (4-ordinal mass) against ``target`` over the
    ``supervised`` pixels (their mean; 0, still differentiable, when there are none)."""
    p = confidence.clamp(eps, 1 - eps)
    t = target.to(p.dtype)
    bce = -(t * torch.log(p) + (1 - t) * torch.log1p(-p))
    sup = supervised.to(p.dtype)
    return (bce * sup).sum() / sup.sum().clamp(min=1)
