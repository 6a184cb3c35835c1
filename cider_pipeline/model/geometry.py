"""Depth sampling and plane-sweep homography warping.

Camera convention (the project's single convention)
---------------------------------------------------
* Extrinsics are world-to-camera: ``x_cam = R @ X_world + t`` with ``R``
  (3, 3) and ``t`` (3,).
* Intrinsics ``K`` are in pixels with COLMAP's pixel convention: the centre
  of the top-left pixel is at ``(0.5, 0.5)``, so pixel (row ``r``, col ``c``)
  has coordinates ``u = c + 0.5``, ``v = r + 0.5`` and the image covers
  ``[0, W] x [0, H]``.
* Depth is ``z`` along the optical axis (the third camera coordinate), not
  the distance along the ray.
* Resizing an image by a factor ``s`` scales ``fx, fy, cx, cy`` (and the
  skew) by exactly ``s`` (:func:`scale_intrinsics`).
* With this convention ``torch.nn.functional.grid_sample`` with
  ``align_corners=False`` uses exactly ``x_n = 2 u / W - 1`` and
  ``y_n = 2 v / H - 1``.

Depth sampling
--------------
``inverse=True``: ``d_j = ((1/dmin - 1/dmax) * j/(D-1) + 1/dmax)^-1`` for
``j = 0 .. D-1``, so ``d_0 = dmax`` and ``d_{D-1} = dmin`` and ``1/d`` is
evenly spaced. ``inverse=False``: ``d_j = dmin + (dmax - dmin) * j/(D-1)``.
The same formulas with a continuous ``j`` map a (sub-pixel) ordinal to a
depth (:func:`ordinal_to_depth`) and back (:func:`depth_to_ordinal`).
"""

from __future__ import annotations

from typing import Optional, Union

import torch
import torch.nn.functional as F
from torch import Tensor

Number = Union[float, int]

#: Points with camera depth ``z`` at or below this value (in the caller's
#: depth units) are treated as behind the source camera (invalid).
MIN_PROJECTED_DEPTH = 1e-6


def _check_num_depths(num_depths: int) -> int:
    if isinstance(num_depths, bool) or int(num_depths) != num_depths or num_depths < 2:
        raise ValueError(f"num_depths must be an integer >= 2, got {num_depths!r}")
    return int(num_depths)


def _range_like(x: Union[Tensor, Number], ref: Tensor) -> Tensor:
    """Broadcast a depth bound of shape (B,) (or scalar) against ``ref`` (B, ...)."""
    if not torch.is_tensor(x):
        return torch.as_tensor(x, dtype=ref.dtype, device=ref.device)
    x = x.to(device=ref.device)
    if not x.is_floating_point():
        x = x.to(ref.dtype)
    if x.dim() == 0:
        return x
    if x.dim() != 1:
        raise ValueError(f"depth bounds must be scalars or of shape (B,), got {tuple(x.shape)}")
    return x.reshape((-1,) + (1,) * (ref.dim() - 1))


def ordinal_to_depth(k: Tensor, dmin: Union[Tensor, Number], dmax: Union[Tensor, Number],
                     num_depths: int, inverse: bool = True) -> Tensor:
    """Map a (continuous) ordinal ``k`` in ``[0, D-1]`` to a depth.

    Args:
        k: ordinals of shape (B, ...) (e.g. (B, H, W) or (B, D)).
        dmin, dmax: depth bounds, tensors of shape (B,) (broadcast over the
            trailing dims of ``k``) or scalars.
        num_depths: number of hypotheses ``D`` (>= 2).
        inverse: inverse-depth sampling (``k = 0`` is ``dmax``) if True,
            linear sampling (``k = 0`` is ``dmin``) otherwise.
    """
    D = _check_num_depths(num_depths)
    if not k.is_floating_point():
        k = k.to(torch.get_default_dtype())
    dmin = _range_like(dmin, k)
    dmax = _range_like(dmax, k)
    s = k / (D - 1)
    if inverse:
        return 1.0 / ((1.0 / dmin - 1.0 / dmax) * s + 1.0 / dmax)
    return dmin + (dmax - dmin) * s


def depth_to_ordinal(depth: Tensor, dmin: Union[Tensor, Number], dmax: Union[Tensor, Number],
                     num_depths: int, inverse: bool = True) -> Tensor:
    """Exact inverse of :func:`ordinal_to_depth` (same arguments)."""
    D = _check_num_depths(num_depths)
    if not depth.is_floating_point():
        depth = depth.to(torch.get_default_dtype())
    dmin = _range_like(dmin, depth)
    dmax = _range_like(dmax, depth)
    if inverse:
        s = (1.0 / depth - 1.0 / dmax) / (1.0 / dmin - 1.0 / dmax)
    else:
        s = (depth - dmin) / (dmax - dmin)
    return s * (D - 1)


def depth_hypotheses(dmin: Union[Tensor, Number], dmax: Union[Tensor, Number], num_depths: int,
                     inverse: bool = True) -> Tensor:
    """Fronto-parallel plane depths ``d_j``, shape (B, D).

    ``dmin``/``dmax`` are tensors of shape (B,) or Python numbers / 0-d
    tensors (then B = 1). The dtype is that of the tensor bounds (float32 for
    plain numbers). See the module docstring for the formulas.
    """
    D = _check_num_depths(num_depths)
    tensors = [x for x in (dmin, dmax) if torch.is_tensor(x)]
    if tensors:
        ref = tensors[0]
        dtype = ref.dtype if ref.is_floating_point() else torch.float32
        device = ref.device
    else:
        dtype, device = torch.float32, torch.device("cpu")
    dmin_t = torch.as_tensor(dmin, dtype=dtype, device=device).reshape(-1)
    dmax_t = torch.as_tensor(dmax, dtype=dtype, device=device).reshape(-1)
    B = max(dmin_t.numel(), dmax_t.numel())
    dmin_t = dmin_t.expand(B)
    dmax_t = dmax_t.expand(B)
    j = torch.arange(D, dtype=dtype, device=device).unsqueeze(0).expand(B, D)
    return ordinal_to_depth(j, dmin_t, dmax_t, D, inverse=inverse)


def scale_intrinsics(K: Tensor, scale: float) -> Tensor:
    """Intrinsics of an image resized by ``scale`` (rows 0 and 1 times ``scale``).

    With the (0.5, 0.5)-centre pixel convention this is exact for a pure
    resampling: ``fx, fy, cx, cy`` (and skew) are multiplied by ``scale``.
    """
    K = K.clone()
    K[..., :2, :] = K[..., :2, :] * scale
    return K


#: Where the feature net's pixels sit: its two stride-2, 3x3, padding-1 convolutions centre
#: feature pixel k on image pixel 4k, i.e. at image coordinate 4k + 0.5, not 4k + 2 as a plain
#: 1/4 resize would.  In feature-pixel units that is a shift of +1.5 / 4 of the principal point.
FEATURE_STRIDE = 4
FEATURE_OFFSET = 1.5 / FEATURE_STRIDE


def feature_intrinsics(K: Tensor) -> Tensor:
    """Intrinsics of the feature maps (and of the output depth maps) for image intrinsics K.

    ``K / 4`` with the principal point moved by :data:`FEATURE_OFFSET`, so that feature
    pixel k (coordinate k + 0.5) is the ray through image coordinate 4k + 0.5, the centre
    of the feature net's receptive field.  Warping with these intrinsics is exact.
    """
    Kf = scale_intrinsics(K, 1.0 / FEATURE_STRIDE)
    Kf[..., 0, 2] = Kf[..., 0, 2] + FEATURE_OFFSET * K[..., 2, 2]
    Kf[..., 1, 2] = Kf[..., 1, 2] + FEATURE_OFFSET * K[..., 2, 2]
    return Kf


def source_rays(K_ref: Tensor, R_ref: Tensor, t_ref: Tensor, K_src: Tensor, R_src: Tensor, t_src: Tensor,
                H: int, W: int) -> tuple[Tensor, Tensor]:
    """The reference pixels' rays in a source camera: ``ray`` (B, 3, H W) and ``trans`` (B, 3)
    such that reference pixel ``(u, v) = (c + 0.5, r + 0.5)`` at depth ``d`` projects to the
    homogeneous source pixel ``ray d + trans``: ``K_src (R_rel X_ref + t_rel)`` with ``X_ref =
    d K_ref^-1 [u, v, 1]^T`` (:func:`homography_warp`; cameras as there, in one dtype)."""
    B = K_ref.shape[0]
    dtype, device = K_ref.dtype, K_ref.device
    R_rel = R_src @ R_ref.transpose(1, 2)
    t_rel = t_src - (R_rel @ t_ref.unsqueeze(-1)).squeeze(-1)
    rot = K_src @ R_rel @ torch.linalg.inv(K_ref)                   # (B, 3, 3)
    trans = (K_src @ t_rel.unsqueeze(-1)).view(B, 3)
    v, u = torch.meshgrid(torch.arange(H, dtype=dtype, device=device) + 0.5,
                          torch.arange(W, dtype=dtype, device=device) + 0.5, indexing="ij")
    pix = torch.stack((u.reshape(-1), v.reshape(-1), torch.ones(H * W, dtype=dtype, device=device)))
    return rot @ pix, trans


def homography_warp(src_feat: Tensor, K_ref: Tensor, R_ref: Tensor, t_ref: Tensor,
                    K_src: Tensor, R_src: Tensor, t_src: Tensor, depths: Tensor,
                    out_hw: Optional[tuple[int, int]] = None, return_mask: bool = False,
                    channels_last: bool = True):
    """Warp source features onto fronto-parallel planes of the reference camera.

    For each reference pixel ``(u, v) = (c + 0.5, r + 0.5)`` and depth
    hypothesis ``d``, the point ``X_ref = d K_ref^-1 [u, v, 1]^T`` (camera
    frame of the reference) is moved to the source camera frame with
    ``R_src R_ref^T (X_ref - t_ref) + t_src``, projected with ``K_src`` and the
    source feature map is sampled there bilinearly
    (``grid_sample(align_corners=False, padding_mode='zeros')``, i.e. zero
    outside the source image). Points with source depth ``z <=
    MIN_PROJECTED_DEPTH`` (behind the source camera) give zeros.

    Args:
        src_feat: (B, C, Hs, Ws) source features.
        K_ref, K_src: (B, 3, 3) intrinsics at the resolution of the reference
            output grid / the source feature map respectively.
        R_ref, R_src: (B, 3, 3) world-to-camera rotations.
        t_ref, t_src: (B, 3) world-to-camera translations.
        depths: (B, D) per-sample plane depths or (B, D, H, W) per-pixel
            depths of the reference pixels.
        out_hw: (H, W) of the reference grid. With (B, D) depths it
            defaults to the source size (Hs, Ws); with (B, D, H, W) depths it
            is taken from ``depths`` (and must agree if given).
        return_mask: also return a validity mask.
        channels_last: sample a CPU feature map in channels-last layout: the same
            values, faster (ATen's CPU bilinear sampler then reads each corner's C
            channels from one run of memory instead of C planes;
            ``tests/model/test_model_geometry.py``, docs/BENCHMARKS.md).

    Returns:
        ``warped`` (B, C, D, H, W), or ``(warped, mask)`` if ``return_mask``
        where ``mask`` (B, D, H, W) is True where the point is in front of
        the source camera and projects inside the source image extent
        ``[0, Ws] x [0, Hs]``.

    The computation is differentiable w.r.t. ``src_feat``, ``depths`` and the
    cameras and runs in the dtype of ``src_feat``.
    """
    if src_feat.dim() != 4:
        raise ValueError(f"src_feat must be (B, C, Hs, Ws), got {tuple(src_feat.shape)}")
    B, C, Hs, Ws = src_feat.shape
    dtype, device = src_feat.dtype, src_feat.device
    if depths.dim() == 2:
        D = depths.shape[1]
        H, W = (Hs, Ws) if out_hw is None else (int(out_hw[0]), int(out_hw[1]))
    elif depths.dim() == 4:
        D, H, W = depths.shape[1:]
        if out_hw is not None and (int(out_hw[0]), int(out_hw[1])) != (H, W):
            raise ValueError(f"out_hw {tuple(out_hw)} disagrees with per-pixel depths {tuple(depths.shape)}")
    else:
        raise ValueError(f"depths must be (B, D) or (B, D, H, W), got {tuple(depths.shape)}")
    if depths.shape[0] != B:
        raise ValueError(f"depths batch {depths.shape[0]} != features batch {B}")
    for name, m, shape in (("K_ref", K_ref, (B, 3, 3)), ("R_ref", R_ref, (B, 3, 3)), ("t_ref", t_ref, (B, 3)),
                           ("K_src", K_src, (B, 3, 3)), ("R_src", R_src, (B, 3, 3)), ("t_src", t_src, (B, 3))):
        if tuple(m.shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(m.shape)}")

    K_ref, R_ref, t_ref, K_src, R_src, t_src = (
        m.to(dtype=dtype, device=device) for m in (K_ref, R_ref, t_ref, K_src, R_src, t_src))
    depths = depths.to(dtype=dtype, device=device)

    ray, trans = source_rays(K_ref, R_ref, t_ref, K_src, R_src, t_src, H, W)
    ray, trans = ray.unsqueeze(2), trans.view(B, 3, 1, 1)          # (B, 3, 1, HW), (B, 3, 1, 1)
    if depths.dim() == 2:
        d = depths.view(B, 1, D, 1)
    else:
        d = depths.reshape(B, 1, D, H * W)
    p = ray * d + trans                                             # (B, 3, D, HW)

    z = p[:, 2]
    in_front = z > MIN_PROJECTED_DEPTH
    z_safe = torch.where(in_front, z, torch.ones_like(z))
    u_s = p[:, 0] / z_safe
    v_s = p[:, 1] / z_safe
    # Beyond one pixel outside the image the bilinear sample is exactly zero
    # (with zero gradient), so clamping to two pixels outside is lossless and
    # keeps huge coordinates away from grid_sample.
    outside = torch.full_like(u_s, -2.0)
    u_c = torch.where(in_front, u_s.clamp(-2.0, Ws + 2.0), outside)
    v_c = torch.where(in_front, v_s.clamp(-2.0, Hs + 2.0), outside)
    grid = torch.stack((2.0 * u_c / Ws - 1.0, 2.0 * v_c / Hs - 1.0), dim=-1)  # (B, D, HW, 2)
    if channels_last and src_feat.device.type == "cpu":
        src_feat = src_feat.contiguous(memory_format=torch.channels_last)
    warped = F.grid_sample(src_feat, grid.view(B, D * H, W, 2), mode="bilinear",
                           padding_mode="zeros", align_corners=False)
    warped = warped.view(B, C, D, H, W)
    if not return_mask:
        return warped
    mask = in_front & (u_s >= 0) & (u_s <= Ws) & (v_s >= 0) & (v_s <= Hs)
    return warped, mask.view(B, D, H, W)
