"""Depth beyond the network's 1/4 resolution: photometric refinement at 1/2 or full resolution.

CIDER's depth map has a quarter of the input's resolution in each direction.  ``cider depth
--resolution half|full`` turns it into a map of that fraction of the network input, a classical
step that needs no training (COLMAP's PatchMatch with a prior does the same kind of search, and
PatchmatchNet's refinement the same job), for each pixel of the finer grid:

1. **Candidates** from the coarse map: the depths of the 3 x 3 coarse pixels around the
   nearest one, plus the bilinear blend of the 2 x 2 around the fine pixel where those four
   agree within :data:`SMOOTH_REL` (a smooth surface); across a depth edge no blend is offered
   and both sides' own depths are among the candidates; a coarse pixel whose depth lies between
   its two neighbours', more than :data:`STRADDLE_REL` from each (along a row or a column:
   a pixel straddling an edge, a flying point) is no candidate (:func:`straddlers`).  So the
   fine map never keeps depths between foreground and background, and its edges are as sharp as
   the photo-consistency can tell.
2. **Choice** by photo-consistency: each candidate depth map warps every source onto the fine
   reference grid pixel by pixel, and ``1 - NCC`` over a ``window x window`` patch (box filters,
   as :mod:`cider_pipeline.planesweep` does) scores it; a source counts where the whole patch
   falls inside its image and in front of it; the score is the mean of the best
   :data:`BEST_SOURCES` sources (a pixel occluded in the others still scores well).  The
   default candidate (the blend where smooth, else the nearest coarse pixel) is replaced only by
   one at least :data:`MARGIN` better: on a textureless patch, where every candidate scores
   alike, the coarse map's own value is kept.
3. **Sub-plane search**: around the chosen depth, ``±STEPS`` steps of half the network's
   plane spacing in inverse depth (``(1/dmin - 1/dmax) / (D - 1)``), scored alike; a parabola
   through the best and its two neighbours places the minimum (kept within half a step); where
   no source sees any of them the chosen depth stays.
4. **Confidence**: the network's, of the coarse pixel whose depth was chosen (for the blend:
   the lowest of the four), so the fine map says where depth is unknown exactly as the coarse
   one does.

The work goes by bands of :data:`BAND_ROWS` rows with a halo of ``2 (window // 2)`` rows, so the
memory is a few dozen floats per pixel of a band or two whatever the image size, and the result
is the same as in one piece; the bands run in as many threads as torch has, each op on one.
Figures: docs/BENCHMARKS.md, "Depth resolution".
"""
from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .geometry import Camera
from .planesweep import GREY, MAX_COST, NCC_EPS, _content_size  # the same grey, NCC floor and worst cost

#: ``--resolution``: the depth map's scale against the network input (the resized photo).
SCALES = {"quarter": 0.25, "half": 0.5, "full": 1.0}

SMOOTH_REL = 0.01      # four coarse depths within 1 % of each other: a smooth surface, blended
STRADDLE_REL = 0.02    # a coarse depth 2 % beyond both neighbours on either side straddles an edge
MARGIN = 0.02          # a candidate replaces the default only when its cost is this much lower
BEST_SOURCES = 2       # the cost of a depth: the mean of the best 2 sources' 1 - NCC
STEPS = 2              # sub-plane search: +-2 half-plane steps around the chosen depth
WINDOW = 7             # NCC patch side at the fine resolution (pixels)
BAND_ROWS = 128


@dataclass
class Views:
    """The reference and its sources as grey images at the fine scale, with their cameras."""

    ref: torch.Tensor            # (h, w) grey of the reference, cropped to the fine grid
    sources: list[torch.Tensor]  # (1, 1, Hs, Ws) grey of each source (its canvas)
    extents: list[tuple[int, int]]  # (w, h) of each source's content on its canvas
    A: list[np.ndarray]          # per source: K_s R_rel K_ref^-1 (3, 3)
    b: list[np.ndarray]          # per source: K_s t_rel (3,)


def refine(inp, depth: np.ndarray, conf: np.ndarray, coarse_cam: Camera, num_depths: int,
           resolution: str, window: int = WINDOW) -> tuple[np.ndarray, np.ndarray, Camera]:
    """The coarse ``depth`` and ``conf`` (on ``coarse_cam``'s grid) of the reference of ``inp``
    (a :class:`~cider_pipeline.depth.NetworkInput`) at ``resolution`` (:data:`SCALES`), with the
    camera of the new grid; ``quarter`` returns them unchanged."""
    if resolution not in SCALES:
        raise ValueError(f"resolution must be one of {', '.join(SCALES)}, got {resolution!r}")
    scale = SCALES[resolution]
    if scale == 0.25:
        return depth, conf, coarse_cam
    cam = fine_camera(inp.ref_camera, scale)
    views = fine_views(inp, cam, scale)
    dmin, dmax = float(inp.depth_min[0]), float(inp.depth_max[0])
    step = 0.5 * (1.0 / dmin - 1.0 / dmax) / (num_depths - 1)
    d4 = torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32))
    c4 = torch.from_numpy(np.ascontiguousarray(conf, dtype=np.float32))
    out_d = torch.zeros((cam.height, cam.width))
    out_c = torch.zeros((cam.height, cam.width))
    halo = 2 * (window // 2)  # the sub-plane search scores patches of depths chosen from patches

    def band(r0: int) -> None:
        r1 = min(cam.height, r0 + BAND_ROWS)
        e0, e1 = max(0, r0 - halo), min(cam.height, r1 + halo)
        with torch.inference_mode():
            d, c = _refine_band(views, d4, c4, coarse_cam, cam, e0, e1, step, window)
        out_d[r0:r1] = d[r0 - e0: r1 - e0]
        out_c[r0:r1] = c[r0 - e0: r1 - e0]

    # Bands in threads, each op on one thread: hundreds of small ops per band, whose OpenMP
    # barriers stall whenever another process holds a core (8x slower on a busy 2-core machine)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            list(pool.map(band, range(0, cam.height, BAND_ROWS)))
    finally:
        torch.set_num_threads(threads)
    return out_d.numpy(), out_c.numpy(), cam


def fine_camera(ref_camera: Camera, scale: float) -> Camera:
    """The camera of the fine grid: the resized reference at ``scale`` (no offset: a 2 x 2 area
    average centres fine pixel k on input coordinate 2 (k + 0.5), exactly ``K / 2``)."""
    w = int(math.ceil(ref_camera.width * scale))
    h = int(math.ceil(ref_camera.height * scale))
    return ref_camera.scaled(scale, scale, w, h)


def _grey(images: torch.Tensor, scale: float) -> torch.Tensor:
    """(N, 1, H*scale, W*scale) grey of (N, 3, H, W) images, area-averaged."""
    wts = torch.tensor(GREY, dtype=images.dtype).view(1, 3, 1, 1)
    grey = (images * wts).sum(1, keepdim=True)
    f = int(round(1 / scale))
    return F.avg_pool2d(grey, f) if f > 1 else grey


def fine_views(inp, cam: Camera, scale: float) -> Views:
    """The grey images at ``scale`` and, per source, the maps taking a fine reference pixel at
    depth ``d`` to the source: ``p = d A x + b`` (``x = (u, v, 1)``, the source pixel ``p[:2] / p[2]``)."""
    with torch.inference_mode():
        grey = _grey(inp.images[0].float(), scale)
    K = inp.K[0].double().numpy().copy()
    K[:, :2, :] *= scale
    R = inp.R[0].double().numpy()
    t = inp.t[0].double().numpy()
    K_ref_inv = np.linalg.inv(cam.K)
    sources, extents, A, b = [], [], [], []
    for s in range(1, grey.shape[0]):
        h, w = _content_size(grey[s])
        if w == 0:
            continue
        R_rel = R[s] @ R[0].T
        t_rel = t[s] - R_rel @ t[0]
        sources.append(grey[s:s + 1])
        extents.append((w, h))
        A.append(K[s] @ R_rel @ K_ref_inv)
        b.append(K[s] @ t_rel)
    return Views(grey[0, 0, : cam.height, : cam.width], sources, extents, A, b)


def _box(x: torch.Tensor, window: int) -> torch.Tensor:
    """Mean over a ``window x window`` patch of each (h, w) plane of (B, C, h, w) (fewer pixels
    at the border): OpenCV's box sums (a running sum, whatever the window) over the counts."""
    h, w = x.shape[-2:]
    size = (window, window)
    count = cv2.boxFilter(np.ones((h, w), np.float32), -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
    planes = x.detach().float().contiguous().numpy().reshape(-1, h, w)
    out = np.empty_like(planes)
    for i, plane in enumerate(planes):
        out[i] = cv2.boxFilter(plane, -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT) / count
    return torch.from_numpy(out.reshape(x.shape))


def _refine_band(views: Views, d4: torch.Tensor, c4: torch.Tensor, coarse_cam: Camera, cam: Camera,
                 r0: int, r1: int, step: float, window: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth and confidence of fine rows ``r0:r1`` (steps 1-4 of the module docstring)."""
    w = cam.width
    u = torch.arange(w, dtype=torch.float32) + 0.5
    v = torch.arange(r0, r1, dtype=torch.float32) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")

    cands, confs, allowed, default = _candidates(d4, c4, coarse_cam, cam, uu, vv)
    cost = Cost(views, uu, vv, r0, r1, window)
    costs = torch.stack([torch.where(a, cost(d), MAX_COST) for d, a in zip(cands, allowed)])  # (C, h, w)
    best = costs.argmin(0)
    c_def = costs.gather(0, default[None])[0]
    c_best = costs.gather(0, best[None])[0]
    choice = torch.where(c_best < c_def - MARGIN, best, default)
    depth = torch.stack(cands).gather(0, choice[None])[0]
    conf = torch.stack(confs).gather(0, choice[None])[0]
    c0 = costs.gather(0, choice[None])[0]
    depth = torch.where(torch.stack(allowed).gather(0, choice[None])[0], depth, torch.zeros_like(depth))

    valid = depth > 0
    inv = torch.where(valid, 1.0 / depth.clamp_min(1e-12), torch.zeros_like(depth))
    offsets = [k * step for k in range(-STEPS, STEPS + 1)]
    around = []
    for o in offsets:
        if o == 0:
            around.append(c0)
            continue
        inv_o = inv + o
        d_o = torch.where(valid & (inv_o > 0), 1.0 / inv_o.clamp_min(1e-12), torch.zeros_like(depth))
        around.append(cost(d_o))
    around = torch.stack(around)                                      # (2 STEPS + 1, h, w)
    j = around.argmin(0)
    n = len(offsets)
    jc = j.clamp(1, n - 2)
    cm, cb, cp = (around.gather(0, (jc + k)[None])[0] for k in (-1, 0, 1))
    denom = cm - 2 * cb + cp
    sub = torch.where(denom > 1e-12, 0.5 * (cm - cp) / denom.clamp_min(1e-12), torch.zeros_like(cb))
    sub = torch.where((j > 0) & (j < n - 1), sub.clamp(-0.5, 0.5), torch.zeros_like(sub))
    off = (j.double() - STEPS + sub.double()) * step
    improved = valid & (around.gather(0, j[None])[0] < MAX_COST)
    inv_new = inv.double() + off
    depth = torch.where(improved & (inv_new > 0), (1.0 / inv_new.clamp_min(1e-12)).float(), depth)
    conf = torch.where(valid, conf, torch.zeros_like(conf))
    return depth, conf


def _candidates(d4: torch.Tensor, c4: torch.Tensor, coarse_cam: Camera, cam: Camera,
                uu: torch.Tensor, vv: torch.Tensor):
    """The candidate depth maps of step 1 with their confidences, and the default's index per pixel."""
    H4, W4 = d4.shape
    # a straddler is no candidate (its cost is set to MAX_COST), but its patch still needs depths:
    # its nearer neighbour's
    allowed4 = (d4 > 0) & ~straddlers(d4)
    d4 = torch.where(allowed4, d4, _nearer_neighbour(d4, allowed4))
    Kc, Kf = coarse_cam.K, cam.K
    x = (Kc[0, 0] / Kf[0, 0]) * (uu.double() - Kf[0, 2]) + Kc[0, 2] - 0.5    # continuous coarse column
    y = (Kc[1, 1] / Kf[1, 1]) * (vv.double() - Kf[1, 2]) + Kc[1, 2] - 0.5    # continuous coarse row
    # the 3 x 3 coarse pixels around the nearest one: a fine pixel whose nearest coarse pixel
    # straddles an edge still has both sides' own depths among its candidates
    xn = x.round().clamp(0, W4 - 1).long()
    yn = y.round().clamp(0, H4 - 1).long()
    ds, cs, allowed = [], [], []
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            yy, xx = (yn + dy).clamp(0, H4 - 1), (xn + dx).clamp(0, W4 - 1)
            ds.append(d4[yy, xx])
            cs.append(c4[yy, xx])
            allowed.append(allowed4[yy, xx])
    # the bilinear blend of the 2 x 2 around the fine pixel, where those four agree
    x0 = x.floor().clamp(0, W4 - 1).long()
    y0 = y.floor().clamp(0, H4 - 1).long()
    x1, y1 = (x0 + 1).clamp(max=W4 - 1), (y0 + 1).clamp(max=H4 - 1)
    fx = (x - x0.double()).clamp(0, 1).float()
    fy = (y - y0.double()).clamp(0, 1).float()
    corners = [d4[y0, x0], d4[y0, x1], d4[y1, x0], d4[y1, x1]]
    wts = [(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx]
    stack = torch.stack(corners)
    lo, hi = stack.amin(0), stack.amax(0)
    smooth = (lo > 0) & (hi <= lo * (1 + SMOOTH_REL)) & allowed4[y0, x0] & allowed4[y0, x1] \
        & allowed4[y1, x0] & allowed4[y1, x1]
    blend = torch.where(smooth, sum(wi * di for wi, di in zip(wts, corners)), torch.zeros_like(lo))
    corner_conf = torch.stack([c4[y0, x0], c4[y0, x1], c4[y1, x0], c4[y1, x1]])
    blend_conf = torch.where(smooth, corner_conf.amin(0), torch.zeros_like(lo))
    centre, blended = 4, len(ds)
    default = torch.where(smooth, torch.full(lo.shape, blended), torch.full(lo.shape, centre))
    return ds + [blend], cs + [blend_conf], allowed + [smooth], default


def _nearer_neighbour(d4: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """Per coarse pixel, the smallest allowed depth among its 4 neighbours (0 where none is)."""
    big = torch.where(allowed, d4, torch.full_like(d4, float("inf")))
    pad = F.pad(big[None, None], (1, 1, 1, 1), value=float("inf"))[0, 0]
    near = torch.stack([pad[1:-1, :-2], pad[1:-1, 2:], pad[:-2, 1:-1], pad[2:, 1:-1]]).amin(0)
    return torch.where(torch.isfinite(near), near, torch.zeros_like(near))


def straddlers(d4: torch.Tensor, rel: float = STRADDLE_REL) -> torch.Tensor:
    """Coarse pixels whose depth lies between their two neighbours along a row or a column, more
    than ``rel`` from each: a pixel straddling a depth edge, whose depth is neither side's."""
    out = torch.zeros_like(d4, dtype=torch.bool)
    pad = F.pad(d4[None, None], (1, 1, 1, 1))[0, 0]
    for a, b in ((pad[1:-1, :-2], pad[1:-1, 2:]), (pad[:-2, 1:-1], pad[2:, 1:-1])):
        lo, hi = torch.minimum(a, b), torch.maximum(a, b)
        out |= (lo > 0) & (d4 > lo * (1 + rel)) & (hi > d4 * (1 + rel))
    return out


class Cost:
    """``1 - NCC`` of a per-pixel depth map of fine rows ``r0:r1``: the mean of the best
    :data:`BEST_SOURCES` sources, :data:`MAX_COST` where fewer sources see the patch."""

    def __init__(self, views: Views, uu: torch.Tensor, vv: torch.Tensor, r0: int, r1: int, window: int):
        self.views, self.window = views, window
        ref = views.ref[r0:r1][None, None]
        self.ref = ref
        self.mu_i = _box(ref, window)
        self.var_i = (_box(ref * ref, window) - self.mu_i ** 2).clamp_min(0)
        x = torch.stack([uu, vv, torch.ones_like(uu)])                # (3, h, w)
        self.rays = [torch.einsum("ij,jhw->ihw", torch.from_numpy(A).float(), x) for A in views.A]
        self.b = [torch.from_numpy(b).float().view(3, 1, 1) for b in views.b]

    def __call__(self, depth: torch.Tensor) -> torch.Tensor:
        per_source = []
        for src, (ws_, hs_), ray, b in zip(self.views.sources, self.views.extents, self.rays, self.b):
            p = ray * depth[None] + b
            z = p[2]
            front = (z > 1e-9) & (depth > 0)
            zs = torch.where(front, z, torch.ones_like(z))
            us, vs = p[0] / zs, p[1] / zs
            inside = front & (us >= 0) & (us <= ws_) & (vs >= 0) & (vs <= hs_)
            Hs, Ws = src.shape[-2:]
            grid = torch.stack([2 * us / Ws - 1, 2 * vs / Hs - 1], dim=-1)[None]
            grid = torch.where(inside[None, ..., None], grid, torch.full_like(grid, -2.0))
            J = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
            stats = _box(torch.cat([inside[None, None].float(), J, J * J, J * self.ref], dim=1), self.window)
            ok = stats[:, 0:1] >= 1.0 - 1e-4
            mu_j = stats[:, 1:2]
            var_j = (stats[:, 2:3] - mu_j ** 2).clamp_min(0)
            cov = stats[:, 3:4] - mu_j * self.mu_i
            ncc = cov / torch.sqrt((self.var_i + NCC_EPS) * (var_j + NCC_EPS))
            per_source.append(torch.where(ok, 1.0 - ncc.clamp(-1, 1), torch.full_like(ncc, MAX_COST))[0, 0])
        if not per_source:
            return torch.full(depth.shape, MAX_COST)
        costs = torch.stack(per_source)
        k = min(BEST_SOURCES, costs.shape[0])
        return costs.sort(0).values[:k].mean(0)
