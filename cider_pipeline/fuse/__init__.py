"""Fusion: a workspace's per-view depth maps to one coloured point cloud with normals (``fused.ply``).

The stage (:func:`main`, ``cider fuse``), step by step:

1. its settings: a named preset of :data:`confs` and the caller's overrides;
2. under the workspace lock, the views that have a depth map, a confidence map and a camera
   (``depth/``), their object masks if a mask folder is given, and the fingerprints of all
   these: when the record ``records/fuse.json`` says the PLY was made from exactly those
   settings and inputs, it is kept;
3. :func:`~cider_pipeline.fuse.consistency.fuse_streamed` fuses the views in order, each
   checked against the sources ``cider depth`` gave it; a view's depth, confidence, camera,
   mask and colours are read (in threads) when a reference needs them, and dropped when memory
   (:data:`RESIDENT_PIXELS`) is needed for others, so memory does not grow with the views;
   with ``tiles`` (``cider fuse --tiles``) or a ``cluster`` (``--cluster ray``) space is cut
   into tiles fused one by one or as cluster tasks (:mod:`cider_pipeline.fuse.tiles`: the same
   PLY bytes), each tile's points kept in ``records/fuse-tiles/`` until all are done
   (:mod:`cider_pipeline.fuse.parts`; an interrupted run resumes with the tiles not done);
4. the free-space check (the ``default`` preset) drops the fused points that lie in front of the
   surface of at least two views (:mod:`~cider_pipeline.fuse.consistency`, step 5), every view
   read once more where it is no longer in memory (in tiles: on the merged points, chunk by chunk);
5. the PLY and the record are written.

Where things are:

- **the consistency rule** (when a reference pixel and a source pixel agree, how many must,
  how the points, colours and normals are made): :mod:`cider_pipeline.fuse.consistency`, its
  module docstring and ``_consistent_pairs``;
- the compiled kernel doing the same per-pixel work bit for bit: :mod:`cider_pipeline.fuse.kernel`
  and ``_fusekernel.c`` beside it;
- colours and masks on the depth map's pixel grid (shared with ``cider depth``):
  :mod:`cider_pipeline.raster`;
- the stage's ritual (preset, lock, record): :mod:`cider_pipeline.stage`.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from tqdm import tqdm

from .. import workspace as ws
from ..io.pfm import read_pfm_shape
from ..io.ply import write_ply, write_ply_chunks
from ..raster import find_masks
from ..stage import Stage, require_intact, resolve_preset, running
from ..utils import CiderError, file_fingerprint
from ..views import MIN_RELATIVE_SCORE, check_min_relative_score, select_sources
from . import parts as tile_parts
from . import tiles as tiling
from .consistency import FusionResult, free_space_keep, fuse_streamed, fuse_views

__all__ = ["FusionResult", "confs", "fuse_views", "main"]

logger = logging.getLogger("cider")

#: MVSNet's published values (DTU): probability 0.8, 1 px, 1 % depth, 3 consistent views.
_PAPER = {
    "min_confidence": 0.8,
    "max_rel_depth_diff": 0.01,
    "max_reproj_error": 1.0,
    "min_views": 3,
    "num_sources": 10,
    "min_source_score": MIN_RELATIVE_SCORE,
    "dedup": True,
    "max_normal_error": None,
}

#: MVSNet's rules plus the free-space check (:mod:`~cider_pipeline.fuse.consistency`, step 5):
#: a fused point in front of the surface of 2 views by more than 0.75 % is dropped (silhouette
#: halos; docs/BENCHMARKS.md, "The free-space check")
_DEFAULT = {**_PAPER, "free_space_margin": 0.0075, "free_space_views": 2}

confs = {
    "default": dict(_DEFAULT),
    # The MVSNet paper's rules alone (no free-space check): more points, halos along silhouettes.
    "paper": {**_PAPER, "free_space_margin": None, "free_space_views": 2},
    # The default rules plus COLMAP's normal check: a source pixel counts only where its normal
    # is within 10 deg of the reference pixel's.  Drops points whose depth agrees but whose
    # surface does not (noise on weak texture, silhouette halos): a higher F-score on every
    # benchmark set (docs/BENCHMARKS.md, "The normal check").
    "normals": {**_DEFAULT, "max_normal_error": 10.0},
    # Half the source views checked per reference: faster.
    "fast": {**_DEFAULT, "num_sources": 5},
    # Stricter: more confident and tighter depth agreement; fewer, more accurate points.
    "high": {**_DEFAULT, "min_confidence": 0.9, "max_rel_depth_diff": 0.005},
}

#: depth pixels of views fusion holds in memory at once (at least a reference and its sources):
#: its memory is this many pixels' tables (about 60 bytes each) plus the cloud, whatever the
#: number of views (docs/BENCHMARKS.md, "Fusion memory"); 8 M holds a reference and 10 sources
#: of full-resolution 800x600 maps, so those are read once
RESIDENT_PIXELS = 1 << 23

#: settings that records written before they existed lack, with the value that behaves as
#: those records did: left out of the record while they have it, so such a record stays valid
_RECORDED_SINCE = {"max_normal_error": None, "free_space_margin": None, "free_space_views": 2}


def main(workspace_dir, conf: str = "default", *, min_confidence: float | None = None,
         min_views: int | None = None, max_rel_depth_diff: float | None = None,
         max_reproj_error: float | None = None, min_source_score: float | None = None,
         max_normal_error: float | None = None, free_space_margin: float | None = None,
         free_space_views: int | None = None, output=None,
         overwrite: bool = False, progress: bool = True, masks=None, tiles=None, cluster=None,
         max_memory: int | None = None) -> dict:
    """Fuse the depth maps of a workspace into ``fused.ply`` (or ``output``).

    Each view is checked against the sources ``cider depth`` gives it: those of ``pair.txt``
    scoring at least ``min_source_score`` times the best one (:func:`~cider_pipeline.views.select_sources`),
    up to ``num_sources``, among the views with depth maps.

    ``max_normal_error`` (degrees; 0 = off) overrides the preset's normal check,
    ``free_space_margin`` (relative depth; 0 = off) and ``free_space_views`` its free-space
    check (:mod:`cider_pipeline.fuse.consistency`).

    ``masks``: a folder of object masks (one image per view, see
    :func:`~cider_pipeline.raster.find_masks`; white = object): pixels outside a view's mask are
    neither fused nor used as evidence (COLMAP's ``StereoFusion.mask_path``).  Views without a
    mask are fused whole, with a warning.

    ``tiles``: fuse in tiles of space, one after another (memory: a tile's views and points):
    a count (that many or the few more a grid needs, :func:`~cider_pipeline.fuse.tiles.grid_for`), a grid ``(nx, ny,
    nz)`` or its text (``"9"``, ``"3x3"``, ``"3x3x1"``, :func:`parse_tiles`).  ``cluster``: a
    :class:`~cider_pipeline.depth_cluster.RayCluster`: the tiles run as its tasks (default
    ``tiles``: 2 per worker).  ``max_memory`` (bytes; instead of ``tiles``): as many tiles as
    keep a tile's estimated memory within it (:func:`~cider_pipeline.fuse.tiles.grid_for_memory`:
    the views' tables and at most a point per pixel of the tile).  Either way the PLY is the bytes
    of a run in one piece (:mod:`cider_pipeline.fuse.tiles`), so the record does not tell them
    apart.

    Returns a summary: ``output``, ``num_points``, ``free_space_dropped`` (points the free-space
    check dropped; None when off), ``views_histogram`` ``{k: points from k
    views}``, ``num_views`` (views fused), ``skipped_views`` (names of views without depth),
    ``time_s``, ``settings`` and ``skipped`` (True when an up-to-date result was kept); in
    tiles also ``tiles`` (``grid``, ``count``, ``resumed``: parts kept from an interrupted run,
    ``undecided``: the tiles' pixels they could not decide alone, ``settled_points``: the points
    among them, :func:`~cider_pipeline.fuse.tiles.resolve`; ``max_tries`` and ``margin_links``:
    the most runs and the widest margin of a tile, in link distances; ``views_read``: by all the
    tiles' last runs; ``survey_seconds``) and with a cluster ``cluster`` (``workers``,
    ``wall_seconds``, ``start_seconds``).
    """
    grid_spec = parse_tiles(tiles) if tiles is not None else None
    if max_memory is not None:
        if grid_spec is not None:
            raise CiderError("give --tiles or --max-memory, not both")
        if int(max_memory) <= 0:
            raise CiderError(f"--max-memory must be positive, got {max_memory}")
        grid_spec = ("memory", int(max_memory))
    t0 = time.time()
    root = Path(workspace_dir)
    settings = _settings(conf, {"min_confidence": min_confidence, "min_views": min_views,
                                "max_rel_depth_diff": max_rel_depth_diff,
                                "max_reproj_error": max_reproj_error, "min_source_score": min_source_score,
                                "max_normal_error": max_normal_error, "free_space_margin": free_space_margin,
                                "free_space_views": free_space_views})
    output = root / ws.FUSED if output is None else Path(output)
    with running(root, create=False):
        present, missing = _views_with_depth(root)
        # the colour maps too where they exist (a missing one: the colours come from the photo)
        require_intact(root, "depth", [p for v in present for k, p in ws.depth_paths(root, v.index).items()
                                       if k in ("depth", "conf", "cam") or (k == "color" and p.exists())])
        mask_files = _mask_files(masks, present)
        run = Stage(root, "fuse", settings=ws.record_settings(settings, _RECORDED_SINCE),
                    inputs=_fingerprints(root, present, mask_files), overwrite=overwrite)
        record = run.up_to_date(settings=run.settings, inputs=run.inputs, output=str(output.resolve()),
                                outputs=[output],
                                check=lambda r: r.get("output_fingerprint") == file_fingerprint(output)
                                and not run.damaged(r.get("outputs")))
        if record is not None:
            return {**_summary_from_record(record), "skipped": True}

        extra = {}
        if grid_spec is None and cluster is None:
            result = _fuse(root, present, mask_files, settings, progress)
            stats = result.stats
            write_ply(output, result.points, result.colors, result.normals)
        else:
            stats, extra = _fuse_tiled(root, present, mask_files, settings, run.inputs, output, grid_spec, cluster,
                                       progress)
        if stats["num_points"] == 0:
            logger.warning("fusion kept no points; the PLY is empty (try a lower min_confidence or min_views)")

        summary = {
            "output": str(output),
            "num_points": stats["num_points"],
            "free_space_dropped": stats.get("free_space_dropped"),
            "views_histogram": stats["views_histogram"],
            "num_views": len(present),
            "skipped_views": [v.name for v in missing],
            "time_s": round(time.time() - t0, 3),
            "settings": settings,
            "skipped": False,
            **extra,
        }
        run.write_record(
            settings=run.settings,
            inputs=run.inputs,
            output=str(output.resolve()),
            output_fingerprint=file_fingerprint(output),
            outputs=run.fingerprints([output]),
            summary={**summary, "views_histogram": {str(k): n for k, n in summary["views_histogram"].items()}},
            per_view={v.name: s for v, s in zip(present, stats["per_view"])},
        )
        if grid_spec is not None or cluster is not None:
            tile_parts.remove_parts(root)  # the PLY and its record are written: the parts are done with
    logger.info("fused %d points from %d views into %s", summary["num_points"], len(present), output)
    return summary


def _settings(conf: str, overrides: dict) -> dict:
    """The preset ``conf`` with the ``overrides`` that are not None, checked and typed."""
    settings = resolve_preset("fusion", confs, conf, overrides)
    settings["min_confidence"] = float(settings["min_confidence"])
    settings["max_rel_depth_diff"] = float(settings["max_rel_depth_diff"])
    settings["max_reproj_error"] = float(settings["max_reproj_error"])
    settings["min_views"] = int(settings["min_views"])
    settings["num_sources"] = int(settings["num_sources"])
    try:
        settings["min_source_score"] = check_min_relative_score(settings["min_source_score"])
    except ValueError as e:
        raise CiderError(str(e)) from None
    settings["dedup"] = bool(settings["dedup"])
    mne = settings["max_normal_error"]
    if mne is not None and not float(mne) >= 0:
        raise CiderError(f"max_normal_error must be an angle in degrees (0 turns the check off), got {mne}")
    settings["max_normal_error"] = None if mne is None or float(mne) == 0 else float(mne)  # 0: off
    fsm = settings["free_space_margin"]
    if fsm is not None and not 0 <= float(fsm) < 1:
        raise CiderError(f"free_space_margin must be a relative depth in [0, 1) (0 turns the check off), got {fsm}")
    settings["free_space_margin"] = None if fsm is None or float(fsm) == 0 else float(fsm)  # 0: off
    settings["free_space_views"] = int(settings["free_space_views"])
    if settings["free_space_views"] < 1:
        raise CiderError(f"free_space_views must be at least 1, got {settings['free_space_views']}")
    if settings["min_views"] < 1:
        raise CiderError(f"min_views must be at least 1, got {settings['min_views']}")
    return settings


def _views_with_depth(root: Path) -> tuple[list[ws.View], list[ws.View]]:
    """The workspace's views with a depth map, confidence and camera, and those without (warned)."""
    present, missing = [], []
    for v in ws.load_views(root):
        p = ws.depth_paths(root, v.index)
        (present if all(p[k].exists() for k in ("depth", "conf", "cam")) else missing).append(v)
    if not present:
        raise CiderError(f"no depth maps in {root / ws.DEPTH}; run 'cider depth' first")
    for v in missing:
        logger.warning("view %d (%s) has no depth map (or no confidence/camera); skipped", v.index, v.name)
    return present, missing


def _mask_files(masks, views: list[ws.View]) -> dict[str, Path]:
    """The mask file of each view's image name in the folder ``masks`` (none without a folder);
    a view without one is warned about and fused whole."""
    if masks is None:
        return {}
    mask_files = find_masks(masks, [v.name for v in views])
    for v in views:
        if v.name not in mask_files:
            logger.warning("no mask for view %d (%s) in %s; fused without a mask", v.index, v.name, masks)
    return mask_files


def _fingerprints(root: Path, views: list[ws.View], mask_files: dict[str, Path]) -> dict:
    """What the fused cloud is made from: ``pair.txt``, the masks, and per view its depth,
    confidence, camera and image."""
    inputs = {"pair": file_fingerprint(root / ws.PAIR)}
    for name, mp in mask_files.items():
        inputs[f"mask:{name}"] = file_fingerprint(mp)
    for v in views:
        p = ws.depth_paths(root, v.index)
        inputs[f"{v.index:08d}"] = [file_fingerprint(p[k]) for k in ("depth", "conf", "cam")] + [
            file_fingerprint(v.image_path)]
    return inputs


def parse_tiles(spec) -> int | tuple[int, int, int]:
    """The tiles of ``--tiles``: a count (``4``, ``"9"``) or a grid (``"3x3"``, ``"2x2x2"``,
    ``(3, 3, 1)``; x, y, z; z 1 when left out)."""
    if isinstance(spec, int) and not isinstance(spec, bool):
        parts = [spec]
    elif isinstance(spec, (tuple, list)):
        parts = list(spec)
    else:
        parts = str(spec).lower().split("x")
    try:
        nums = [int(p) for p in parts]
    except (TypeError, ValueError):
        raise CiderError(f"--tiles {spec}: give a count (e.g. 9) or a grid (e.g. 3x3 or 3x3x1)") from None
    if not 1 <= len(nums) <= 3 or any(k < 1 for k in nums):
        raise CiderError(f"--tiles {spec}: give a count (e.g. 9) or a grid (e.g. 3x3 or 3x3x1) of positive numbers")
    return nums[0] if len(nums) == 1 else tuple(nums + [1] * (3 - len(nums)))


def _fusion_inputs(root: Path, views: list[ws.View], settings: dict) -> tuple[list, list, int]:
    """The views' depth shapes, their sources (positions in ``views``) and the views held in memory."""
    position = {v.index: i for i, v in enumerate(views)}
    shapes = [_depth_shape(root, v) for v in views]
    # the sources of pair.txt that `cider depth` would use (the same relative-score rule, up to
    # num_sources of them), among the views with depth maps
    sources = [[position[s] for s in select_sources(v.sources, len(v.sources), settings["min_source_score"])
                if s in position][:settings["num_sources"]] for v in views]
    resident = max(1, RESIDENT_PIXELS // max(h * w for h, w in shapes))
    return shapes, sources, resident


def _rules(settings: dict) -> dict:
    return {k: settings[k] for k in ("min_confidence", "max_rel_depth_diff", "max_reproj_error", "min_views",
                                     "dedup", "max_normal_error")}


def _fuse(root: Path, views: list[ws.View], mask_files: dict[str, Path], settings: dict,
          progress: bool) -> FusionResult:
    """Fuse the views (:func:`~cider_pipeline.fuse.consistency.fuse_streamed`), each read when a
    reference needs it, at most :data:`RESIDENT_PIXELS` depth pixels of views in memory at once."""
    shapes, sources, resident = _fusion_inputs(root, views, settings)
    load = tile_parts.WorkspaceMaps(root, views, mask_files)
    with tqdm(total=len(views), desc="fuse", unit="view", disable=not progress) as bar:
        return fuse_streamed(shapes, load, sources, resident, **_rules(settings),
                             free_space_margin=settings["free_space_margin"],
                             free_space_views=settings["free_space_views"],
                             load_depth=tile_parts.WorkspaceMaps(root, views, mask_files, colors=False),
                             progress=lambda i: bar.update(1))


def _fuse_tiled(root: Path, views: list[ws.View], mask_files: dict[str, Path], settings: dict, inputs: dict,
                output: Path, grid_spec, cluster, progress: bool) -> tuple[dict, dict]:
    """Fuse in tiles (:mod:`cider_pipeline.fuse.tiles`), locally one after another or as the
    ``cluster``'s tasks, and write the PLY from the tiles' parts; returns the stats (as
    fuse_streamed's) and the summary's ``tiles`` (and ``cluster``)."""
    shapes, sources, resident = _fusion_inputs(root, views, settings)
    rules = _rules(settings)
    t0 = time.perf_counter()
    s = tiling.survey(shapes, tile_parts.WorkspaceMaps(root, views, mask_files, colors=False),
                      min_confidence=rules["min_confidence"], max_rel_depth_diff=rules["max_rel_depth_diff"],
                      max_reproj_error=rules["max_reproj_error"])
    survey_s = time.perf_counter() - t0
    lo, hi = s.box()

    def make_job(workers: int | None):
        spec = grid_spec if grid_spec is not None else 2 * (workers or 1)
        if isinstance(spec, tuple) and spec[0] == "memory":
            try:
                spec = tiling.grid_for_memory(s, sources, shapes, resident, spec[1])
            except ValueError as e:
                raise CiderError(f"--max-memory {spec[1] / 2**20:.1f} MiB is too little: {e}") from None
        grid = tiling.grid_for(spec, hi - lo) if isinstance(spec, int) else spec
        p = tiling.plan(s, grid)
        job = tile_parts.TileJob(str(root.resolve()), views, mask_files, shapes, sources, resident, rules, s, p,
                                 tile_parts.job_key(settings, inputs, grid))
        return job, [t.index for t in p.tiles if job.part(t.index).meta(verify=True) is None]

    metas: dict[int, dict] = {}
    extra = {}
    if cluster is None:
        job, todo = make_job(None)
        with tqdm(total=len(todo), desc="fuse (tiles)", unit="tile", disable=not progress) as bar:
            for i in todo:
                metas[i] = tile_parts.run_tile(job, i)
                bar.update()
    else:
        from . import cluster as fuse_cluster

        job, todo, stats = fuse_cluster.run_tiles(cluster, make_job, lambda m: metas.__setitem__(m["index"], m),
                                                  progress)
        extra["cluster"] = stats
    n = len(views)
    for t in job.plan.tiles:
        if t.index not in metas:
            metas[t.index] = job.part(t.index).meta()
    parts = [job.part(t.index) for t in job.plan.tiles]
    settled, settled_stats = tiling.resolve([q.doubt() for q in parts], n)
    parts.append(settled)
    total = sum(m["points"] for m in metas.values()) + len(settled.points)
    hist: dict[int, int] = {}
    # the free-space check, a rule per point, on the merged points chunk by chunk (the tiles fuse
    # without it): the points a run in one piece keeps
    keeps, dropped = None, None
    if settings["free_space_margin"] is not None:
        depth_maps = tile_parts.WorkspaceMaps(root, views, mask_files, colors=False)
        keeps = [free_space_keep(c[0], shapes, depth_maps, min_confidence=settings["min_confidence"],
                                 margin=settings["free_space_margin"], min_views=settings["free_space_views"])
                 for c in tiling.merge(parts, n)]
        dropped = int(sum(len(k) - int(np.count_nonzero(k)) for k in keeps))
        total -= dropped

    def chunks():
        for j, c in enumerate(tiling.merge(parts, n)):
            if keeps is not None:
                c = tuple(x[keeps[j]] for x in c)
            ks, cnt = np.unique(c[3], return_counts=True)
            for a, b in zip(ks, cnt):
                hist[int(a)] = hist.get(int(a), 0) + int(b)
            yield c[0], c[1], c[2]

    write_ply_chunks(output, total, chunks())
    per_view = [{"candidates": 0, "already_fused": 0, "fused": 0} for _ in range(n)]
    for m in metas.values():
        for v, st in m["per_view"].items():
            for k in per_view[int(v)]:
                per_view[int(v)][k] += int(st[k])
    for v, st in settled_stats.items():
        for k, x in st.items():
            per_view[v][k] += x
    whole = sum(bool(m.get("whole_scene")) for m in metas.values())
    if whole and len(metas) > 1:
        logger.warning("%d of %d tiles had to fuse the whole scene to decide their points (every view sees much of "
                       "it: long chains of dependence); fusing in one piece is faster here", whole, len(metas))
    link = job.plan.link
    extra["tiles"] = {"grid": list(job.plan.grid), "count": len(job.plan.tiles),
                      "resumed": len(job.plan.tiles) - len(todo),
                      "undecided": sum(m["undecided"] for m in metas.values()),
                      "settled_points": len(settled.points),
                      "views_read": sum(m["loads"] for m in metas.values()),
                      "max_tries": max(m["tries"] for m in metas.values()),
                      "margin_links": round(max(m["margin"] for m in metas.values()) / link, 3) if link > 0 else 0.0,
                      "survey_seconds": round(survey_s, 3)}
    return {"num_points": total, "views_histogram": dict(sorted(hist.items())), "per_view": per_view,
            "free_space_dropped": dropped}, extra


def _depth_shape(root: Path, v: ws.View) -> tuple[int, int]:
    """(height, width) of a view's depth map, from its header."""
    try:
        return read_pfm_shape(ws.depth_paths(root, v.index)["depth"])
    except CiderError as e:
        raise CiderError(f"{e}; rerun 'cider depth {root}' to make it again") from None


def _summary_from_record(record: dict) -> dict:
    summary = dict(record["summary"])
    summary["views_histogram"] = {int(k): v for k, v in summary["views_histogram"].items()}
    return summary
