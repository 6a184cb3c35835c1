"""Pseudo-labels from real photos: a workspace's own depth, kept where its views agree (self-training).

KD-MVS (Ding et al. 2022) trains an MVS network on real photos without GT depth by supervising it
with its own depth, filtered by multi-view geometric consistency. :func:`build_scene` makes such a
training scene from a workspace whose depth stage has run (``cider sfm`` + ``cider depth``):

* a view's label is its own depth where it is **confident** (>= ``min_confidence``) and
  **consistent with at least** ``min_consistent`` of its source views (pair.txt, up to
  ``max_sources``): the pixel's point, projected into the source, falls on a source pixel whose
  depth, back-projected and projected back, lands within ``max_reproj_error`` pixels of the
  pixel and within ``max_rel_depth_diff`` of its depth (the forward-backward check of MVSNet's and
  COLMAP's fusion). Elsewhere the label is 0: no supervision, neither of depth nor of confidence;
* images, cameras and labels are reduced by an integer factor (``reduce``): a reduced pixel's label
  is the mean of its ``reduce`` x ``reduce`` block where the whole block is labelled and agrees within
  ``max_rel_depth_diff``, else 0, so that no label falls between a foreground and a background.

The scene is a generic MVSNet folder, what :class:`~cider_pipeline.train.dataset.MVSDataset` reads::

    scene/images/NNNNNNNN.png   the view's photo on its depth map's grid (depth/NNNNNNNN_color.png), reduced
    scene/cams/NNNNNNNN_cam.txt scene/pair.txt   scene/depths/NNNNNNNN.pfm (0 = no label)
    scene/pseudo.json           the workspace, the settings and the labelled share of each view;
                                written last: a scene without it is incomplete and made again

Pixel convention (docs/MODEL.md): pixel (x, y) covers [x, x + 1) x [y, y + 1), its centre is
(x + 0.5, y + 0.5); reducing by r is ``K / r`` exactly.
"""
from __future__ import annotations

import json
import logging
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .. import workspace as ws
from ..geometry import Camera, camera_from_mvsnet
from ..io import mvsnet
from ..io.images import read_image, write_image
from ..io.pfm import read_pfm, write_pfm
from ..utils import CiderError, atomic_write_text

logger = logging.getLogger("cider")

VERSION = 1


@dataclass(frozen=True)
class PseudoSettings:
    min_confidence: float = 0.5
    min_consistent: int = 2  # sources that agree: with the reference, 3 views
    max_sources: int = 6
    max_rel_depth_diff: float = 0.01
    max_reproj_error: float = 1.0
    reduce: int = 2


def consistent_count(depth: np.ndarray, cam: Camera, sources: list[tuple[np.ndarray, Camera]],
                     max_rel_depth_diff: float = 0.01, max_reproj_error: float = 1.0) -> np.ndarray:
    """(H, W) number of ``sources`` (depth map, camera) consistent with each pixel of ``depth``
    by the forward-backward check (module doc); pixels without depth count 0."""
    h, w = depth.shape
    if (cam.width, cam.height) != (w, h):
        raise ValueError(f"consistent_count: a {w}x{h} depth map with a {cam.width}x{cam.height} camera")
    d = depth.astype(np.float64)
    ok = np.isfinite(d) & (d > 0)
    count = np.zeros((h, w), np.int32)
    uv, dd = cam.pixel_grid()[ok], d[ok]
    X = cam.backproject(uv, dd)
    for sdepth, scam in sources:
        ps, zs = scam.project(X)
        us, vs = ps[:, 0], ps[:, 1]
        sh, sw = sdepth.shape
        inside = (zs > 0) & (us >= 0) & (us < sw) & (vs >= 0) & (vs < sh)
        xs = np.clip(np.floor(np.nan_to_num(us)).astype(np.int64), 0, sw - 1)
        ys = np.clip(np.floor(np.nan_to_num(vs)).astype(np.int64), 0, sh - 1)
        ds = sdepth[ys, xs].astype(np.float64)
        inside &= np.isfinite(ds) & (ds > 0)
        Xs = scam.backproject(np.stack([xs + 0.5, ys + 0.5], -1), np.where(inside, ds, 1.0))
        pr, zr = cam.project(Xs)
        err = np.linalg.norm(pr - uv, axis=1)
        rel = np.abs(zr - dd) / dd
        good = inside & (err < max_reproj_error) & (rel < max_rel_depth_diff)
        count[ok] += good
    return count


def reduce_labels(label: np.ndarray, r: int, max_rel_depth_diff: float) -> np.ndarray:
    """(H // r, W // r) mean of each r x r block of ``label`` where all of it is labelled (> 0)
    and max / min <= 1 + ``max_rel_depth_diff``; 0 elsewhere."""
    h, w = (label.shape[0] // r) * r, (label.shape[1] // r) * r
    b = label[:h, :w].reshape(h // r, r, w // r, r).transpose(0, 2, 1, 3).reshape(h // r, w // r, r * r)
    lo, hi = b.min(-1), b.max(-1)
    ok = (lo > 0) & (hi <= lo * (1 + max_rel_depth_diff))
    return np.where(ok, b.mean(-1), 0.0).astype(np.float32)


def reduce_image(img: np.ndarray, r: int) -> np.ndarray:
    """Area average of r x r blocks (the image cropped to multiples of r), uint8."""
    h, w = (img.shape[0] // r) * r, (img.shape[1] // r) * r
    b = img[:h, :w].astype(np.float32).reshape(h // r, r, w // r, r, -1).mean((1, 3))
    return np.clip(np.round(b), 0, 255).astype(np.uint8)


def _depth_view(root: Path, view: ws.View) -> tuple[np.ndarray, np.ndarray, Camera] | None:
    p = ws.depth_paths(root, view.index)
    if not (p["depth"].exists() and p["conf"].exists() and p["cam"].exists()):
        return None
    depth = read_pfm(p["depth"]).astype(np.float32)
    conf = read_pfm(p["conf"]).astype(np.float32)
    E, K, rng = mvsnet.read_cam(p["cam"])
    cam = camera_from_mvsnet(E, K, depth.shape[1], depth.shape[0], name=view.name, depth_range=rng)
    return depth, conf, cam


def _complete(out: Path, key: dict) -> bool:
    f = out / "pseudo.json"
    if not f.exists():
        return False
    try:
        return json.loads(f.read_text()).get("key") == key
    except (OSError, ValueError):
        return False


def build_scene(workspace, out, settings: PseudoSettings = PseudoSettings()) -> dict:
    """Write the pseudo-labelled scene of ``workspace`` into ``out`` (module doc); a complete
    scene made from the same depth maps with the same settings is kept as it is. Returns what
    ``pseudo.json`` holds."""
    root, out = Path(workspace), Path(out)
    views = ws.load_views(root)
    maps = {v.index: _depth_view(root, v) for v in views}
    maps = {i: m for i, m in maps.items() if m is not None}
    if len(maps) < settings.min_consistent + 1:
        raise CiderError(f"{root}: {len(maps)} views have depth maps; pseudo-labels need at least "
                         f"{settings.min_consistent + 1} (run `cider depth` first)")
    depth_record = ws.read_record(root, "depth") or {}
    key = {"version": VERSION, "settings": asdict(settings),
           "depth": {k: depth_record.get("outputs", {}).get(k) for k in map(str, sorted(maps))}}
    if _complete(out, key):
        return json.loads((out / "pseudo.json").read_text())
    if out.exists():
        shutil.rmtree(out)
    for sub in ("images", "cams", "depths"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    r = int(settings.reduce)
    shares, pairs = {}, []
    for v in views:
        if v.index not in maps:
            continue
        depth, conf, cam = maps[v.index]
        srcs = [s for s, score in v.sources if s in maps and score > 0][: settings.max_sources]
        count = consistent_count(depth, cam, [(maps[s][0], maps[s][2]) for s in srcs],
                                 settings.max_rel_depth_diff, settings.max_reproj_error)
        label = np.where((count >= settings.min_consistent) & (conf >= settings.min_confidence), depth, 0.0)
        small = reduce_labels(label.astype(np.float32), r, settings.max_rel_depth_diff)
        color = ws.depth_paths(root, v.index)["color"]
        img = read_image(color) if color.exists() else None
        if img is None or img.shape[:2] != depth.shape:
            raise CiderError(f"{color}: missing or not of its depth map's size (run `cider depth` again)")
        h, w = small.shape
        small_cam = cam.scaled(1.0 / r, 1.0 / r, w, h)
        stem = f"{v.index:08d}"
        write_image(out / "images" / f"{stem}.png", reduce_image(img, r))
        mvsnet.write_cam(out / "cams" / f"{stem}_cam.txt", small_cam.extrinsic, small_cam.K, *cam.depth_range)
        write_pfm(out / "depths" / f"{stem}.pfm", small)
        shares[stem] = round(float((small > 0).mean()), 4)
        pairs.append((v.index, [(s, score) for s, score in v.sources if s in maps]))
    listed = [[]] * (max(i for i, _ in pairs) + 1)
    for i, srcs in pairs:
        listed[i] = srcs
    mvsnet.write_pair(out / "pair.txt", listed)
    info = {"key": key, "workspace": str(root), "labelled_share": shares}
    atomic_write_text(out / "pseudo.json", json.dumps(info, indent=1) + "\n")
    logger.info("pseudo-labels of %s: %d views, %.0f %% of their pixels labelled", root, len(shares),
                100 * float(np.mean(list(shares.values()))))
    return info
