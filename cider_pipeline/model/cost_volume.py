"""Cost volume construction: average group-wise correlation and variance.

Both metrics are accumulated source view by source view, so at most one
warped source volume (B, C, D, H, W) is alive at a time (plus the running
sums), never the stack of all N-1 warped volumes.  This is the autograd path
that training uses; inference builds the same volume in depth chunks, in place
(:func:`.engine.volume.cost_volume`).
"""

from __future__ import annotations

from typing import Sequence, Union

from torch import Tensor

from .geometry import homography_warp


def group_correlation(ref_feat: Tensor, warped: Tensor, groups: int) -> Tensor:
    """Group-wise correlation of a reference map with one warped source volume.

    Args:
        ref_feat: (B, C, H, W) reference features.
        warped: (B, C, D, H, W) source features warped onto the reference planes.
        groups: number of groups G (must divide C).

    Returns:
        (B, G, D, H, W): per group the inner product of the C/G channels
        divided by C/G (i.e. the mean over the group's channels).
    """
    B, C, D, H, W = warped.shape
    if ref_feat.shape != (B, C, H, W):
        raise ValueError(f"ref_feat {tuple(ref_feat.shape)} does not match warped {tuple(warped.shape)}")
    if C % groups != 0:
        raise ValueError(f"groups={groups} must divide the channel count {C}")
    prod = ref_feat.unsqueeze(2) * warped
    return prod.view(B, groups, C // groups, D, H, W).mean(dim=2)


def build_cost_volume(ref_feat: Tensor, src_feats: Union[Tensor, Sequence[Tensor]],
                      K_ref: Tensor, R_ref: Tensor, t_ref: Tensor,
                      K_src: Tensor, R_src: Tensor, t_src: Tensor, depths: Tensor,
                      similarity: str = "agc", groups: int = 8) -> Tensor:
    """Plane-sweep cost volume of the reference view.

    Args:
        ref_feat: (B, C, H, W) reference features.
        src_feats: (B, S, C, Hs, Ws) tensor or a sequence of S (B, C, Hs, Ws)
            tensors (S = N - 1 >= 1 source views).
        K_ref, R_ref, t_ref: (B, 3, 3), (B, 3, 3), (B, 3) reference camera
            (K at the feature resolution; see :mod:`.geometry` for the
            convention).
        K_src, R_src, t_src: (B, S, 3, 3), (B, S, 3, 3), (B, S, 3) source cameras.
        depths: (B, D) or (B, D, H, W) hypotheses.
        similarity: ``'agc'``: mean over the S sources of
            :func:`group_correlation` -> (B, G, D, H, W); ``'variance'``:
            population variance (divide by N) over the N = S + 1 feature
            volumes (the reference volume is the reference map repeated
            along D) -> (B, C, D, H, W), computed as E[x^2] - E[x]^2 from
            running sums.
        groups: G for ``'agc'``.
    """
    srcs = source_features(src_feats, K_src, R_src, t_src)
    S = len(srcs)
    H, W = ref_feat.shape[-2:]

    if similarity == "agc":
        acc = None
        for s in range(S):
            warped = homography_warp(srcs[s], K_ref, R_ref, t_ref, K_src[:, s], R_src[:, s], t_src[:, s],
                                     depths, out_hw=(H, W))
            corr = group_correlation(ref_feat, warped, groups)
            del warped
            acc = corr if acc is None else acc + corr
        return acc / S

    if similarity == "variance":
        ref_vol = ref_feat.unsqueeze(2)                     # (B, C, 1, H, W), broadcast over D
        vol_sum = ref_vol
        vol_sq = ref_vol * ref_vol
        for s in range(S):
            warped = homography_warp(srcs[s], K_ref, R_ref, t_ref, K_src[:, s], R_src[:, s], t_src[:, s],
                                     depths, out_hw=(H, W))
            vol_sum = vol_sum + warped
            vol_sq = vol_sq + warped * warped
            del warped
        n = S + 1
        mean = vol_sum / n
        return vol_sq / n - mean * mean

    raise ValueError(f"unknown similarity {similarity!r} (expected 'agc' or 'variance')")


def source_features(src_feats: Union[Tensor, Sequence[Tensor]], K_src: Tensor, R_src: Tensor,
                    t_src: Tensor) -> list[Tensor]:
    """The S source feature maps of :func:`build_cost_volume`'s ``src_feats`` as a list, checked
    against the S source cameras."""
    if isinstance(src_feats, Tensor):
        if src_feats.dim() != 5:
            raise ValueError(f"src_feats tensor must be (B, S, C, Hs, Ws), got {tuple(src_feats.shape)}")
        srcs = list(src_feats.unbind(1))
    else:
        srcs = list(src_feats)
    S = len(srcs)
    if S < 1:
        raise ValueError("at least one source view is needed")
    if K_src.shape[1] != S or R_src.shape[1] != S or t_src.shape[1] != S:
        raise ValueError(f"{S} source feature maps but cameras for {K_src.shape[1]}/{R_src.shape[1]}/{t_src.shape[1]}")
    return srcs
