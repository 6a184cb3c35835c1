"""A CIDER forward without gradients: the cost volume and its regularisation as inference runs them.

:meth:`~..network.CIDER.forward` hands over to :func:`logits` when gradients are off
(``torch.no_grad``, ``torch.inference_mode``), with the options stored on the network
(:attr:`~..network.CIDER.inference_options`, set by :func:`~.optimize.for_inference`).  The
features come from the network's own layers; the cost volume is built in depth chunks without
autograd (:func:`~.volume.cost_volume`); in eval mode the regularisation runs in depth slabs
(:func:`~.streamed.regularization`), freeing the volume's chunks as it reads them; in training
mode (batch statistics) the modules' own forward runs on the whole volume.
"""
from __future__ import annotations

from typing import Union

import torch
import torch.nn as nn
from torch import Tensor

from ..geometry import feature_intrinsics
from . import streamed, volume
from .options import InferenceOptions


def logits(model: nn.Module, images: Tensor, K: Tensor, R: Tensor, t: Tensor, depth_values: Tensor,
           all_heads: bool, options: InferenceOptions) -> list[Tensor]:
    """The (B, D, h, w) logits of ``model``'s heads (all, or only the last) for a checked input of
    :meth:`~..network.CIDER.forward` and its (B, D) or (B, D, h, w) ``depth_values``."""
    stream = streams(model.regularization, options)
    # handed over in a list: the regularisation frees the volume as it reads it
    cost = [cost_volume(model, images, K, R, t, depth_values, as_chunks=stream, options=options)]
    return regularize(model.regularization, cost, all_heads, options)


def cost_volume(model: nn.Module, images: Tensor, K: Tensor, R: Tensor, t: Tensor, depth_values: Tensor,
                as_chunks: bool, options: InferenceOptions) -> Union[Tensor, list[Tensor]]:
    """:meth:`~..network.CIDER.cost_volume` without autograd (with ``as_chunks``: the volume as a
    list of consecutive depth chunks)."""
    cfg = model.config
    p = next(model.parameters())
    dtype, device = p.dtype, p.device
    feats = model.features(images, channels_last=True)
    Kf = feature_intrinsics(K.to(device=device, dtype=dtype))
    R = R.to(device=device, dtype=dtype)
    t = t.to(device=device, dtype=dtype)
    return volume.cost_volume(feats[:, 0], feats[:, 1:], Kf[:, 0], R[:, 0], t[:, 0],
                              Kf[:, 1:], R[:, 1:], t[:, 1:], depth_values.to(device=device, dtype=dtype),
                              similarity=cfg.similarity, groups=cfg.groups, as_chunks=as_chunks, options=options)


def streams(reg: nn.Module, options: InferenceOptions) -> bool:
    """Whether :func:`regularize` runs ``reg`` in depth slabs: eval mode (the BatchNorm acts per
    channel, not on slab statistics) and a depth slab other than 0."""
    return not reg.training and options.depth_slab != 0


def regularize(reg: nn.Module, cost: list, all_heads: bool, options: InferenceOptions) -> list[Tensor]:
    """The logits of ``reg`` (a :class:`~..network.CostRegularization`) for the cost volume handed
    over in the one-element list ``cost``, which is emptied: a tensor, or a list of depth chunks
    freed one by one (:func:`~.volume.cost_volume` with ``as_chunks``).  In depth slabs where
    :func:`streams` (:func:`~.streamed.regularization`), else the modules' forward."""
    if not isinstance(cost, list) or len(cost) != 1:
        raise ValueError("a cost volume handed over in a list must be [volume] or [[chunk, chunk, ...]]")
    if channels_last_weights(reg):          # the volume in the layout of the weights (optimize.channels_last)
        if isinstance(cost[0], list):
            cost.append([c.contiguous(memory_format=torch.channels_last_3d) for c in cost.pop()])
        else:
            cost[0] = cost[0].contiguous(memory_format=torch.channels_last_3d)
    if streams(reg, options):
        return streamed.regularization(reg, cost, all_heads, options)
    x = cost.pop()
    return reg(torch.cat(x, dim=2) if isinstance(x, list) else x, all_heads=all_heads)


def channels_last_weights(reg: nn.Module) -> bool:
    """Whether ``reg``'s weights are in channels-last-3D layout (:func:`~.optimize.channels_last`)."""
    w = reg.heads[-1].weight
    return w.is_contiguous(memory_format=torch.channels_last_3d) and not w.is_contiguous()
