"""Self-supervised losses for CIDER: photometric consistency, smoothness, sparse depth.

Used by ``cider adapt`` (fine-tuning on a workspace's own photos, no ground truth) and by
self-supervised batches in ``cider train``.  Everything here is plain torch, no I/O.

Photometric consistency: every source image is warped onto the reference through the
predicted depth (:func:`~.geometry.homography_warp` with per-pixel depths, so the warp is the
same exact geometry the cost volume uses) and compared with the reference by

    cost = alpha * (1 - SSIM) / 2 + (1 - alpha) * |I_ref - I_warp| + beta * |grad I_ref - grad I_warp|

(per pixel, averaged over colour channels; SSIM on 3x3 windows).  Sources are aggregated
per pixel by the mean of the ``k`` smallest costs among the sources that see the pixel
(``best_k``), so a source that is occluded or out of view at a pixel does not punish a
correct depth there.

Smoothness: edge-aware first-order smoothness of the mean-normalised inverse depth
(``|d/dx (1/z) / mean(1/z)| * exp(-|d/dx I|)``), at the depth map's resolution.

Sparse depth: relative error ``|z_pred - z| / z`` at SfM keypoints of the reference view
whose depth ``z`` the cameras give (same scale as the cameras, so no scale ambiguity).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from .geometry import FEATURE_STRIDE, homography_warp
from .loss import DEFAULT_LOSS_WEIGHTS


@dataclass
class SelfSupWeights:
    """Weights of the self-supervised loss terms (see the module docstring)."""

    ssim_alpha: float = 0.85    # share of SSIM in the photometric cost (the rest is L1)
    gradient: float = 0.5       # weight of the image-gradient L1 term
    best_k: int = 2             # sources averaged per pixel (the k best)
    invalid_cost: float = 0.5   # cost of a source that does not see the pixel (see best_k_mean)
    smoothness: float = 0.01    # edge-aware smoothness
    sparse: float = 1.0         # relative depth error at SfM keypoints


def upsample_depth(depth: Tensor, height: int, width: int) -> Tensor:
    """(B, h, w) depth at feature resolution -> (B, H, W) at image resolution.

    Feature pixel k sits on image pixel 4k (see :data:`~.geometry.FEATURE_OFFSET`), so image
    pixel i takes the value at feature index i / 4, interpolated bilinearly (clamped at the
    border).  Differentiable.
    """
    B, h, w = depth.shape
    dev, dt = depth.device, depth.dtype
    xs = torch.arange(width, device=dev, dtype=dt) / FEATURE_STRIDE
    ys = torch.arange(height, device=dev, dtype=dt) / FEATURE_STRIDE
    gx = 2.0 * xs / max(w - 1, 1) - 1.0 if w > 1 else torch.zeros_like(xs)
    gy = 2.0 * ys / max(h - 1, 1) - 1.0 if h > 1 else torch.zeros_like(ys)
    grid = torch.stack(torch.meshgrid(gy, gx, indexing="ij")[::-1], dim=-1)  # (H, W, 2) as (x, y)
    out = F.grid_sample(depth.unsqueeze(1), grid.unsqueeze(0).expand(B, -1, -1, -1), mode="bilinear",
                        padding_mode="border", align_corners=True)
    return out[:, 0]


def ssim(x: Tensor, y: Tensor, c1: float = 0.01 ** 2, c2: float = 0.03 ** 2) -> Tensor:
    """Per-pixel SSIM of (B, C, H, W) images in [0, 1] on 3x3 windows (reflection padded)."""
    xp = F.pad(x, (1, 1, 1, 1), mode="reflect")
    yp = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mx, my = F.avg_pool2d(xp, 3, 1), F.avg_pool2d(yp, 3, 1)
    sx = F.avg_pool2d(xp * xp, 3, 1) - mx * mx
    sy = F.avg_pool2d(yp * yp, 3, 1) - my * my
    sxy = F.avg_pool2d(xp * yp, 3, 1) - mx * my
    num = (2 * mx * my + c1) * (2 * sxy + c2)
    den = (mx * mx + my * my + c1) * (sx + sy + c2)
    return (num / den).clamp(-1, 1)


def _gradients(img: Tensor) -> tuple[Tensor, Tensor]:
    gx = F.pad(img[..., :, 1:] - img[..., :, :-1], (0, 1, 0, 0))
    gy = F.pad(img[..., 1:, :] - img[..., :-1, :], (0, 0, 0, 1))
    return gx, gy


def photometric_cost(ref: Tensor, warped: Tensor, alpha: float = 0.85, gradient: float = 0.5) -> Tensor:
    """(B, C, H, W) reference and warped source -> (B, H, W) per-pixel cost (0 when equal)."""
    l1 = (ref - warped).abs().mean(1)
    d_ssim = ((1 - ssim(ref, warped)) / 2).mean(1)
    cost = alpha * d_ssim + (1 - alpha) * l1
    if gradient:
        rgx, rgy = _gradients(ref)
        wgx, wgy = _gradients(warped)
        cost = cost + gradient * 0.5 * ((rgx - wgx).abs() + (rgy - wgy).abs()).mean(1)
    return cost


def warp_sources(images: Tensor, K: Tensor, R: Tensor, t: Tensor, depth: Tensor) -> tuple[Tensor, Tensor]:
    """Warp every source image onto the reference through a per-pixel reference depth.

    ``images`` (B, N, 3, H, W) with view 0 the reference; ``K, R, t`` as for the network (K at
    image resolution); ``depth`` (B, H, W) at image resolution.  Returns ``warped`` (B, N-1, 3,
    H, W) and ``valid`` (B, N-1, H, W): the point is in front of the source and inside it.
    """
    B, N = images.shape[:2]
    warped, valid = [], []
    d = depth.unsqueeze(1)
    for j in range(1, N):
        w, m = homography_warp(images[:, j], K[:, 0], R[:, 0], t[:, 0], K[:, j], R[:, j], t[:, j], d,
                               return_mask=True)
        warped.append(w[:, :, 0])
        valid.append(m[:, 0])
    return torch.stack(warped, 1), torch.stack(valid, 1)


def best_k_mean(costs: Tensor, valid: Tensor, k: int,
                invalid_cost: Optional[float] = None) -> tuple[Tensor, Tensor]:
    """Per pixel, the mean of the ``k`` smallest costs among the sources.

    ``costs``, ``valid``: (B, S, H, W).  With ``invalid_cost`` None, only valid sources count:
    a pixel is valid when at least one source sees it (then fewer than k may be averaged).
    With ``invalid_cost`` c, a source that does not see the pixel costs c and every pixel
    counts: a depth that pushes a badly matching pixel out of every source's view is then
    not rewarded for it (with a mean over valid pixels only it would be, which biases
    self-supervised depth towards whatever moves hard pixels out of view).
    Returns ``(cost, pixel_valid)`` of shape (B, H, W).
    """
    S = costs.shape[1]
    k = max(1, min(int(k), S))
    if invalid_cost is not None:
        c = torch.where(valid, costs, torch.full_like(costs, float(invalid_cost)))
        best, _ = torch.topk(c, k, dim=1, largest=False)
        return best.mean(1), torch.ones_like(best[:, 0], dtype=torch.bool)
    big = torch.finfo(costs.dtype).max / 4
    c = torch.where(valid, costs, torch.full_like(costs, big))
    best, idx = torch.topk(c, k, dim=1, largest=False)
    ok = torch.gather(valid, 1, idx)
    n = ok.sum(1)
    total = torch.where(ok, best, torch.zeros_like(best)).sum(1)
    return total / n.clamp(min=1), n > 0


def photometric_loss(images: Tensor, K: Tensor, R: Tensor, t: Tensor, depth_lowres: Tensor,
                     w: SelfSupWeights = SelfSupWeights(), mask: Optional[Tensor] = None) -> Tensor:
    """Mean robust photometric cost of a (B, h, w) feature-resolution depth map (scalar)."""
    H, W = images.shape[-2:]
    depth = upsample_depth(depth_lowres, H, W)
    warped, valid = warp_sources(images, K, R, t, depth)
    ref = images[:, 0]
    costs = torch.stack([photometric_cost(ref, warped[:, j], w.ssim_alpha, w.gradient)
                         for j in range(warped.shape[1])], 1)
    cost, ok = best_k_mean(costs, valid, w.best_k, w.invalid_cost)
    if mask is not None:
        ok = ok & mask
    n = ok.sum().clamp(min=1).to(cost.dtype)
    return torch.where(ok, cost, torch.zeros_like(cost)).sum() / n


def smoothness_loss(depth_lowres: Tensor, ref_image: Tensor) -> Tensor:
    """Edge-aware smoothness of the mean-normalised inverse depth (scalar).

    ``depth_lowres`` (B, h, w); ``ref_image`` (B, 3, H, W), average-pooled to (h, w).
    """
    h, w = depth_lowres.shape[-2:]
    img = F.adaptive_avg_pool2d(ref_image, (h, w))
    disp = 1.0 / depth_lowres.clamp(min=1e-12)
    disp = disp / disp.mean(dim=(-2, -1), keepdim=True).clamp(min=1e-12)
    dx = (disp[..., :, 1:] - disp[..., :, :-1]).abs()
    dy = (disp[..., 1:, :] - disp[..., :-1, :]).abs()
    ix = (img[..., :, 1:] - img[..., :, :-1]).abs().mean(1)
    iy = (img[..., 1:, :] - img[..., :-1, :]).abs().mean(1)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def keypoint_rel_errors(depth_lowres: Tensor, points_uv: Sequence[Tensor], points_z: Sequence[Tensor]) -> Tensor:
    """Relative depth errors ``|d - z| / z`` at keypoints, all samples concatenated (P,).

    ``points_uv[b]`` (P_b, 2) are image coordinates (pixel centres at +0.5) of the network
    input of sample b; ``points_z[b]`` (P_b,) their depths.  The depth map is sampled
    bilinearly at feature index (u - 0.5) / 4 (see :func:`upsample_depth`).
    """
    B, h, w = depth_lowres.shape
    errs = []
    for b in range(B):
        uv, z = points_uv[b], points_z[b]
        if uv is None or len(uv) == 0:
            continue
        fx = (uv[:, 0] - 0.5) / FEATURE_STRIDE
        fy = (uv[:, 1] - 0.5) / FEATURE_STRIDE
        grid = torch.stack((2 * fx / max(w - 1, 1) - 1, 2 * fy / max(h - 1, 1) - 1), -1)
        d = F.grid_sample(depth_lowres[b][None, None], grid.view(1, 1, -1, 2).to(depth_lowres.dtype),
                          mode="bilinear", padding_mode="border", align_corners=True).view(-1)
        errs.append(((d - z) / z).abs())
    return torch.cat(errs) if errs else depth_lowres.new_zeros(0)


def sparse_loss(depth_lowres: Tensor, points_uv: Sequence[Tensor], points_z: Sequence[Tensor]) -> Tensor:
    """Mean relative depth error at keypoints (scalar; 0 without keypoints); see
    :func:`keypoint_rel_errors`."""
    e = keypoint_rel_errors(depth_lowres, points_uv, points_z)
    return e.mean() if e.numel() else depth_lowres.sum() * 0


def selfsup_loss(depths: Sequence[Tensor], images: Tensor, K: Tensor, R: Tensor, t: Tensor,
                 w: SelfSupWeights = SelfSupWeights(), points_uv: Optional[Sequence[Tensor]] = None,
                 points_z: Optional[Sequence[Tensor]] = None,
                 head_weights: Optional[Sequence[float]] = None) -> tuple[Tensor, dict]:
    """The weighted self-supervised loss over all heads (``out['depths']``, weights 0.5/0.5/0.7).

    Returns ``(total, terms)``; ``terms`` holds the last head's photometric, smoothness and
    sparse terms as floats (for logging).
    """
    depths = list(depths)
    if head_weights is None:
        head_weights = DEFAULT_LOSS_WEIGHTS[len(DEFAULT_LOSS_WEIGHTS) - len(depths):]
    total = None
    terms = {}
    for hw, d in zip(head_weights, depths):
        photo = photometric_loss(images, K, R, t, d, w)
        smooth = smoothness_loss(d, images[:, 0]) if w.smoothness else d.sum() * 0
        if w.sparse and points_uv is not None:
            sp = sparse_loss(d, points_uv, points_z)
        else:
            sp = d.sum() * 0
        loss = photo + w.smoothness * smooth + w.sparse * sp
        total = hw * loss if total is None else total + hw * loss
        terms = {"photometric": float(photo.detach()), "smoothness": float(smooth.detach()),
                 "sparse": float(sp.detach())}
    return total, terms
