"""The packaged network weights (``cider.pt``, see MODEL_CARD.md beside it) and the loader
every stage that runs the network uses."""
from __future__ import annotations

from pathlib import Path

import torch

from ..model import CIDER, PRESETS
from ..model.checkpoint import CheckpointError, load_checkpoint
from ..utils import CiderError, file_fingerprint

PACKAGED = Path(__file__).parent / "cider.pt"


def load_network(checkpoint=None, variant: str | None = None):
    """The network and a description of its weights.

    ``checkpoint`` None means the packaged checkpoint; where none is packaged, the network
    of ``variant`` (default 'cider') gets seeded random weights and ``meta['random']`` is True.
    """
    path = Path(checkpoint) if checkpoint is not None else PACKAGED
    if checkpoint is None and not path.exists():
        torch.manual_seed(0)
        model = CIDER(PRESETS[variant or "cider"])
        return model, {"random": True, "checkpoint": None, "fingerprint": "random-seed0-" + (variant or "cider")}
    try:
        model, meta = load_checkpoint(path)
    except CheckpointError as e:
        raise CiderError(str(e)) from None
    meta = dict(meta or {})
    meta.update({"random": False, "checkpoint": str(path), "fingerprint": file_fingerprint(path)})
    return model, meta
