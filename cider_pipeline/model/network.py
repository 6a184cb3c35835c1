"""The CIDER network (Xu & Tao, AAAI 2020) and its ablation variants.

Layer numbering (see docs/MODEL.md for the full table):

* 1-8: 2D feature net (MVSNet layout with 3x3 kernels), 32 channels at 1/4
  resolution, weights shared by all views.
* cost volume: average group-wise correlation (G channels) or variance (32).
* 9-12: 3D residual block (C channels).
* 13-18: 3D U-Net 1; 19-24: 3D U-Net 2 (``cascade`` only).
* 25, 26, 27: output heads (1-channel cost volumes) after the residual block,
  U-Net 1 and U-Net 2. ``single`` has heads 25 and 26 (26 is its output).

This module is the network's definition: its layers and the plain forward that training and
autograd use.  Without gradients the forward runs the inference engine beside it
(:mod:`.engine`) with the options stored on the network (:attr:`CIDER.inference_options`).
No I/O happens here; see :mod:`.checkpoint` for saving/loading.
"""

from __future__ import annotations

from typing import Optional, Union

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from . import engine
from .config import FEATURE_CHANNELS, ModelConfig
from .cost_volume import build_cost_volume
from .geometry import FEATURE_STRIDE, Number, depth_hypotheses, feature_intrinsics
from .regression import confidence_from_prob, regress_depth


class ConvBnReLU2d(nn.Sequential):
    """3x3 conv (no bias) + BatchNorm + ReLU."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__(nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class ConvBn3d(nn.Sequential):
    """3x3x3 conv (no bias) + BatchNorm, optional ReLU."""

    def __init__(self, cin: int, cout: int, stride: int = 1, relu: bool = True):
        layers = [nn.Conv3d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.BatchNorm3d(cout)]
        if relu:
            layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)


class DeconvBn3d(nn.Module):
    """3x3x3 transposed conv, stride 2 (no bias) + BatchNorm.

    The output size is given at call time (the size of the skip tensor), so
    odd D, H, W are handled exactly.
    """

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.deconv = nn.ConvTranspose3d(cin, cout, 3, stride=2, padding=1, bias=False)
        self.bn = nn.BatchNorm3d(cout)

    def forward(self, x: Tensor, size: torch.Size) -> Tensor:
        return self.bn(self.deconv(x, output_size=list(size)))


class FeatureNet(nn.Module):
    """Layers 1-8: channels 8, 8, 16, 16, 16, 32, 32, 32; layers 3 and 6 stride 2.

    Layers 1-7 are 3x3 conv + BN + ReLU, layer 8 a plain 3x3 conv (with
    bias). Input (B, 3, H, W) -> (B, 32, ceil(H/4), ceil(W/4)).
    """

    def __init__(self):
        super().__init__()
        self.layers = nn.Sequential(
            ConvBnReLU2d(3, 8),            # 1
            ConvBnReLU2d(8, 8),            # 2
            ConvBnReLU2d(8, 16, stride=2),  # 3
            ConvBnReLU2d(16, 16),          # 4
            ConvBnReLU2d(16, 16),          # 5
            ConvBnReLU2d(16, 32, stride=2),  # 6
            ConvBnReLU2d(32, 32),          # 7
            nn.Conv2d(32, FEATURE_CHANNELS, 3, padding=1),  # 8
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(x)


class ResidualBlock3D(nn.Module):
    """Layers 9-12 (GwcNet's dres0 + dres1).

    ``y10 = L10(L9(x))``, ``out = L12(L11(y10)) + y10`` (L12 has no ReLU, no
    ReLU after the sum, as in GwcNet).
    """

    def __init__(self, cin: int, c: int):
        super().__init__()
        self.conv9 = ConvBn3d(cin, c)
        self.conv10 = ConvBn3d(c, c)
        self.conv11 = ConvBn3d(c, c)
        self.conv12 = ConvBn3d(c, c, relu=False)

    def forward(self, x: Tensor) -> Tensor:
        y = self.conv10(self.conv9(x))
        return self.conv12(self.conv11(y)).add_(y)      # in place: the sum's backward needs no input


class UNet3D(nn.Module):
    """Six-layer 3D U-Net / hourglass (layers 13-18, resp. 19-24).

    ``c1 = L1(x)`` (stride 2), ``c2 = L2(c1)``, ``c3 = L3(c2)`` (stride 2),
    ``c4 = L4(c3)``, ``c5 = relu(L5(c4) + c2)`` (deconv), ``out = relu(L6(c5)
    + x)`` (deconv). Works for any D, H, W >= 1.
    """

    def __init__(self, c: int, c1: int, c2: int):
        super().__init__()
        self.conv1 = ConvBn3d(c, c1, stride=2)
        self.conv2 = ConvBn3d(c1, c1)
        self.conv3 = ConvBn3d(c1, c2, stride=2)
        self.conv4 = ConvBn3d(c2, c2)
        self.conv5 = DeconvBn3d(c2, c1)
        self.conv6 = DeconvBn3d(c1, c)

    def forward(self, x: Tensor) -> Tensor:
        c2 = self.conv2(self.conv1(x))
        c4 = self.conv4(self.conv3(c2))
        # in place on the fresh deconv + BN outputs (their backward does not need them)
        c5 = F.relu_(self.conv5(c4, c2.shape[2:]).add_(c2))
        del c2, c4
        return F.relu_(self.conv6(c5, x.shape[2:]).add_(x))


class CostRegularization(nn.Module):
    """Residual block, 1 or 2 cascaded U-Nets and one head after each stage.

    Each head (layers 25-27) is a 3x3x3 conv to 1 channel (no BN/ReLU/bias;
    a bias would cancel in the softmax).
    """

    def __init__(self, cin: int, c: int, unet_channels: tuple[int, int], num_unets: int):
        super().__init__()
        self.res = ResidualBlock3D(cin, c)
        self.unets = nn.ModuleList(UNet3D(c, *unet_channels) for _ in range(num_unets))
        self.heads = nn.ModuleList(nn.Conv3d(c, 1, 3, padding=1, bias=False) for _ in range(num_unets + 1))

    def forward(self, cost: Tensor, all_heads: bool = True) -> list[Tensor]:
        """(B, Cin, D, H, W) -> list of (B, D, H, W) logits, one per head (or only the last)."""
        x = self.res(cost)
        outs = []
        for i, unet in enumerate(self.unets):
            if all_heads:
                outs.append(self.heads[i](x).squeeze(1))
            x = unet(x)
        outs.append(self.heads[-1](x).squeeze(1))
        return outs


def _bounds(x: Union[Tensor, Number], B: int, dtype: torch.dtype, device: torch.device, name: str) -> Tensor:
    x = torch.as_tensor(x, dtype=dtype, device=device).reshape(-1)
    if x.numel() == 1:
        x = x.expand(B)
    if x.shape != (B,):
        raise ValueError(f"{name} must be of shape ({B},), got {tuple(x.shape)}")
    return x


def normalize_images(images: Tensor, eps: float = 1e-8) -> Tensor:
    """Per image and per channel ``(x - mean) / sqrt(var + eps)`` over H, W (population var)."""
    mean = images.mean(dim=(-2, -1), keepdim=True)
    var = images.var(dim=(-2, -1), keepdim=True, unbiased=False)
    return (images - mean) / torch.sqrt(var + eps)


class CIDER(nn.Module):
    """Correlation cost volume + Inverse DEpth Regression MVS network.

    ``CIDER(config)`` builds any of the ablation variants of
    :class:`~.config.ModelConfig` (see :data:`~.config.PRESETS`).
    """

    def __init__(self, config: Optional[ModelConfig] = None):
        super().__init__()
        self.config = config if config is not None else ModelConfig()
        cfg = self.config
        self.feature = FeatureNet()
        self.regularization = CostRegularization(cfg.cost_channels, cfg.base_channels, cfg.unet_channels,
                                                 num_unets=2 if cfg.filtering == "cascade" else 1)
        #: how a forward without gradients runs (:func:`.engine.logits`); set by
        #: :func:`.engine.for_inference`
        self.inference_options = engine.InferenceOptions()

    def features(self, images: Tensor, channels_last: bool = False) -> Tensor:
        """(B, N, 3, H, W) images -> (B, N, 32, H/4, W/4) features: each image normalised
        (:func:`normalize_images`), all views through the feature net as one batch.

        ``channels_last``: on the CPU, the images in channels-last layout, which oneDNN's 2D
        convolutions run faster (the 3-channel first layers most: docs/BENCHMARKS.md); the
        same values to float rounding.
        """
        p = next(self.parameters())
        B, N, _, H, W = images.shape
        x = normalize_images(images.to(device=p.device, dtype=p.dtype)).reshape(B * N, 3, H, W)
        if channels_last and x.device.type == "cpu":
            x = x.contiguous(memory_format=torch.channels_last)
        feats = self.feature(x)
        return feats.view(B, N, *feats.shape[1:])

    def cost_volume(self, images: Tensor, K: Tensor, R: Tensor, t: Tensor, depth_values: Tensor) -> Tensor:
        """Normalise the images, extract features and build the cost volume of view 0.

        Arguments as in :meth:`forward` (``K`` at image resolution, scaled
        here by 1/4 for the features) plus ``depth_values`` (B, D) or (B, D,
        h, w). Returns (B, G, D, h, w) for ``agc``, (B, 32, D, h, w) for
        ``variance``. No input validation (done by :meth:`forward`).
        """
        cfg = self.config
        p = next(self.parameters())
        dtype, device = p.dtype, p.device
        feats = self.features(images)
        Kf = feature_intrinsics(K.to(device=device, dtype=dtype))
        R = R.to(device=device, dtype=dtype)
        t = t.to(device=device, dtype=dtype)
        return build_cost_volume(feats[:, 0], feats[:, 1:], Kf[:, 0], R[:, 0], t[:, 0],
                                 Kf[:, 1:], R[:, 1:], t[:, 1:], depth_values.to(device=device, dtype=dtype),
                                 similarity=cfg.similarity, groups=cfg.groups)

    def forward(self, images: Tensor, K: Tensor, R: Tensor, t: Tensor,
                depth_min: Union[Tensor, Number], depth_max: Union[Tensor, Number], num_depths: int,
                all_heads: Optional[bool] = None) -> dict:
        """Estimate the depth map of view 0 (the reference).

        Args:
            images: (B, N, 3, H, W) RGB in [0, 1], N >= 2; H and W must be
                multiples of 4 (any multiple of 4 works: the U-Nets handle odd
                sizes). The network normalises each image per channel itself.
            K: (B, N, 3, 3) intrinsics at IMAGE resolution (COLMAP pixel
                convention, see :mod:`.geometry`); scaled by 1/4 internally.
            R: (B, N, 3, 3), t: (B, N, 3) world-to-camera extrinsics.
            depth_min, depth_max: (B,) tensors (or scalars), 0 < min < max.
            num_depths: number of plane hypotheses D >= 2.
            all_heads: compute every head's depth (needed for the loss).
                Default: ``self.training``; in eval mode only the last head is
                evaluated.

        Returns:
            dict with, at feature resolution (H/4, W/4):
            ``'depth'`` (B, h, w) of the last head; ``'confidence'`` (B, h, w)
            (:func:`confidence_from_prob` of the last head); ``'ordinal'`` (B,
            h, w) sub-pixel ordinal ``k`` of the last head; ``'depths'`` list
            of per-head depth maps (all heads if ``all_heads``, else only the
            last); ``'prob'`` (B, D, h, w) last head's probability volume;
            ``'depth_values'`` (B, D) the hypotheses.

        With gradients the layers run as defined here (training, autograd).  Without them
        (``torch.no_grad``, ``torch.inference_mode``) the cost volume and its regularisation run
        on the inference engine with :attr:`inference_options` (:func:`.engine.logits`: the volume
        in depth chunks, the regularisation in depth slabs in eval mode): the same values to
        float rounding (``tests/model/engine/``), a fraction of the memory.
        """
        cfg = self.config
        if all_heads is None:
            all_heads = self.training
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, N, 3, H, W), got {tuple(images.shape)}")
        B, N, _, H, W = images.shape
        if N < 2:
            raise ValueError(f"need N >= 2 views (reference + sources), got N={N}")
        if H % FEATURE_STRIDE or W % FEATURE_STRIDE:
            raise ValueError(f"image size {H}x{W} must be a multiple of {FEATURE_STRIDE} (pad the input)")
        for name, m, shape in (("K", K, (B, N, 3, 3)), ("R", R, (B, N, 3, 3)), ("t", t, (B, N, 3))):
            if tuple(m.shape) != shape:
                raise ValueError(f"{name} must have shape {shape}, got {tuple(m.shape)}")
        if isinstance(num_depths, bool) or int(num_depths) != num_depths or num_depths < 2:
            raise ValueError(f"num_depths must be an integer >= 2, got {num_depths!r}")
        D = int(num_depths)

        p = next(self.parameters())
        dtype, device = p.dtype, p.device
        dmin = _bounds(depth_min, B, dtype, device, "depth_min")
        dmax = _bounds(depth_max, B, dtype, device, "depth_max")
        if bool((dmin <= 0).any()) or bool((dmax <= dmin).any()):
            raise ValueError("depth range must satisfy 0 < depth_min < depth_max")

        depth_values = depth_hypotheses(dmin, dmax, D, inverse=cfg.inverse)
        if torch.is_grad_enabled():
            logits = self.regularization(self.cost_volume(images, K, R, t, depth_values), all_heads=all_heads)
        else:
            logits = engine.logits(self, images, K, R, t, depth_values, all_heads, self.inference_options)
        depths = []
        prob = k = None
        for lg in logits:
            prob = F.softmax(lg, dim=1)
            depth, k = regress_depth(prob, dmin, dmax, inverse=cfg.inverse)
            depths.append(depth)
        confidence = confidence_from_prob(prob, k)
        return {"depth": depths[-1], "confidence": confidence, "ordinal": k, "depths": depths,
                "prob": prob, "depth_values": depth_values}


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (BatchNorm affine weights included, buffers not)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)
