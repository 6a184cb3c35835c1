"""Inference-time rewrites of a trained network that leave its outputs unchanged.

``channels_last`` stores the 3D regularisation's weights (and so its activations) in
PyTorch's channels-last-3D layout, which oneDNN's CPU 3D convolutions run faster.

``fold_batchnorm`` merges every BatchNorm that follows a convolution (2D, 3D or transposed
3D) into that convolution's weights and bias, so inference runs one kernel instead of two
and reads the activations once less.  It needs eval-mode statistics, so it returns a new
model in eval mode and leaves the original as it was.

``for_inference`` is both, with the engine's options stored on the copy: the network as
``cider depth`` runs it.
"""
from __future__ import annotations

import copy
from typing import Optional

import torch
from torch import nn

from .options import InferenceOptions

_CONVS = (nn.Conv2d, nn.Conv3d, nn.ConvTranspose3d)
_BNS = (nn.BatchNorm2d, nn.BatchNorm3d)


def _fold(conv: nn.Module, bn: nn.Module) -> None:
    """Merge ``bn`` (eval statistics) into ``conv`` in place."""
    w = conv.weight.detach()
    scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
    shift = bn.bias.detach() - bn.running_mean * scale
    out_dim = 1 if isinstance(conv, nn.ConvTranspose3d) else 0  # where the output channels are
    shape = [1] * w.dim()
    shape[out_dim] = -1
    conv.weight = nn.Parameter(w * scale.reshape(shape))
    b = conv.bias.detach() if conv.bias is not None else torch.zeros_like(shift)
    conv.bias = nn.Parameter(b * scale + shift)


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """A copy of ``model`` (eval mode) with each conv + BatchNorm pair merged into the conv."""
    m = copy.deepcopy(model).eval()
    folded = 0
    for module in m.modules():
        if isinstance(module, nn.Sequential):
            children = list(module._modules.items())
            for (_, a), (name_b, b) in zip(children, children[1:]):
                if isinstance(a, _CONVS) and isinstance(b, _BNS):
                    _fold(a, b)
                    module._modules[name_b] = nn.Identity()
                    folded += 1
        conv, bn = getattr(module, "deconv", None), getattr(module, "bn", None)
        if isinstance(conv, _CONVS) and isinstance(bn, _BNS):
            _fold(conv, bn)
            module.bn = nn.Identity()
            folded += 1
    m.folded_batchnorms = folded
    return m


def channels_last(model: nn.Module) -> nn.Module:
    """``model`` with its 3D cost regularisation in channels-last-3D memory format (in place)."""
    model.regularization.to(memory_format=torch.channels_last_3d)
    return model


def for_inference(model: nn.Module, options: Optional[InferenceOptions] = None,
                  channels_last_3d: bool = True) -> nn.Module:
    """The network as ``cider depth`` runs it: a copy in eval mode, BatchNorm folded, channels-last
    3D, whose forwards without gradients run the inference engine with ``options`` (None: the
    model's own :attr:`~..network.CIDER.inference_options`)."""
    m = fold_batchnorm(model)
    if options is not None:
        m.inference_options = options
    return channels_last(m) if channels_last_3d else m
