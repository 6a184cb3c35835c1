"""Exponential moving average of a network's weights (``cider adapt --ema``, ``cider train --ema``)."""
from __future__ import annotations

import torch


@torch.no_grad()
def update_ema(shadow: torch.nn.Module, model: torch.nn.Module, decay: float, buffers: bool = False) -> None:
    """``shadow <- decay * shadow + (1 - decay) * model``, parameter by parameter.

    ``buffers``: also average the floating-point buffers (batch norm's running statistics, which
    training moves) and copy the others (``num_batches_tracked``); off where batch norm is frozen
    (``cider adapt``), so the shadow's statistics stay bit for bit those of the start.
    """
    for a, p in zip(shadow.parameters(), model.parameters()):
        a.mul_(decay).add_(p, alpha=1 - decay)
    if buffers:
        for a, b in zip(shadow.buffers(), model.buffers()):
            if a.dtype.is_floating_point:
                a.mul_(decay).add_(b, alpha=1 - decay)
            else:
                a.copy_(b)
