"""Training samples from MVSNet-format scene folders.

Supported layouts (``root`` is one scene, a folder of scenes, a DTU-training root, or a list
of these):

* **cider / generic MVSNet** (what :func:`.synthetic.write_scene_mvsnet` writes)::

      scene/images/00000000.png|jpg   scene/cams/00000000_cam.txt
      scene/pair.txt (or scene/cams/pair.txt)
      scene/depths/00000000.pfm  (also accepted: depth_gt/, depth_maps/)

* **BlendedMVS** (low-res or high-res release)::

      scene/blended_images/00000000.jpg   (``*_masked.jpg`` are ignored)
      scene/cams/00000000_cam.txt   scene/cams/pair.txt
      scene/rendered_depth_maps/00000000.pfm

* **DTU training as preprocessed by MVSNet** (``dtu_training``)::

      root/Cameras/train/00000000_cam.txt (or root/Cameras/)   root/Cameras/pair.txt
      root/Rectified/scanN_train/rect_{view+1:03d}_{light}_r5000.png  (light 0..6)
      root/Depths/scanN_train/depth_map_{view:04d}.pfm   (or Depths/scanN/)

  Its camera files are for quarter-resolution images (cx ~ 83 for 640-wide images) and its
  depth maps are at quarter resolution; both are handled (see below).

Per sample (one reference view of one scene):

* sources: the best ``num_views - 1`` of ``pair.txt``; with ``augment`` a random choice
  among the ``top_k`` best (default ``num_views + 2``).  Views with fewer sources repeat them;
  views without sources are not used as references.  A view needs its image, camera and
  depth files to be used at all (as reference or source).
* one crop window ``(x0, y0, W, H)`` (random with ``augment``, else centred) applied to every
  view, each view's K adjusted with :meth:`Camera.cropped`.  ``W``, ``H`` are the requested
  crop (or the image size) rounded down to multiples of 32.  ``x0``, ``y0`` are multiples of 4.
* intrinsics whose principal point says they belong to another resolution are rescaled by
  the nearest power of two ``2**round(log2(W_image / (2 cx)))`` (exact with the pixel-centre
  convention; this is what makes DTU's quarter-resolution cameras fit).  Anything within a
  factor sqrt(2) is taken as is.

Ground truth at 1/4 resolution (``depth_gt`` (H/4, W/4), ``mask``): pixel (r, c) of the quarter
map is the depth where the network's output pixel (r, c) looks, which is the centre of its
feature pixel's receptive field (see :func:`cider_pipeline.model.feature_intrinsics`): image
coordinates ``u = 4c + 0.5, v = 4r + 0.5``, the centre of full-resolution pixel (4r, 4c).  So
the value is that pixel's depth, exactly, with no interpolation across depth edges; pixels
without depth (<= 0 or not finite) are invalid (``mask`` False, ``depth_gt`` 0).  Depth maps
already at quarter resolution (DTU) are cropped and used as they are; other resolutions are
first resized (nearest) to the image.

Returned dict (tensors; ``N = num_views``, reference first)::

    images (N,3,H,W) float32 in [0,1]   K (N,3,3)   R (N,3,3)   t (N,3)   (float32)
    depth_min, depth_max ()  from the reference camera file
    depth_values (num_depths,) linear in depth between them
    depth_gt (H/4,W/4) float32   mask (H/4,W/4) bool
    visible (H/4,W/4) bool    textured (H/4,W/4) bool    background (H/4,W/4) bool
    view_ids (N,) int64    scene (str)

What the confidence is trained on (:func:`cider_pipeline.model.confidence_loss`), at the same
quarter pixels as ``depth_gt``:

* ``visible``: the reference pixel's GT point is seen by at least one of the chosen sources:
  it projects inside that source's crop, in front of it, where the source's own GT depth agrees
  within :data:`VISIBLE_REL_TOL` (so it is neither occluded nor out of view).  Sources without
  a depth map count as not seeing anything.
* ``textured``: the reference crop has texture there: the standard deviation of the grey image
  (3x3 box mean first, so sensor noise of a few grey levels does not count) over a
  :data:`TEXTURE_WINDOW` square exceeds :data:`TEXTURE_STD` (grey in [0, 1]).
* ``background``: the scene's ``masks/NNNNNNNN.png`` (255 = background: real geometry beyond
  the depth range, GT depth 0) says so; False without masks.  Such pixels have no depth to learn
  but a confidence to learn: none.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from ..geometry import Camera, camera_from_mvsnet
from ..io.images import read_image
from ..io.mvsnet import read_cam, read_pair
from ..io.pfm import read_pfm
from ..model import FEATURE_OFFSET
from ..utils import CiderError

IMAGE_DIRS = ("images", "blended_images")
DEPTH_DIRS = ("depths", "rendered_depth_maps", "depth_gt", "depth_maps")
IMAGE_EXTS = (".png", ".jpg", ".jpeg")
MASK_DIRS = ("masks",)
VISIBLE_REL_TOL = 0.01   # a source sees a reference point where its GT depth agrees this well
TEXTURE_WINDOW = 9       # pixels: the square over which the grey level's spread is measured
TEXTURE_STD = 0.01       # grey std (0..1) above which a pixel is textured (~2.5 grey levels)


@dataclass
class ViewFiles:
    image: Path | list[Path]          # DTU: one file per lighting
    cam: Path
    depth: Path
    mask: Path | None = None          # background mask (255 = background), where the scene has one


@dataclass
class SceneEntry:
    name: str
    views: dict[int, ViewFiles]
    pairs: dict[int, list[int]]
    layout: str
    folder: Path | None = None  # the scene's folder (MVSNet layouts; DTU: its Rectified/scanN_train)


def _find_file(folder: Path, stem: str, exts=IMAGE_EXTS) -> Path | None:
    for e in exts:
        p = folder / (stem + e)
        if p.is_file():
            return p
    return None


def _mvsnet_scene(d: Path) -> SceneEntry | None:
    pair = d / "pair.txt" if (d / "pair.txt").is_file() else d / "cams" / "pair.txt"
    if not pair.is_file() or not (d / "cams").is_dir():
        return None
    img_dir = next((d / n for n in IMAGE_DIRS if (d / n).is_dir()), None)
    dep_dir = next((d / n for n in DEPTH_DIRS if (d / n).is_dir()), None)
    if img_dir is None or dep_dir is None:
        return None
    mask_dir = next((d / n for n in MASK_DIRS if (d / n).is_dir()), None)
    pairs = read_pair(pair)
    views = {}
    for v in pairs:
        stem = f"{v:08d}"
        img = _find_file(img_dir, stem)
        cam = d / "cams" / f"{stem}_cam.txt"
        dep = dep_dir / f"{stem}.pfm"
        if img is not None and cam.is_file() and dep.is_file():
            mask = _find_file(mask_dir, stem, (".png",)) if mask_dir is not None else None
            views[v] = ViewFiles(img, cam, dep, mask)
    layout = "blendedmvs" if img_dir.name == "blended_images" else "mvsnet"
    return SceneEntry(d.name, views, {r: [s for s, _ in srcs] for r, srcs in pairs.items()}, layout, d)


def _dtu_scenes(root: Path) -> list[SceneEntry]:
    cam_dir = root / "Cameras" / "train" if (root / "Cameras" / "train").is_dir() else root / "Cameras"
    pair_path = root / "Cameras" / "pair.txt"
    if not pair_path.is_file():
        raise CiderError(f"{root}: DTU layout without Cameras/pair.txt")
    pairs = read_pair(pair_path)
    out = []
    for scan_dir in sorted((root / "Rectified").iterdir()):
        if not scan_dir.is_dir():
            continue
        scan = scan_dir.name[:-len("_train")] if scan_dir.name.endswith("_train") else scan_dir.name
        dep_dir = next((p for p in (root / "Depths" / f"{scan}_train", root / "Depths" / scan) if p.is_dir()), None)
        if dep_dir is None:
            continue
        views = {}
        for v in pairs:
            imgs = [scan_dir / f"rect_{v + 1:03d}_{light}_r5000.png" for light in range(7)]
            imgs = [p for p in imgs if p.is_file()]
            cam = cam_dir / f"{v:08d}_cam.txt"
            dep = dep_dir / f"depth_map_{v:04d}.pfm"
            if imgs and cam.is_file() and dep.is_file():
                views[v] = ViewFiles(imgs, cam, dep)
        out.append(SceneEntry(scan, views, {r: [s for s, _ in srcs] for r, srcs in pairs.items()}, "dtu",
                              scan_dir))
    return out


def find_scenes(root, scenes=None) -> list[SceneEntry]:
    """All scenes under ``root`` (a path or a list of paths); ``scenes`` keeps only those
    names (a list, or a text file with one name per line)."""
    roots = [root] if isinstance(root, (str, Path)) else list(root)
    found: list[SceneEntry] = []
    for r in map(Path, roots):
        if not r.is_dir():
            raise CiderError(f"{r}: training data folder does not exist")
        if (r / "Rectified").is_dir() and (r / "Cameras").is_dir():
            found += _dtu_scenes(r)
            continue
        one = _mvsnet_scene(r)
        if one is not None:
            found.append(one)
            continue
        for d in sorted(p for p in r.iterdir() if p.is_dir() and not p.name.startswith(".")):
            e = _mvsnet_scene(d)
            if e is not None:
                found.append(e)
    if scenes is not None:
        if isinstance(scenes, (str, Path)):
            scenes = [ln.strip() for ln in Path(scenes).read_text().splitlines() if ln.strip()]
        keep = set(scenes)
        found = [e for e in found if e.name in keep]
    return found


def intrinsics_for_image(K: np.ndarray, width: int) -> np.ndarray:
    """K rescaled by a power of two when its principal point belongs to another resolution."""
    cx = K[0, 2]
    if cx <= 0:
        return K
    ratio = width / (2.0 * cx)
    if abs(math.log2(ratio)) <= 0.5:
        return K
    s = 2.0 ** round(math.log2(ratio))
    K = K.copy()
    K[:2, :] *= s
    return K


def quarter_depth(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H/4, W/4) depth where the network's output pixels look, and its validity (module doc)."""

    H, W = depth.shape
    h, w = H // 4, W // 4
    o = int(round(4 * (0.5 - FEATURE_OFFSET) - 0.5))  # full-res pixel index of quarter pixel 0
    q = np.asarray(depth, dtype=np.float32)[o:4 * h:4, o:4 * w:4][:h, :w]
    valid = np.isfinite(q) & (q > 0)
    return np.where(valid, q, 0.0).astype(np.float32), valid


def textured_mask(image: np.ndarray) -> np.ndarray:
    """(H, W) bool: where the grey image has texture (module docstring, ``textured``)."""
    img = np.asarray(image, dtype=np.float32)
    grey = img.mean(axis=2) if img.ndim == 3 else img
    grey = cv2.boxFilter(grey, -1, (3, 3), borderType=cv2.BORDER_REFLECT)
    k = (TEXTURE_WINDOW, TEXTURE_WINDOW)
    m = cv2.boxFilter(grey, -1, k, borderType=cv2.BORDER_REFLECT)
    m2 = cv2.boxFilter(grey * grey, -1, k, borderType=cv2.BORDER_REFLECT)
    return np.sqrt(np.maximum(m2 - m * m, 0.0)) > TEXTURE_STD


def visible_mask(depth_ref: np.ndarray, cam_ref: Camera, sources) -> np.ndarray:
    """Which pixels of the reference's quarter GT (``depth_ref``, (h, w), 0 = none) at least one
    source sees; ``sources``: (depth (H, W) at the source crop's resolution or None, the
    source crop's camera).  The quarter pixel (r, c) looks through full-resolution pixel
    (4r, 4c) (module docstring)."""
    h, w = depth_ref.shape
    o = int(round(4 * (0.5 - FEATURE_OFFSET) - 0.5))
    rr, cc = np.mgrid[0:h, 0:w]
    uv = np.stack([4 * cc + o + 0.5, 4 * rr + o + 0.5], axis=-1).reshape(-1, 2)
    z = depth_ref.reshape(-1).astype(np.float64)
    has = z > 0
    seen = np.zeros(h * w, dtype=bool)
    if not has.any():
        return seen.reshape(h, w)
    X = cam_ref.backproject(uv[has], z[has])
    ok = np.zeros(int(has.sum()), dtype=bool)
    for dsrc, cam in sources:
        if dsrc is None:
            continue
        p, zs = cam.project(X)
        c = np.floor(p[:, 0]).astype(np.int64)
        r = np.floor(p[:, 1]).astype(np.int64)
        inside = (zs > 0) & (c >= 0) & (r >= 0) & (c < dsrc.shape[1]) & (r < dsrc.shape[0])
        ii = np.nonzero(inside)[0]
        d = dsrc[r[ii], c[ii]]
        ok[ii] |= (d > 0) & (np.abs(d - zs[ii]) <= VISIBLE_REL_TOL * zs[ii])
    seen[np.nonzero(has)[0]] = ok
    return seen.reshape(h, w)


def _quarter(full: np.ndarray) -> np.ndarray:
    """The values of a full-resolution (crop) map at the quarter GT's pixels."""
    H, W = full.shape
    o = int(round(4 * (0.5 - FEATURE_OFFSET) - 0.5))
    return full[o:4 * (H // 4):4, o:4 * (W // 4):4][:H // 4, :W // 4]


class MVSDataset(torch.utils.data.Dataset):
    """Samples (reference + sources) of MVSNet-format scenes; see the module docstring."""

    def __init__(self, root, num_views: int = 3, num_depths: int = 48, crop=None,
                 augment: bool = False, seed: int = 0, top_k: int | None = None, scenes=None,
                 color_jitter: bool | None = None, dtu_light: int = 3):
        if num_views < 1:
            raise ValueError("num_views must be >= 1")
        self.num_views = int(num_views)
        self.num_depths = int(num_depths)
        if crop is not None:
            cw, ch = (int(crop[0]) // 32) * 32, (int(crop[1]) // 32) * 32
            if cw <= 0 or ch <= 0:
                raise ValueError(f"crop {crop} is smaller than 32 pixels")
            crop = (cw, ch)
        self.crop = crop
        self.augment = bool(augment)
        self.color_jitter = self.augment if color_jitter is None else bool(color_jitter)
        self.seed = int(seed)
        self.top_k = max(int(top_k) if top_k is not None else self.num_views + 2, self.num_views - 1)
        self.dtu_light = int(dtu_light)
        self.scenes = find_scenes(root, scenes)
        self.samples: list[tuple[int, int, list[int]]] = []
        for si, sc in enumerate(self.scenes):
            for ref in sorted(sc.views):
                srcs = [s for s in sc.pairs.get(ref, []) if s in sc.views and s != ref]
                if srcs or self.num_views == 1:
                    self.samples.append((si, ref, srcs))
        self._draws = 0

    def __len__(self) -> int:
        return len(self.samples)

    def scene_folder(self, index: int) -> Path | None:
        """The folder of sample ``index``'s scene."""
        return self.scenes[self.samples[index][0]].folder

    # --- helpers -----------------------------------------------------------------------------
    def _rng(self, index: int) -> np.random.Generator:
        self._draws += 1
        return np.random.default_rng([self.seed, index, self._draws])

    def _choose_sources(self, srcs: list[int], rng) -> list[int]:
        n = self.num_views - 1
        if n == 0:
            return []
        if self.augment and len(srcs) > n:
            pool = srcs[:self.top_k]
            pick = sorted(rng.choice(len(pool), size=n, replace=False).tolist())
            chosen = [pool[k] for k in pick]
        else:
            chosen = srcs[:n]
        while len(chosen) < n:  # too few sources: repeat them
            chosen.append(chosen[len(chosen) % len(srcs)] if chosen else srcs[0])
        return chosen

    def _load_view(self, sc: SceneEntry, v: int, rng) -> tuple[np.ndarray, Camera]:
        files = sc.views[v]
        if isinstance(files.image, list):
            light = int(rng.integers(7)) if self.augment else self.dtu_light
            cands = [p for p in files.image if p.name.split("_")[2] == str(light)] or files.image
            img = read_image(cands[0])
        else:
            img = read_image(files.image)
        E, K, rng_depth = read_cam(files.cam)
        H, W = img.shape[:2]
        K = intrinsics_for_image(K, W)
        cam = camera_from_mvsnet(E, K, W, H, name=f"{v:08d}", depth_range=rng_depth)
        return img, cam

    def _window(self, W: int, H: int, rng) -> tuple[int, int, int, int]:
        cw, ch = self.crop if self.crop is not None else ((W // 32) * 32, (H // 32) * 32)
        if cw > W or ch > H or cw <= 0 or ch <= 0:
            raise CiderError(f"image {W}x{H} is smaller than the crop {cw}x{ch}")
        if self.augment:
            x0 = int(rng.integers(0, (W - cw) // 4 + 1)) * 4
            y0 = int(rng.integers(0, (H - ch) // 4 + 1)) * 4
        else:
            x0 = ((W - cw) // 2) // 4 * 4
            y0 = ((H - ch) // 2) // 4 * 4
        return x0, y0, cw, ch

    @staticmethod
    def _depth_crop(path: Path, W: int, H: int, win) -> np.ndarray:
        """The view's GT depth on its crop ``win`` at the image's resolution (nearest resize when
        the file has another one)."""
        x0, y0, cw, ch = win
        depth = read_pfm(path)
        if depth.shape != (H, W):
            depth = cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST)
        d = np.asarray(depth[y0:y0 + ch, x0:x0 + cw], dtype=np.float32)
        return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)

    def _depth_gt(self, path: Path, W: int, H: int, win) -> tuple[np.ndarray, np.ndarray]:
        x0, y0, cw, ch = win
        depth = read_pfm(path)
        dh, dw = depth.shape
        if (dh, dw) == (H, W):
            return quarter_depth(depth[y0:y0 + ch, x0:x0 + cw])
        if (4 * dh, 4 * dw) == (H, W):
            q = depth[y0 // 4:(y0 + ch) // 4, x0 // 4:(x0 + cw) // 4].astype(np.float32)
            valid = np.isfinite(q) & (q > 0)
            return np.where(valid, q, 0.0).astype(np.float32), valid

        depth = cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST)
        return quarter_depth(depth[y0:y0 + ch, x0:x0 + cw])

    def _background(self, files: ViewFiles, W: int, H: int, win) -> np.ndarray:
        """The quarter pixels the scene's mask calls background (all False without a mask)."""
        x0, y0, cw, ch = win
        if files.mask is None:
            return np.zeros((ch // 4, cw // 4), dtype=bool)
        m = cv2.imread(str(files.mask), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise CiderError(f"{files.mask}: cannot read the mask")
        if m.shape != (H, W):
            m = cv2.resize(m, (W, H), interpolation=cv2.INTER_NEAREST)
        return _quarter(m[y0:y0 + ch, x0:x0 + cw] >= 128)

    # --- the sample --------------------------------------------------------------------------
    def __getitem__(self, index: int) -> dict:
        si, ref, srcs = self.samples[index]
        sc = self.scenes[si]
        rng = self._rng(index)
        views = [ref] + self._choose_sources(srcs, rng)
        loaded = [self._load_view(sc, v, rng) for v in views]
        img0, cam0 = loaded[0]
        if cam0.depth_range is None:
            raise CiderError(f"{sc.views[ref].cam}: no depth range")
        win = self._window(cam0.width, cam0.height, rng)
        x0, y0, cw, ch = win
        imgs, Ks, Rs, ts, crops = [], [], [], [], []
        for v, (img, cam) in zip(views, loaded):
            H, W = img.shape[:2]
            vx, vy = x0, y0
            if vx + cw > W or vy + ch > H:  # a source of another size: its own centred window
                if cw > W or ch > H:
                    raise CiderError(f"{sc.name}: view {cam.name} ({W}x{H}) is smaller than the crop {cw}x{ch}")
                vx, vy = (W - cw) // 2, (H - ch) // 2
            c = cam.cropped(vx, vy, cw, ch)
            crops.append((v, c, (vx, vy, cw, ch), W, H))
            im = img[vy:vy + ch, vx:vx + cw].astype(np.float32) / 255.0
            if self.color_jitter:
                b = rng.uniform(0.95, 1.05)
                k = rng.uniform(0.95, 1.05)
                m = im.mean()
                im = np.clip((im - m) * k + m * b, 0.0, 1.0)
            imgs.append(np.ascontiguousarray(im.transpose(2, 0, 1)))
            Ks.append(c.K)
            Rs.append(c.R)
            ts.append(c.t)
        depth_gt, mask = self._depth_gt(sc.views[ref].depth, cam0.width, cam0.height, win)
        textured = _quarter(textured_mask(imgs[0].transpose(1, 2, 0)))
        sources = [(self._depth_crop(sc.views[v].depth, W, H, w), c) for v, c, w, W, H in crops[1:]]
        visible = visible_mask(depth_gt, crops[0][1], sources)
        background = self._background(sc.views[ref], cam0.width, cam0.height, win)
        dmin, dmax = cam0.depth_range
        return {
            "images": torch.from_numpy(np.stack(imgs)),
            "K": torch.from_numpy(np.stack(Ks)).float(),
            "R": torch.from_numpy(np.stack(Rs)).float(),
            "t": torch.from_numpy(np.stack(ts)).float(),
            "depth_min": torch.tensor(dmin, dtype=torch.float32),
            "depth_max": torch.tensor(dmax, dtype=torch.float32),
            "depth_values": torch.linspace(dmin, dmax, self.num_depths, dtype=torch.float32),
            "depth_gt": torch.from_numpy(depth_gt),
            "mask": torch.from_numpy(mask),
            "visible": torch.from_numpy(visible),
            "textured": torch.from_numpy(np.ascontiguousarray(textured)),
            "background": torch.from_numpy(np.ascontiguousarray(background & ~mask)),
            "view_ids": torch.tensor(views, dtype=torch.int64),
            "scene": sc.name,
        }
