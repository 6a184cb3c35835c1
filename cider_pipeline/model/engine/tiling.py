"""Inference in overlapping spatial tiles, so that peak memory stays under a budget.

The 2D features of every view are computed on the whole image (one view at a time); the cost
volume, its regularisation and the depth regression are then run per tile of the reference
feature map.  A tile is its core (``tile`` feature pixels square, a multiple of 4 so that the
U-Nets' stride-2 grids coincide with the untiled run's) plus ``overlap`` feature pixels of
context on each side that lies inside the map; only the core is kept.  Warping a tile is
exact (the reference intrinsics are shifted by the tile's origin), so the results differ from
the untiled run only through the zero padding of the 3D convolutions at the tile's outer
border, which the overlap keeps away from the kept core (measured in
``tests/model/engine/test_engine_tiling.py`` and ``docs/BENCHMARKS.md``).

Memory model (:func:`estimate_bytes`): bytes per feature pixel per depth plane of the
forward's working memory (cost volume, regularisation, probabilities), measured with
``benchmarks/speed.py inference``, plus the features of the N views.
"""
from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from ..config import FEATURE_CHANNELS
from ..geometry import FEATURE_STRIDE, depth_hypotheses, feature_intrinsics
from ..regression import confidence_from_prob, regress_depth
from .inference import regularize
from .options import InferenceOptions
from .volume import cost_volume

#: Working memory of the no-grad forward per feature pixel and depth plane, in bytes (float32,
#: CPU, the streamed regularisation): above the peak RSS growth of ``benchmarks/speed.py
#: inference`` divided by h * w * D, feature net included, at the sizes docs/BENCHMARKS.md
#: reports.  Keys: the config's similarity.
BYTES_PER_VOXEL = {"agc": 160, "variance": 300}
#: Feature net working memory per feature pixel and view when all views run as one batch.
FEATURE_NET_BYTES = 1536   # two 8-channel full-resolution layers (16 image pixels each) + the input
#: Smallest tile core (feature pixels) tried before giving up.
MIN_TILE = 16
#: Default overlap (feature pixels of context on each side of a tile's core): the receptive field
#: of the cascade regularisation is +-28 feature pixels (+-16 with one U-Net), so with 32 the kept
#: core sees exactly what the untiled run sees and tiled equals untiled up to float rounding.
DEFAULT_OVERLAP = 32


def feature_bytes(h: int, w: int, num_views: int, one_view_at_a_time: bool = False) -> int:
    """The N views' features (h, w feature map) plus the feature net's working memory, for all
    views in one batch (:meth:`CIDER.forward`) or one view at a time (:func:`tiled_forward`)."""
    net_views = 1 if one_view_at_a_time else num_views
    return h * w * (num_views * FEATURE_CHANNELS * 4 + net_views * FEATURE_NET_BYTES)


def estimate_bytes(config, h: int, w: int, num_depths: int, num_views: int, tiled: bool = False) -> int:
    """Estimated peak working memory of a forward on an (h, w) feature map, or of one tile's
    cost volume and regularisation (``tiled``: the features are counted by :func:`plan_tile`)."""
    vol = h * w * num_depths * BYTES_PER_VOXEL[config.similarity]
    return vol if tiled else vol + feature_bytes(h, w, num_views)


def plan_tile(config, h: int, w: int, num_depths: int, num_views: int, budget: int,
              overlap: int = DEFAULT_OVERLAP) -> Optional[int]:
    """None when the untiled forward fits ``budget`` bytes, else the tile core size to use.

    Raises MemoryError when even a :data:`MIN_TILE` tile does not fit.
    """
    if estimate_bytes(config, h, w, num_depths, num_views) <= budget:
        return None
    avail = budget - feature_bytes(h, w, num_views, one_view_at_a_time=True)
    s = max(h, w)
    s = int(math.ceil(s / 8) * 8)
    while s >= MIN_TILE:
        th, tw = min(s, h) + 2 * overlap, min(s, w) + 2 * overlap
        if estimate_bytes(config, min(th, h), min(tw, w), num_depths, num_views, tiled=True) <= avail:
            return s
        s -= 8
    raise MemoryError(f"even a {MIN_TILE}x{MIN_TILE} tile with {overlap} pixels of overlap needs more than "
                      f"{budget / 2**30:.2f} GiB")


def _tiles(n: int, core: int, overlap: int):
    """(start, end, keep_start, keep_end) of the tiles along one axis (starts multiple of 4)."""
    out = []
    for c0 in range(0, n, core):
        c1 = min(n, c0 + core)
        s0 = max(0, c0 - overlap)
        s0 -= s0 % FEATURE_STRIDE
        s1 = min(n, c1 + overlap)
        out.append((s0, s1, c0, c1))
    return out


@torch.inference_mode()
def tiled_forward(model, images: Tensor, K: Tensor, R: Tensor, t: Tensor, depth_min, depth_max,
                  num_depths: int, tile: int, overlap: int = DEFAULT_OVERLAP,
                  options: Optional[InferenceOptions] = None) -> dict:
    """``model``'s eval-mode depth and confidence (B, h, w), computed in tiles.

    ``tile``: core size in feature pixels (a multiple of 4); ``overlap``: context kept around
    each core (a multiple of 4 is best); ``options``: the engine's (None: the model's
    :attr:`~..network.CIDER.inference_options`).  Arguments otherwise as :meth:`CIDER.forward`.
    """
    if tile % FEATURE_STRIDE:
        raise ValueError(f"tile must be a multiple of {FEATURE_STRIDE}, got {tile}")
    options = model.inference_options if options is None else options
    cfg = model.config
    p = next(model.parameters())
    dtype, device = p.dtype, p.device
    B, N, _, H, W = images.shape
    D = int(num_depths)
    feats = []
    for i in range(N):  # one view at a time: the feature net's full-resolution layers are large
        feats.append(model.features(images[:, i:i + 1], channels_last=True)[:, 0])
    h, w = feats[0].shape[-2:]
    Kf = feature_intrinsics(K.to(device=device, dtype=dtype))
    R = R.to(device=device, dtype=dtype)
    t = t.to(device=device, dtype=dtype)
    dmin = torch.as_tensor(depth_min, dtype=dtype, device=device).reshape(-1).expand(B)
    dmax = torch.as_tensor(depth_max, dtype=dtype, device=device).reshape(-1).expand(B)
    depth_values = depth_hypotheses(dmin, dmax, D, inverse=cfg.inverse)
    depth = torch.zeros(B, h, w, dtype=dtype, device=device)
    conf = torch.zeros(B, h, w, dtype=dtype, device=device)
    srcs = feats[1:]
    for y0, y1, cy0, cy1 in _tiles(h, tile, overlap):
        for x0, x1, cx0, cx1 in _tiles(w, tile, overlap):
            Kt = Kf[:, 0].clone()
            Kt[:, 0, 2] -= x0 * Kt[:, 2, 2]
            Kt[:, 1, 2] -= y0 * Kt[:, 2, 2]
            ref = feats[0][:, :, y0:y1, x0:x1]
            cost = [cost_volume(ref, srcs, Kt, R[:, 0], t[:, 0], Kf[:, 1:], R[:, 1:], t[:, 1:],
                                depth_values, similarity=cfg.similarity, groups=cfg.groups, options=options)]
            logits = regularize(model.regularization, cost, False, options)[-1]   # empties the list
            prob = F.softmax(logits, dim=1)
            del logits
            d, k = regress_depth(prob, dmin, dmax, inverse=cfg.inverse)
            c = confidence_from_prob(prob, k)
            del prob
            ky, kx = slice(cy0 - y0, cy1 - y0), slice(cx0 - x0, cx1 - x0)
            depth[:, cy0:cy1, cx0:cx1] = d[:, ky, kx]
            conf[:, cy0:cy1, cx0:cx1] = c[:, ky, kx]
    return {"depth": depth, "confidence": conf}
