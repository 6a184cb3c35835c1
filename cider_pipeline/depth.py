"""The depth stage: a depth and a confidence map for every view of a workspace.

For each reference view the network (or the plane-sweep baseline) sees the view and its best
``num_views - 1`` sources from ``pair.txt`` (those scoring at least ``min_source_score`` times
the best one, :func:`cider_pipeline.views.select_sources`), resized so that the longer side is at most
``max_size`` and padded (right and bottom, which leaves K unchanged) to a multiple of 32.
The network's depth map comes out at 1/4 of that resolution; ``resolution`` ``half`` or
``full`` refines it photometrically to that fraction (:mod:`cider_pipeline.refine`).  It is
cropped to the image (padding removed) and written with the camera of its own resolution (see
:mod:`cider_pipeline.workspace` for the files).  A view is done when its files exist and the
record says they were made with the same settings and inputs; reruns skip it.
"""
from __future__ import annotations

import functools
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from tqdm import tqdm

from . import planesweep, refine
from . import workspace as ws
from .device import available_memory, parse_memory, pick_device
from .geometry import Camera, camera_from_mvsnet, fit_size, normals_from_depth, pad_size
from .io import mvsnet
from .io.colmap import write_colmap_array
from .io.images import read_image, write_image
from .io.pfm import read_pfm, write_pfm
from .model import FEATURE_OFFSET
from .model.engine.optimize import for_inference
from .model.engine.tiling import estimate_bytes, plan_tile, tiled_forward
from .preview import confidence_preview, depth_preview
from .raster import colors_at_depth_resolution
from .stage import Stage, resolve_preset, running
from .utils import CiderError, atomic_write_text, file_fingerprint, settings_hash, steady_malloc
from .views import MIN_RELATIVE_SCORE, check_min_relative_score, select_sources
from .weights import load_network

logger = logging.getLogger("cider")

# min_source_score: sources scoring below this fraction of the view's best are not used
# (:func:`cider_pipeline.views.select_sources`).  The network and the plane sweep run at the
# preset's D: the paper's 192 by default (the packaged weights score better at 192 than at 96,
# in twice the time: docs/BENCHMARKS.md, "Depth quality on the shared sets").  resolution: the
# network's 1/4 map refined to the full input resolution by default (more points, sharper
# edges and better depth on every set measured, docs/BENCHMARKS.md, "Depth resolution");
# "quarter" is the paper's own.
confs = {
    "fast": {"max_size": 640, "num_depths": 96, "num_views": 3, "min_source_score": MIN_RELATIVE_SCORE,
             "resolution": "quarter"},
    "default": {"max_size": 1600, "num_depths": 192, "num_views": 5, "min_source_score": MIN_RELATIVE_SCORE,
                "resolution": "full"},
    "high": {"max_size": 2048, "num_depths": 256, "num_views": 7, "min_source_score": MIN_RELATIVE_SCORE,
             "resolution": "full"},
}

METHODS = ("cider", "planesweep")


@dataclass
class NetworkInput:
    images: torch.Tensor      # (1, N, 3, Hp, Wp) in [0, 1]
    K: torch.Tensor           # (1, N, 3, 3) at the padded input resolution
    R: torch.Tensor
    t: torch.Tensor
    depth_min: torch.Tensor   # (1,)
    depth_max: torch.Tensor
    ref_camera: Camera        # the reference camera at the resized (unpadded) resolution
    size: tuple[int, int]     # (w, h) of the resized reference before padding


def prepare_input(views: list[ws.View], ref: int, sources: list[int], max_size: int,
                  image_cache: dict | None = None) -> NetworkInput:
    """Resize and pad the reference and its sources onto one canvas, cameras adjusted."""
    by_index = {v.index: v for v in views}
    ref_view = by_index[ref]
    w, h = fit_size(ref_view.camera.width, ref_view.camera.height, max_size)
    Wp, Hp = pad_size(w, h)
    imgs, Ks, Rs, ts = [], [], [], []
    ref_cam = None
    for i in [ref] + list(sources):
        v = by_index[i]
        if image_cache is not None and i in image_cache:
            img = image_cache[i]
        else:
            img = read_image(v.image_path)
            if image_cache is not None:
                image_cache[i] = img
        H0, W0 = img.shape[:2]
        if i == ref:
            wi, hi = w, h
        else:  # a source of another size: fit it into the same canvas
            s = min(Wp / W0, Hp / H0, max_size / max(W0, H0), 1.0)
            wi, hi = max(1, int(round(W0 * s))), max(1, int(round(H0 * s)))
        cam = v.camera
        if (cam.width, cam.height) != (W0, H0):
            cam = cam.resized_to(W0, H0)
        cam = cam.resized_to(wi, hi)
        if (wi, hi) != (W0, H0):
            img = cv2.resize(img, (wi, hi), interpolation=cv2.INTER_AREA)
        canvas = np.zeros((Hp, Wp, 3), np.uint8)
        canvas[:hi, :wi] = img
        imgs.append(torch.from_numpy(canvas).permute(2, 0, 1).float() / 255.0)
        Ks.append(torch.from_numpy(cam.K).float())
        Rs.append(torch.from_numpy(cam.R).float())
        ts.append(torch.from_numpy(cam.t).float())
        if i == ref:
            ref_cam = cam
    dmin, dmax = ref_view.camera.depth_range
    return NetworkInput(
        images=torch.stack(imgs)[None], K=torch.stack(Ks)[None], R=torch.stack(Rs)[None],
        t=torch.stack(ts)[None], depth_min=torch.tensor([dmin], dtype=torch.float32),
        depth_max=torch.tensor([dmax], dtype=torch.float32), ref_camera=ref_cam, size=(w, h))


def depth_camera(ref_camera: Camera, offset: float = 0.0, scale: float = 0.25) -> Camera:
    """The camera of a depth map at ``scale`` of the resized reference (cropped to the image).

    ``offset`` moves the principal point (in depth-map pixels) for methods whose output pixel
    k is not centred at image coordinate (k + 0.5) / scale: the network's is
    :data:`cider_pipeline.model.FEATURE_OFFSET`.
    """
    cam = refine.fine_camera(ref_camera, scale)
    cam.K[0, 2] += offset
    cam.K[1, 2] += offset
    return cam


def plan_network_tile(model, inp: NetworkInput, num_depths: int, max_memory: int | None) -> int | None:
    """The tile core size (feature pixels) for a budget of ``max_memory`` bytes, None: untiled.

    Raises CiderError when even the smallest tile does not fit.
    """
    budget = int(0.85 * available_memory()) if max_memory is None else max_memory
    _, N, _, Hp, Wp = inp.images.shape
    h, w = Hp // 4, Wp // 4
    try:
        return plan_tile(model.config, h, w, num_depths, N, budget)
    except MemoryError as e:
        raise CiderError(f"out of memory: {e} at {Wp}x{Hp}, D={num_depths}, N={N}; "
                         "lower --max-size or --num-depths, or raise --max-memory") from None


#: A view whose forward is estimated above this many bytes runs with glibc's mmap threshold fixed
#: (:func:`~cider_pipeline.utils.steady_malloc`): a steady peak at 1600x1200, the same speed there.
#: Smaller views keep glibc's own threshold; fixed, the bundled example's depth stage was 17 % slower.
STEADY_MALLOC_BYTES = 1 << 30


def steady_malloc_for(config, h: int, w: int, num_depths: int, num_views: int) -> bool:
    """:func:`~cider_pipeline.utils.steady_malloc` for a forward on an (h, w) feature map that is
    estimated above :data:`STEADY_MALLOC_BYTES`; returns whether the threshold is fixed now."""
    if estimate_bytes(config, h, w, num_depths, num_views) < STEADY_MALLOC_BYTES:
        return False
    return steady_malloc()


def run_network(model, inp: NetworkInput, num_depths: int, device: torch.device, tile: int | None = None):
    """Depth and confidence of the reference view; ``tile``: see :mod:`.model.engine.tiling`."""
    args = (inp.images.to(device), inp.K.to(device), inp.R.to(device), inp.t.to(device),
            inp.depth_min.to(device), inp.depth_max.to(device), num_depths)
    if tile is not None:
        out = tiled_forward(model, *args, tile=tile)
    else:
        with torch.inference_mode():
            out = model(*args)
    return out["depth"][0].float().cpu().numpy(), out["confidence"][0].float().cpu().numpy()


def read_depth_camera(root: Path, view: ws.View) -> Camera:
    """The camera of a view's depth map, from ``depth/NNNNNNNN_cam.txt`` and the map's size."""
    p = ws.depth_paths(root, view.index)
    h, w = read_pfm(p["depth"]).shape[:2]
    E, K, rng = mvsnet.read_cam(p["cam"])
    return camera_from_mvsnet(E, K, w, h, name=view.name, depth_range=rng)


def write_color_map(root: Path, view: ws.View, cam: Camera, image: np.ndarray | None = None) -> None:
    """``depth/NNNNNNNN_color.png``: the view's image resampled onto the depth map's grid
    (:func:`~cider_pipeline.raster.colors_at_depth_resolution`), what ``cider fuse`` colours the
    points with, so that fusion need not decode the photos again.  ``image``: the decoded photo,
    if at hand."""
    if image is None:
        image = read_image(view.image_path)
    image_cam = view.camera
    if (image_cam.width, image_cam.height) != (image.shape[1], image.shape[0]):
        image_cam = image_cam.resized_to(image.shape[1], image.shape[0])
    write_image(ws.depth_paths(root, view.index)["color"], colors_at_depth_resolution(image, image_cam, cam))


def write_view_outputs(root: Path, view: ws.View, depth: np.ndarray, conf: np.ndarray,
                       cam: Camera, depth_range: tuple[float, float], image: np.ndarray | None = None) -> list[Path]:
    """Write a view's depth, confidence, camera, colours, previews and COLMAP-format maps
    (atomically; ``image``: the decoded photo, if at hand); returns the files written."""
    p = ws.depth_paths(root, view.index)
    write_color_map(root, view, cam, image)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
    conf = np.clip(np.nan_to_num(conf), 0, 1).astype(np.float32)
    write_image(p["depth_png"], depth_preview(depth, *depth_range))
    write_image(p["conf_png"], confidence_preview(conf))
    stereo = root / ws.STEREO
    write_colmap_array(stereo / "depth_maps" / f"{view.name}.geometric.bin", depth)
    write_colmap_array(stereo / "normal_maps" / f"{view.name}.geometric.bin",
                       normals_from_depth(depth, cam.K))
    mvsnet.write_cam(p["cam"], cam.extrinsic, cam.K, depth_range[0], depth_range[1])
    write_pfm(p["conf"], conf)
    write_pfm(p["depth"], depth)  # last: its presence (with the record) marks the view done
    return [p[k] for k in ("color", "depth_png", "conf_png", "cam", "conf", "depth")] + [
        stereo / "depth_maps" / f"{view.name}.geometric.bin", stereo / "normal_maps" / f"{view.name}.geometric.bin"]


def write_colmap_configs(root: Path, views: list[ws.View], num_sources: int) -> None:
    """stereo/fusion.cfg and stereo/patch-match.cfg, so COLMAP's own tools read our maps."""
    by_index = {v.index: v for v in views}
    have = [v for v in views if ws.depth_paths(root, v.index)["depth"].exists()]
    atomic_write_text(root / ws.STEREO / "fusion.cfg", "".join(f"{v.name}\n" for v in have))
    lines = []
    for v in views:
        srcs = [by_index[s].name for s, _ in v.sources[:num_sources] if s in by_index]
        if srcs:
            lines += [v.name, ", ".join(srcs)]
    atomic_write_text(root / ws.STEREO / "patch-match.cfg", "\n".join(lines) + "\n")


def _split_color(recorded: dict | None) -> tuple[dict, dict]:
    """A view's recorded files as (the maps, its colour map): a rerun makes the colour map again
    on its own, from the photo."""
    maps, color = {}, {}
    for k, f in (recorded or {}).items():
        (color if k.endswith("_color.png") else maps)[k] = f
    return maps, color


def view_key(settings: dict, views_by_index: dict, ref: int, sources: list[int], root: Path) -> str:
    """A fingerprint of everything a view's depth depends on: settings, images, cameras."""
    parts = dict(settings)
    for i in [ref] + sources:
        v = views_by_index[i]
        parts[f"img{i}"] = file_fingerprint(v.image_path)
        parts[f"cam{i}"] = file_fingerprint(root / ws.CAMS / mvsnet.cam_filename(i))
    parts["sources"] = list(sources)
    return settings_hash(parts)


def _deterministic(fn):
    """Run ``fn`` with torch's deterministic kernels, restoring the caller's setting after.

    The setting is process-wide, and deterministic kernels slow down later training in the same
    process (tests, benchmarks, `cider adapt` after `cider depth`) on the CPU.
    """
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        prev = torch.are_deterministic_algorithms_enabled()
        prev_warn = torch.is_deterministic_algorithms_warn_only_enabled()
        prev_bench = torch.backends.cudnn.benchmark
        deterministic_torch()
        try:
            return fn(*args, **kwargs)
        finally:
            torch.use_deterministic_algorithms(prev, warn_only=prev_warn)
            torch.backends.cudnn.benchmark = prev_bench
    return wrapper


def resolve_settings(conf: str, method: str, overrides: dict) -> dict:
    """The preset ``conf`` with the non-None ``overrides``, checked (CiderError on bad values)."""
    if method not in METHODS:
        raise CiderError(f"unknown method {method!r} (choose from {', '.join(METHODS)})")
    c = resolve_preset("depth", confs, conf, overrides)
    try:
        c["min_source_score"] = check_min_relative_score(c["min_source_score"])
    except ValueError as e:
        raise CiderError(str(e)) from None
    if c["num_views"] < 2:
        raise CiderError("--num-views must be at least 2 (the reference and one source)")
    if c["num_depths"] < 2:
        raise CiderError("--num-depths must be at least 2")
    if c["max_size"] < 32:
        raise CiderError("--max-size must be at least 32")
    if c["resolution"] not in refine.SCALES:
        raise CiderError(f"unknown resolution {c['resolution']!r} (choose from {', '.join(refine.SCALES)})")
    return c


@dataclass
class Estimator:
    """What computes a view's depth: the network (with its weights) or the plane sweep."""

    method: str
    model: object          # the network for inference, or None (plane sweep)
    weights: str           # fingerprint of the weights ("planesweep" for the plane sweep)
    weights_source: str | None  # "given", "packaged", "adapted" (None: plane sweep)
    random: bool           # the network runs with random weights
    offset: float          # where the depth map's pixel k lies (see :func:`depth_camera`)


def load_estimator(root: Path, method: str, checkpoint, use_adapted: bool, dev: torch.device) -> Estimator:
    """The network with the weights to use (given, adapted to this workspace, or packaged),
    or the plane sweep."""
    if method != "cider":
        return Estimator(method, None, "planesweep", None, False, planesweep.DEPTH_MAP_OFFSET)
    source = "given" if checkpoint is not None else "packaged"
    if checkpoint is None and use_adapted and ws.adapted_weights_path(root).exists():
        checkpoint = ws.adapted_weights_path(root)
        source = "adapted"
        logger.info("depth: using the weights adapted to this workspace (%s)", checkpoint)
    model, meta = load_network(checkpoint)
    model = for_inference(model.eval()).to(dev)
    if meta["random"]:
        logger.warning("NO TRAINED WEIGHTS ARE PACKAGED: the network runs with RANDOM weights; "
                       "its depth maps are meaningless (pass --checkpoint PATH).")
    return Estimator(method, model, meta["fingerprint"], source, bool(meta["random"]), FEATURE_OFFSET)


def plan_views(stage: Stage, views: list[ws.View], c: dict, views_subset, done: dict,
               written: dict) -> tuple[list, list[int], list[int]]:
    """(to compute: (view, sources, key), up to date: indices, without sources: indices), from the
    record's finished views ``done`` and the files it recorded for them, ``written``."""
    by_index = {v.index: v for v in views}
    todo, skipped, no_sources = [], [], []
    for v in views:
        if views_subset is not None and v.index not in views_subset:
            continue
        srcs = select_sources(v.sources, c["num_views"] - 1, c["min_source_score"])
        if not srcs:
            no_sources.append(v.index)
            continue
        key = view_key(stage.settings, by_index, v.index, srcs, stage.root)
        p = ws.depth_paths(stage.root, v.index)
        if stage.item_up_to_date(done, v.index, key) and all(p[k].exists() for k in ("depth", "conf", "cam")) \
                and not stage.damaged(_split_color(written.get(str(v.index)))[0]):
            skipped.append(v.index)
        else:
            todo.append((v, srcs, key))
    for i in no_sources:
        logger.warning("view %d (%s) has no source views in pair.txt; skipped", i, by_index[i].name)
    return todo, skipped, no_sources


def estimate_view(est: Estimator, inp: NetworkInput, num_depths: int, dev: torch.device, budget: int | None,
                  index: int, max_size: int) -> tuple[np.ndarray, np.ndarray, Camera, bool]:
    """Depth and confidence of one view cropped to its image, their camera, and whether the
    network ran in tiles (the memory budget)."""
    tile = None
    if est.method == "cider" and dev.type == "cpu":
        _, N, _, Hp, Wp = inp.images.shape
        if steady_malloc_for(est.model.config, Hp // 4, Wp // 4, num_depths, N):
            logger.debug("view %d: glibc's mmap threshold fixed (a large forward)", index)
    if est.method == "cider" and (dev.type == "cpu" or budget is not None):
        tile = plan_network_tile(est.model, inp, num_depths, budget)
        if tile is not None:
            logger.info("view %d: tiles of %d feature pixels (memory budget)", index, tile)
    try:
        if est.method == "cider":
            depth, confmap = run_network(est.model, inp, num_depths, dev, tile)
        else:
            depth, confmap = planesweep.plane_sweep(inp, num_depths, dev)
    except (RuntimeError, MemoryError) as e:
        if "memory" in str(e).lower() or isinstance(e, MemoryError):
            raise CiderError(f"out of memory on view {index} at max size {max_size}: "
                             "lower --max-size (or --num-depths), or cap it with --max-memory") from None
        raise
    cam = depth_camera(inp.ref_camera, est.offset)
    return depth[: cam.height, : cam.width], confmap[: cam.height, : cam.width], cam, tile is not None


def compute_view(root: Path, est: Estimator, views: list[ws.View], view: ws.View, sources: list[int], c: dict,
                 dev: torch.device, budget: int | None, cache: dict | None = None) -> tuple[list[Path], bool]:
    """One view, start to end: its inputs read, its depth estimated, its files written
    (:func:`write_view_outputs`); returns the files and whether the network ran in tiles.
    ``c``: the stage's settings (:func:`resolve_settings`); ``cache``: decoded photos by view
    index, shared between consecutive calls."""
    inp = prepare_input(views, view.index, sources, c["max_size"], cache)
    depth, confmap, cam, was_tiled = estimate_view(est, inp, c["num_depths"], dev, budget, view.index, c["max_size"])
    depth, confmap, cam = refine.refine(inp, depth, confmap, cam, c["num_depths"], c["resolution"])
    image = cache.get(view.index) if cache is not None else None
    return write_view_outputs(root, view, depth, confmap, cam, view.camera.depth_range, image), was_tiled


@_deterministic
def main(workspace_dir, conf: str = "default", *, method: str = "cider", checkpoint=None,
         max_size: int | None = None, num_depths: int | None = None, num_views: int | None = None,
         min_source_score: float | None = None, resolution: str | None = None, device: str = "auto",
         overwrite: bool = False, progress: bool = True,
         views_subset: list[int] | None = None, use_adapted: bool = True, max_memory=None, cluster=None) -> dict:
    """Compute depth maps for every view of ``workspace_dir``; returns a summary dict.

    Without ``checkpoint``, the network uses the workspace's adapted weights
    (``OUT/adapt/cider.pt``, written by ``cider adapt``) when they exist and ``use_adapted``,
    else the packaged checkpoint.

    ``max_memory`` (bytes or a string such as ``"8G"``; default: what the machine has free
    when each view starts, on the CPU) bounds the network's working memory: a view that would
    need more runs in overlapping spatial tiles (:mod:`.model.engine.tiling`; the same result up to
    float rounding).  It does not enter the view's settings fingerprint.

    ``cluster`` (a :class:`cider_pipeline.depth_cluster.RayCluster`): the views to compute run
    on its workers instead of in this process; the record is kept here all the same.
    """
    c = resolve_settings(conf, method, {"max_size": max_size, "num_depths": num_depths, "num_views": num_views,
                                        "min_source_score": min_source_score, "resolution": resolution})
    root = Path(workspace_dir)
    with running(root, create=False):
        views = ws.load_views(root, c["num_depths"])
        by_index = {v.index: v for v in views}
        dev = pick_device(device)
        budget = parse_memory(max_memory)
        t0 = time.time()
        est = load_estimator(root, method, checkpoint, use_adapted, dev)
        stage = Stage(root, "depth", {"method": method, "weights": est.weights, **c}, overwrite=overwrite)
        done = stage.items("views")
        written = {k: v for k, v in (stage.record.get("outputs") or {}).items() if k in done}
        todo, skipped, no_sources = plan_views(stage, views, c, views_subset, done, written)
        if not todo and not skipped:
            raise CiderError(f"{root}: no view has source views to compute depth from")

        tiled = []

        def begin(v):
            if done.pop(str(v.index), None) is not None:  # its files are replaced one by one: not done meanwhile
                written.pop(str(v.index), None)
                stage.write_record(settings=stage.settings, views=done, outputs=written)

        def finish(v, key, files, was_tiled):
            if was_tiled:
                tiled.append(v.index)
            done[str(v.index)] = key
            written[str(v.index)] = stage.fingerprints(files)
            stage.write_record(settings=stage.settings, views=done, outputs=written)

        cluster_stats = None
        if cluster is not None:  # the views on a cluster's workers (cider_pipeline.depth_cluster)
            cluster_stats = cluster.compute_views(
                todo, begin, finish, root=root, c=c, method=method, checkpoint=checkpoint, use_adapted=use_adapted,
                device=device, budget=budget, weights=est.weights, progress=progress)
        else:
            cache: dict = {}
            for v, srcs, key in tqdm(todo, desc=f"depth ({method})", unit="view", disable=not progress):
                begin(v)
                finish(v, key, *compute_view(root, est, views, v, srcs, c, dev, budget, cache))
                for i in list(cache):  # keep the cache small: images of nearby views are reused
                    if i not in [v.index] + srcs:
                        del cache[i]
        for i in skipped:  # a colour map missing or damaged (it only resamples the photo): made again alone
            color = ws.depth_paths(root, i)["color"]
            if not color.exists() or stage.damaged(_split_color(written.get(str(i)))[1]):
                write_color_map(root, by_index[i], read_depth_camera(root, by_index[i]))
                if str(i) in written:
                    written[str(i)].update(stage.fingerprints([color]))
        stage.write_record(settings=stage.settings, views=done, outputs=written)
        write_colmap_configs(root, views, c["num_views"] - 1)
    return {
        "views": len(views), "computed": len(todo), "skipped": len(skipped),
        "no_sources": no_sources, "random_weights": est.random,
        "method": method, "device": str(dev), "seconds": time.time() - t0, "weights": est.weights_source,
        "tiled": tiled, **c, **({"cluster": cluster_stats} if cluster_stats is not None else {}),
    }


def deterministic_torch() -> None:
    """Ask torch for deterministic kernels (a warning, not an error, where an op has none).

    On the CPU the same inputs, settings and thread count give byte-identical maps; a
    different thread count may change the network's last bits (see docs/RELIABILITY.md).
    On CUDA, cuBLAS needs ``CUBLAS_WORKSPACE_CONFIG`` before it starts; it is set here
    unless the user set it.
    """
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.backends.cudnn.benchmark = False
