"""`cider`: one thin click command per pipeline stage.

Each command maps its flags onto the stage's named preset and calls the stage's ``main()``;
user errors (:class:`cider_pipeline.utils.CiderError`) become a one-line message and exit
code 1, an interrupt (Ctrl-C or SIGTERM) exits with 130 and a hint that rerunning resumes.
The commands that write a workspace hold its lock ``OUT/.cider.lock`` through the stage
runner (:func:`cider_pipeline.stage.running`): one cider run per workspace.  Each command imports
its stage inside the command, so that ``cider --help`` and a mistyped flag answer at once
instead of after importing torch, pycolmap and open3d; it does so with the signals held back
(:func:`cider_pipeline.utils.signals_held`), so that an interrupt during the import of a compiled
library ends the run like any other interrupt instead of as that library's import failure.
"""
from __future__ import annotations

import errno
import functools
import logging
import sys
import time

import click

from cli import entry
from cli.entry import INTERRUPTED
from cider_pipeline.stage import running
from cider_pipeline.utils import CiderError, signals_held


class _Formatter(logging.Formatter):
    def format(self, record):
        return f"{record.levelname.lower()}: {record.getMessage()}"


def _setup_logging(verbose: bool) -> None:
    logger = logging.getLogger("cider")
    logger.handlers.clear()
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(_Formatter())
    logger.addHandler(h)
    logger.setLevel(logging.DEBUG if verbose else logging.INFO)
    logger.propagate = False


def _fail(msg: str, code: int = 1):
    click.echo(f"error: {msg}", err=True)
    sys.exit(code)


_OS_HINTS = {
    errno.ENOSPC: "; free some space and rerun the same command (finished results are kept)",
    errno.EDQUOT: "; free some space and rerun the same command (finished results are kept)",
    errno.EROFS: "; write the results to a writable folder (earlier results are kept)",
    errno.EACCES: "; write the results to a folder you may write to (earlier results are kept)",
    errno.EPERM: "; write the results to a folder you may write to (earlier results are kept)",
}


def handle_errors(fn):
    """Turn expected failures into one line on stderr and a non-zero exit code."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except CiderError as e:
            _fail(str(e))
        except KeyboardInterrupt:
            _fail(INTERRUPTED[len("error: "):], 130)
        except MemoryError:
            _fail("out of memory: lower --max-size (or --num-depths), or cap it with --max-memory")
        except OSError as e:
            where = f"{e.filename}: " if getattr(e, "filename", None) else ""
            _fail(f"{where}{e.strerror or e}{_OS_HINTS.get(e.errno, '')}")
    return wrapper


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="cider-mvs")
@click.option("--verbose", "-v", is_flag=True, help="Show debug messages (and COLMAP's log).")
@click.pass_context
def cli(ctx, verbose):
    """cider: camera poses, depth maps, a fused point cloud and a mesh from a folder of photos.

    Run `cider reconstruct PHOTOS OUT` for everything, or the stages one by one:
    `cider sfm`, `cider depth`, `cider fuse`, `cider mesh`, `cider report`. Every stage
    resumes where it stopped; `cider check OUT` verifies what they wrote.
    """
    ctx.ensure_object(dict)
    ctx.obj["verbose"] = verbose
    _setup_logging(verbose)


# --- options shared by `sfm` / `depth` / `fuse` and `reconstruct` ---------------------------

def sfm_options(f):
    opts = [
        click.option("--sfm-preset", type=click.Choice(["fast", "default", "high"]), default="default",
                     show_default=True, help="SfM preset (feature image size, feature count, matcher)."),
        click.option("--matcher", type=click.Choice(["auto", "exhaustive", "sequential", "spatial"]),
                     default="auto", show_default=True,
                     help="Feature matching: auto = the preset's (exhaustive) up to 100 images, sequential above."),
        click.option("--mapper", type=click.Choice(["auto", "incremental", "global"]), default="auto",
                     show_default=True,
                     help="COLMAP mapping: auto = incremental up to 100 images, global above."),
        click.option("--camera-model", default="SIMPLE_RADIAL", show_default=True,
                     help="COLMAP camera model for the photos (SIMPLE_RADIAL, PINHOLE, OPENCV, ...)."),
        click.option("--single-camera", is_flag=True, help="All photos share one camera (same lens and size)."),
        click.option("--second-pass/--no-second-pass", default=True, show_default=True,
                     help="When the first SfM pass leaves photos unregistered, run a second one with "
                          "stronger settings (DSP-SIFT with affine shapes, one camera per size and "
                          "EXIF camera), and a third (more keypoints, guided matching, fewer inliers to "
                          "register, pinhole cameras) if photos still stay unregistered; keep the pass "
                          "that registers more."),
        click.option("--max-image-size", type=int, default=None,
                     help="Longest image side for feature extraction (default: the preset's)."),
        click.option("--frames", type=int, default=None,
                     help="PHOTOS is a video: take this many frames, spread evenly over the camera's motion "
                          "(default: one per 1.5 % of the frame width of motion, at most 300)."),
        click.option("--num-threads", type=int, default=-1, show_default=True, help="Threads (-1: all cores)."),
        click.option("--from-colmap", type=click.Path(), default=None,
                     help="Start from this existing COLMAP sparse model (text or binary) instead of running SfM."),
        click.option("--all-models", is_flag=True,
                     help="When SfM finds several disconnected models, also write each of the others as "
                          "a workspace OUT/other_models/N (default: keep the largest, report the others)."),
        click.option("--cameras", type=click.Path(), default=None,
                     help="Known calibrated cameras (Middlebury *_par.txt, Strecha *.camera folder, DTU "
                          "cameras.npz, COLMAP model): poses are held fixed, points are triangulated."),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


MIN_SOURCE_SCORE_HELP = ("Leave out source views whose view-selection score is below this fraction of the "
                         "view's best source's (default 0.05; 0 = pair.txt's best, as MVSNet); in "
                         "`cider reconstruct`, for depth and fusion alike.")


def depth_options(f):
    opts = [
        click.option("--depth-preset", type=click.Choice(["fast", "default", "high"]), default="default",
                     show_default=True, help="Depth preset (image size, depth planes, views)."),
        click.option("--method", type=click.Choice(["cider", "planesweep"]), default="cider", show_default=True,
                     help="The CIDER network, or the classical plane-sweep baseline."),
        click.option("--checkpoint", type=click.Path(), default=None,
                     help="Network weights (default: the workspace's adapted weights if `cider adapt` "
                          "wrote them, else the packaged checkpoint)."),
        click.option("--max-size", type=int, default=None,
                     help="Longest image side fed to the network (default: the preset's, 1600)."),
        click.option("--num-depths", type=int, default=None, help="Depth hypotheses D (default: the preset's, 192; fast 96, high 256)."),
        click.option("--num-views", type=int, default=None,
                     help="Views per depth map N, the reference included (default 5)."),
        click.option("--resolution", type=click.Choice(["quarter", "half", "full"]), default=None,
                     help="Depth maps at this fraction of the network input: 'quarter' is the network's own "
                          "(the paper's); 'half' and 'full' refine it photometrically (default: the "
                          "preset's, full; fast: quarter)."),
        click.option("--min-source-score", type=float, default=None, help=MIN_SOURCE_SCORE_HELP),
        click.option("--device", type=click.Choice(["auto", "cpu", "cuda", "mps"]), default="auto",
                     show_default=True, help="Where the network runs."),
        click.option("--no-adapted", is_flag=True,
                     help="Ignore the workspace's adapted weights (OUT/adapt/cider.pt from `cider adapt`)."),
        click.option("--max-memory", default=None,
                     help="Memory budget of the network, e.g. 8G (default: what the machine has free); "
                          "larger views run in overlapping tiles with the same result. In `cider reconstruct`, "
                          "of fusion too (tiles of space, the same PLY)."),
        click.option("--cluster", metavar="ray[=ADDRESS]", default=None,
                     help="Compute the views on a Ray cluster: 'ray' starts one on this machine, "
                          "'ray=HOST:PORT' joins a running one (the workspace on storage every node sees, "
                          "at the same path; needs cider-mvs[cluster]). See docs/CLUSTER.md."),
        click.option("--workers", type=int, default=None,
                     help="With --cluster: number of workers (default: one per GPU, else CPUs / threads)."),
        click.option("--threads-per-worker", type=int, default=None,
                     help="With --cluster: torch threads of each worker (default 1); the maps are the bytes "
                          "of a local run with as many threads."),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def fuse_options(f):
    opts = [
        click.option("--fuse-preset", type=click.Choice(["fast", "default", "paper", "normals", "high"]),
                     default="default", show_default=True,
                     help="Fusion preset: 'default' the paper's rules and the free-space check; 'paper' "
                          "the paper's rules alone; 'normals' adds COLMAP's normal check (10 deg: fewer "
                          "points, a higher F-score on every benchmark set); 'fast' checks 5 sources; "
                          "'high' is stricter."),
        click.option("--min-views", type=int, default=None,
                     help="Keep a pixel consistent in at least this many views, the reference itself "
                          "counted (default 3: the reference and two sources)."),
        click.option("--min-confidence", type=float, default=None,
                     help="Ignore pixels whose confidence is below this (default 0.8)."),
        click.option("--max-depth-diff", type=float, default=None,
                     help="Largest relative depth difference of a consistent view (default 0.01)."),
        click.option("--max-reproj-error", type=float, default=None,
                     help="Largest reprojection error in pixels of the depth map (default 1)."),
        click.option("--max-normal-error", type=float, default=None,
                     help="Largest angle in degrees between a consistent view's normal and the "
                          "reference's (default: none; 10 with --fuse-preset normals; 0 turns it off)."),
        click.option("--free-space-margin", type=float, default=None,
                     help="Drop a fused point lying in front of the confident surface of 2 views by more "
                          "than this relative depth (default 0.0075; 0 turns the free-space check off)."),
        click.option("--masks", type=click.Path(), default=None,
                     help="Folder of object masks, one image per photo (same name or stem; white = keep): "
                          "pixels outside are not fused (a depth pixel must lie wholly inside its mask)."),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def _run_sfm(photos, out, o, overwrite, verbose, progress=True):
    with signals_held():
        from cider_pipeline import sfm

    return sfm.main(
        photos, out, o["sfm_preset"], matcher=None if o["matcher"] == "auto" else o["matcher"],
        mapper=None if o["mapper"] == "auto" else o["mapper"], camera_model=o["camera_model"],
        single_camera=o["single_camera"],
        max_image_size=o["max_image_size"], num_threads=o["num_threads"], from_colmap=o["from_colmap"],
        cameras=o["cameras"], all_models=o["all_models"], second_pass=o.get("second_pass", True),
        frames=o.get("frames"), overwrite=overwrite, verbose=verbose, progress=progress)


def _run_depth(out, o, overwrite):
    with signals_held():
        from cider_pipeline import depth, depth_cluster

    cluster = depth_cluster.parse_cluster(o.get("cluster"), o.get("workers"), o.get("threads_per_worker"))
    return depth.main(out, o["depth_preset"], method=o["method"], checkpoint=o["checkpoint"],
                      max_size=o["max_size"], num_depths=o["num_depths"], num_views=o["num_views"],
                      min_source_score=o["min_source_score"], resolution=o["resolution"], device=o["device"],
                      overwrite=overwrite, use_adapted=not o.get("no_adapted"), max_memory=o.get("max_memory"),
                      cluster=cluster)


def _fuse_scaling(o) -> dict:
    """`cider reconstruct`'s fusion: in ``--tiles``, on the depth stage's ``--cluster``, within its
    ``--max-memory`` (which chooses the tiles when --tiles does not)."""
    kw = {"tiles": o.get("tiles")}
    if o.get("cluster") is not None:
        with signals_held():
            from cider_pipeline import depth_cluster
        kw["cluster"] = depth_cluster.parse_cluster(o["cluster"], o.get("workers"))
    if o.get("max_memory") is not None and o.get("tiles") is None:
        with signals_held():
            from cider_pipeline.device import parse_memory
        kw["max_memory"] = parse_memory(o["max_memory"])
    return kw


def _run_fuse(out, o, overwrite, output=None, tiles=None, cluster=None, max_memory=None):
    with signals_held():
        from cider_pipeline import fuse

    return fuse.main(out, o["fuse_preset"], min_confidence=o["min_confidence"], min_views=o["min_views"],
                     max_rel_depth_diff=o["max_depth_diff"], max_reproj_error=o["max_reproj_error"],
                     max_normal_error=o["max_normal_error"], free_space_margin=o["free_space_margin"],
                     min_source_score=o.get("min_source_score"),
                     output=output, overwrite=overwrite,
                     masks=o.get("masks"), tiles=tiles, cluster=cluster, max_memory=max_memory)


def _report_sfm(s):
    if s.get("skipped"):
        click.echo("sfm: up to date (skipped; --overwrite to redo)")
    click.echo(f"sfm: {s.get('registered', '?')} of {s.get('images', '?')} images registered, "
               f"{s.get('views', '?')} views with depth ranges")
    video = s.get("video")
    if video:
        click.echo(f"  {len(video['frames'])} frames of {video['frames_read']} taken from {video['video']} "
                   f"(in {s.get('image_dir')})")
    passes = s.get("passes") or []
    if len(passes) > 1:
        click.echo("  " + "; ".join(
            f"pass {p['pass']}: {p['registered']} of {p['images']} registered in {p['seconds']:.1f} s"
            + (" (kept)" if p["kept"] else "") for p in passes))
    for r in s.get("rejected", []) or []:
        click.echo(f"  rejected view: {r}")
    for m in s.get("other_models", []) or []:
        where = m.get("workspace")
        click.echo(f"  another model ({m.get('registered')} images, {m.get('points')} points) "
                   + (f"written to {where}" if where else "was not written (too few images or views)"
                      if "workspace" in m else "was not kept (--all-models writes it)"))


def _run_adapt(out, o, overwrite, preset="default", progress=True, **kw):
    with signals_held():
        from cider_pipeline import adapt

    return adapt.main(out, preset, checkpoint=o.get("checkpoint"), device=o.get("device", "auto"),
                      overwrite=overwrite, progress=progress, **kw)


def _report_adapt(s):
    if s.get("skipped"):
        click.echo("adapt: up to date (skipped; --overwrite to redo)")
    before, after = s["val_before"]["photometric"], s["val_after"]["photometric"]
    click.echo(f"adapt: {s['iterations']} iterations in {s['seconds']:.0f} s ({s['stopped']}); "
               f"validation photometric loss {before:.4f} -> {after:.4f} "
               f"on {s['val_views']} held-out views")
    kb, ka = s["val_before"].get("keypoint_rel_error"), s["val_after"].get("keypoint_rel_error")
    if kb is not None and ka is not None:
        click.echo(f"  keypoint relative depth error {100 * kb:.2f} % -> {100 * ka:.2f} %")
    for v in s.get("skipped_views") or []:
        click.echo(f"  skipped view {v['view']} ({v['name']}): {v['reason']}")
    if s["kept_original"]:
        click.echo("adapt: kept the starting weights (adaptation did not improve the validation views)")
    else:
        click.echo(f"adapt: adapted weights written to {s['output']} (`cider depth` uses them)")


def _report_depth(s):
    if s.get("weights") == "adapted":
        click.echo("depth: using the weights adapted to this workspace (OUT/adapt/cider.pt)")
    click.echo(f"depth: {s['computed']} views computed, {s['skipped']} up to date "
               f"({s['method']}, {s['device']}, D={s['num_depths']}, N={s['num_views']}, max size {s['max_size']}, "
               f"{s['resolution']} resolution)")
    if s.get("cluster"):
        k = s["cluster"]
        click.echo(f"depth: on the cluster, {k['workers']} workers; {k['worker_deaths']} workers died, "
                   f"{k['recomputed']} views computed again")
    if s.get("random_weights"):
        click.echo("depth: WARNING: RANDOM network weights were used; the depth maps are meaningless", err=True)


def _report_fuse(s):
    click.echo(f"fuse: {s.get('num_points', 0)} points written to {s.get('output')}"
               + (f" ({s['free_space_dropped']} in front of the surfaces of other views dropped)"
                  if s.get("free_space_dropped") else ""))
    hist = s.get("views_histogram") or {}
    if hist:
        click.echo("  points by number of consistent views: " +
                   ", ".join(f"{k}: {v}" for k, v in sorted(hist.items(), key=lambda kv: int(kv[0]))))
    t = s.get("tiles")
    if t and not s.get("skipped"):
        where = f" on the cluster ({s['cluster']['workers']} workers)" if s.get("cluster") else ""
        click.echo(f"  in {t['count']} tiles ({'x'.join(str(g) for g in t['grid'])}){where}, "
                   f"{t['resumed']} kept from an interrupted run; {t['undecided']} pixels settled across tiles")


@cli.command()
@click.argument("photos", type=click.Path())
@click.argument("out", type=click.Path())
@sfm_options
@click.option("--overwrite", is_flag=True, help="Redo SfM even when the workspace is up to date.")
@click.pass_context
@handle_errors
def sfm(ctx, photos, out, overwrite, **o):
    """Camera poses from the photos in PHOTOS (a folder, or a video file); writes the workspace OUT.

    Runs COLMAP (SIFT, matching, mapping), keeps the largest model (--all-models: the others
    too, in OUT/other_models/N), undistorts the images to PINHOLE, selects source views and
    depth ranges, and writes COLMAP and MVSNet formats. Unreadable, tiny, byte-identical and
    near-identical photos are skipped with a warning; rotated (EXIF), 16-bit, grayscale, palette
    and CMYK photos are read upright as 8-bit RGB. Photos whose size and EXIF camera agree share
    a camera with the EXIF focal length as prior. When photos stay unregistered, a second and
    then a third pass with stronger settings run (--no-second-pass: neither). A video's frames are chosen by camera
    motion and sharpness (--frames N), written to OUT/sfm/frames and matched sequentially.
    """
    with running(out):
        _report_sfm(_run_sfm(photos, out, o, overwrite, ctx.obj["verbose"]))


@cli.command()
@click.argument("out", type=click.Path())
@depth_options
@click.option("--overwrite", is_flag=True, help="Recompute views that are already done.")
@handle_errors
def depth(out, overwrite, **o):
    """Depth and confidence maps for every view of the workspace OUT.

    OUT is a workspace written by `cider sfm`, or an MVSNet-format folder (images/, cams/,
    pair.txt). Views already done with the same settings are skipped.
    """
    with running(out, create=False):
        _report_depth(_run_depth(out, o, overwrite))


@cli.command()
@click.argument("out", type=click.Path())
@fuse_options
@click.option("--min-source-score", type=float, default=None, help=MIN_SOURCE_SCORE_HELP)
@click.option("--output", type=click.Path(), default=None, help="PLY path (default OUT/fused.ply).")
@click.option("--tiles", metavar="N|AxB[xC]", default=None,
              help="Fuse in tiles of space, one after another: N tiles (or the few more a grid needs, the "
                   "longest cells cut first), or a grid of AxB (x, y) or AxBxC; "
                   "the same PLY bytes as one piece, memory of a tile's views and points. An interrupted run "
                   "resumes with the tiles not done. See docs/CLUSTER.md.")
@click.option("--cluster", metavar="ray[=ADDRESS]", default=None,
              help="Fuse the tiles as tasks of a Ray cluster: 'ray' starts one on this machine, 'ray=HOST:PORT' "
                   "joins a running one (the workspace on storage every node sees, at the same path; needs "
                   "cider-mvs[cluster]); --tiles defaults to 2 per worker. The same PLY bytes.")
@click.option("--workers", type=int, default=None,
              help="With --cluster: tiles fused at once (default: the cluster's CPUs).")
@click.option("--max-memory", default=None,
              help="Instead of --tiles: a memory budget of fusion (of each task with --cluster), e.g. 2G: as many "
                   "tiles as keep a tile's estimate within it (the views' tables and at most a point per pixel).")
@click.option("--overwrite", is_flag=True, help="Fuse again even when the PLY is up to date.")
@handle_errors
def fuse(out, output, overwrite, tiles, cluster, workers, max_memory, **o):
    """Fuse the depth maps of the workspace OUT into a coloured point cloud (PLY).

    A pixel is kept when its confidence is at least --min-confidence and it is geometrically
    consistent (relative depth difference and reprojection error below the limits) in at
    least --min-views views, the reference view itself counted. Then the free-space check
    drops the points that lie in front of the confident surface of two views by more than
    --free-space-margin (silhouette halos; --fuse-preset paper or a margin of 0: no check).
    """
    # the cluster's and the memory parser's modules import torch (~230 MB): only when asked for
    if cluster is not None or workers is not None:
        with signals_held():
            from cider_pipeline import depth_cluster
        cluster = depth_cluster.parse_cluster(cluster, workers)
    if max_memory is not None:
        with signals_held():
            from cider_pipeline.device import parse_memory
        max_memory = parse_memory(max_memory)
    with running(out, create=False):
        _report_fuse(_run_fuse(out, o, overwrite, output, tiles=tiles, cluster=cluster,
                               max_memory=max_memory))


MESH_PRESET_HELP = ("Mesh preset: the Poisson grid's cells about 2 median point spacings wide and at most 200k "
                    "triangles (fast), 1 spacing (default) or half a spacing (high).")


def _run_mesh(out, overwrite, preset="default", **kw):
    with signals_held():
        from cider_pipeline import mesh

    return mesh.main(out, preset, overwrite=overwrite, **kw)


def _report_mesh(s):
    state = "up to date (skipped; --overwrite to redo): " if s.get("skipped") else ""
    click.echo(f"mesh: {state}{s['num_vertices']} vertices, {s['num_triangles']} triangles "
               f"written to {s['output']}")


@cli.command()
@click.argument("out", type=click.Path())
@click.option("--mesh-preset", type=click.Choice(["fast", "default", "high"]), default="default",
              show_default=True, help=MESH_PRESET_HELP)
@click.option("--depth", type=int, default=None,
              help="Poisson octree depth (default: chosen from the cloud's size and point spacing, see --mesh-preset).")
@click.option("--trim", type=float, default=None,
              help="Share of vertices of lowest density removed (default 0.02; 0: none).")
@click.option("--max-triangles", type=int, default=None, help="Decimate to this many triangles (0: no decimation).")
@click.option("--format", "fmt", type=click.Choice(["ply", "obj", "glb"]), default="ply", show_default=True,
              help="Write OUT/mesh.FORMAT.")
@click.option("--overwrite", is_flag=True, help="Mesh again even when the mesh is up to date.")
@handle_errors
def mesh(out, mesh_preset, fmt, overwrite, **kw):
    """A coloured triangle mesh OUT/mesh.ply from the fused cloud OUT/fused.ply.

    Screened Poisson with the cloud's normals, trimmed to what the cloud supports: the
    lowest-density vertices, what lies outside the cloud's box and what is far from every
    point are removed, so holes stay open. Vertex colours from the nearest points.
    """
    with running(out, create=False):
        _report_mesh(_run_mesh(out, overwrite, mesh_preset, format=fmt, **kw))


ADAPT_HELP = {
    "preset": "Adapt preset: default (300 iterations, 256x192 crops, N=4, D=64, at most 10 min) "
              "or fast (100 iterations, 192x160, N=3, D=48, at most 4 min).",
}


@cli.command()
@click.argument("out", type=click.Path())
@click.option("--preset", type=click.Choice(["fast", "default"]), default="default", show_default=True,
              help=ADAPT_HELP["preset"])
@click.option("--checkpoint", type=click.Path(), default=None,
              help="Starting weights (default: the packaged checkpoint).")
@click.option("--iterations", type=int, default=None, help="Training iterations (default: the preset's).")
@click.option("--max-minutes", type=float, default=None, help="Stop after this many minutes.")
@click.option("--lr", type=float, default=None, help="Adam learning rate (default 1e-4).")
@click.option("--num-depths", type=int, default=None, help="Depth hypotheses D while adapting.")
@click.option("--crop", type=(int, int), default=None, help="Training crop WIDTH HEIGHT (multiples of 4).")
@click.option("--sparse-weight", type=float, default=None,
              help="Weight of the SfM keypoint depth term (default 1; 0 = photometric only).")
@click.option("--smoothness-weight", type=float, default=None, help="Weight of the smoothness term (default 0.01).")
@click.option("--calibration-weight", type=float, default=None,
              help="Weight of the term that keeps the confidence at the starting network's (default 1).")
@click.option("--ema", type=float, default=None,
              help="Validate and write an exponential moving average of the weights with this decay "
                   "(e.g. 0.98; default 0 = the weights of the last step).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda", "mps"]), default="auto", show_default=True)
@click.option("--overwrite", is_flag=True, help="Adapt again even when the workspace's result is up to date.")
@handle_errors
def adapt(out, preset, checkpoint, device, overwrite, **kw):
    """Fine-tune the network on the photos of the workspace OUT (no ground truth needed).

    Self-supervised: photometric consistency of each view with its sources warped through the
    predicted depth, edge-aware smoothness, and the depth of the SfM keypoints. A share of the
    views is held out; the adapted weights are written to OUT/adapt/cider.pt only when they
    beat the starting weights there, and `cider depth` then uses them (--no-adapted to not).
    """
    with running(out, create=False):
        _report_adapt(_run_adapt(out, {"checkpoint": checkpoint, "device": device}, overwrite, preset, **kw))


@cli.command()
@click.argument("photos", type=click.Path())
@click.argument("out", type=click.Path())
@sfm_options
@depth_options
@fuse_options
@click.option("--adapt", "do_adapt", is_flag=True,
              help="Run `cider adapt` (self-supervised fine-tuning on these photos) before depth.")
@click.option("--adapt-preset", type=click.Choice(["fast", "default"]), default="default", show_default=True,
              help="Preset of --adapt.")
@click.option("--tiles", metavar="N|AxB[xC]", default=None,
              help="Fuse in tiles of space (as `cider fuse --tiles`): the same PLY bytes, memory of a tile's views "
                   "and points. With --cluster the tiles run on the cluster too (default: 2 per worker); with "
                   "--max-memory and no --tiles, as many tiles as keep fusion within the budget.")
@click.option("--mesh", "do_mesh", is_flag=True, help="Run `cider mesh` (a triangle mesh) after fuse.")
@click.option("--mesh-preset", type=click.Choice(["fast", "default", "high"]), default="default",
              show_default=True, help="Preset of --mesh.")
@click.option("--overwrite", is_flag=True, help="Redo every stage.")
@click.pass_context
@handle_errors
def reconstruct(ctx, photos, out, overwrite, **o):
    """Everything: sfm, (adapt,) depth and fuse (and --mesh) from PHOTOS (a folder, or a video
    file) into the workspace OUT.

    Stages already done are skipped, so an interrupted run resumes where it stopped.
    """
    with running(out):
        _reconstruct(ctx, photos, out, overwrite, o)


def _reconstruct(ctx, photos, out, overwrite, o):
    times = {}
    t = time.time()
    s = _run_sfm(photos, out, o, overwrite, ctx.obj["verbose"])
    times["sfm"] = time.time() - t
    _report_sfm(s)
    if o.get("do_adapt"):
        t = time.time()
        _report_adapt(_run_adapt(out, o, overwrite, o["adapt_preset"]))
        times["adapt"] = time.time() - t
    t = time.time()
    d = _run_depth(out, o, overwrite)
    times["depth"] = time.time() - t
    _report_depth(d)
    t = time.time()
    f = _run_fuse(out, o, overwrite, **_fuse_scaling(o))
    times["fuse"] = time.time() - t
    _report_fuse(f)
    if o.get("do_mesh"):
        t = time.time()
        _report_mesh(_run_mesh(out, overwrite, o["mesh_preset"]))
        times["mesh"] = time.time() - t
    t = time.time()
    _report_report(_run_report(out, progress=False))
    times["report"] = time.time() - t
    click.echo("summary: "
               f"{s.get('images', '?')} images found, {s.get('registered', '?')} registered, "
               f"{d['computed'] + d['skipped']} views with depth, {f.get('num_points', 0)} points fused; "
               + ", ".join(f"{k} {v:.1f} s" for k, v in times.items()))


def _run_report(out, output=None, progress=True):
    with signals_held():
        from cider_pipeline import report

    return report.main(out, output=output, progress=progress)


def _report_report(s):
    click.echo(f"report: {s['output']} ({s['bytes'] / 1e6:.1f} MB, {s['views']} views, {s['warnings']} warnings)")


@cli.command("report")
@click.argument("out", type=click.Path())
@click.option("--output", type=click.Path(), default=None, help="HTML path (default OUT/report.html).")
@handle_errors
def report_cmd(out, output):
    """Write OUT/report.html: one self-contained page of what the run did (opens offline).

    Inputs (photos used and skipped, and why), SfM (registered images, reprojection error,
    tracks, a top view), every view's photo, depth and confidence, fusion (points, renders of
    the cloud), each stage's time and settings, and the warnings. `cider reconstruct` writes it
    at the end.
    """
    _report_report(_run_report(out, output))


@cli.command()
@click.argument("out", type=click.Path())
@handle_errors
def check(out):
    """Verify the workspace OUT: every file a stage recorded is there, whole and unchanged.

    Changes nothing. Lists each damaged file (missing, truncated, changed) by stage and exits
    with 1 when there is one; rerunning that stage's command makes exactly those files again.
    """
    from cider_pipeline.stage import damaged_outputs

    r = damaged_outputs(out)
    for stage, s in sorted(r["stages"].items()):
        state = f"{len(s['damaged'])} damaged" if s["damaged"] else "intact"
        click.echo(f"{stage}: {s['files']} files recorded, {state}")
        for d in s["damaged"]:
            click.echo(f"  damaged: {d}  (rerun 'cider {stage} ...' to make it again)")
    for u in r["unreadable"]:
        click.echo(f"unreadable record: {u}  (rerun its stage)")
    if r["damaged"]:
        _fail(f"{r['damaged']} damaged file(s) in {out}")
    click.echo(f"check: {out} is intact")


@cli.command()
@click.argument("run_dir", type=click.Path())
@click.option("--preset", type=click.Choice(["paper", "cpu", "v2", "tiny"]), default="paper", show_default=True,
              help="paper: the paper's recipe (N=3, D=192, 640x512, RMSprop 1e-3 x0.9/10k); "
                   "cpu: the same recipe at CPU scale (D=48, 160x128 crops, batch 2); "
                   "v2: cpu's scale with the confidence loss, depth loss on visible pixels only, "
                   "Adam 1e-4, tabletop and room scenes and a growing scene cache (docs/TRAINING.md).")
@click.option("--data", default="synthetic", show_default=True,
              help="'synthetic' (generated scenes cached in RUN_DIR/data) or an MVSNet/BlendedMVS folder.")
@click.option("--iterations", type=int, default=None, help="Total iterations (default: the preset's).")
@click.option("--num-depths", type=int, default=None, help="Depth hypotheses D during training.")
@click.option("--crop", type=(int, int), default=None, help="Training crop WIDTH HEIGHT (multiples of 32).")
@click.option("--batch-size", type=int, default=None)
@click.option("--optimizer", type=click.Choice(["rmsprop", "adam"]), default=None,
              help="Default: the preset's (the paper's RMSprop).")
@click.option("--lr", type=float, default=None, help="Learning rate (default 1e-3).")
@click.option("--num-scenes", type=int, default=None, help="Synthetic scenes to generate and train on.")
@click.option("--variant", type=click.Choice(["base", "agc", "agc-idr", "cider"]), default="cider",
              show_default=True, help="Network variant (the paper's ablation models).")
@click.option("--seed", type=int, default=0, show_default=True, help="The same seed gives the same run.")
@click.option("--resume", is_flag=True, help="Continue the run in RUN_DIR from its last checkpoint.")
@click.option("--init", "init_checkpoint", type=click.Path(), default=None,
              help="Start from these weights (fine-tuning).")
@click.option("--max-minutes", type=float, default=None, help="Stop (and save) after this many minutes.")
@click.option("--self-supervised", "self_supervised", multiple=True, type=click.Path(),
              help="A workspace of real photos (from `cider sfm`) whose views add self-supervised batches "
                   "(the losses of `cider adapt`); repeatable.")
@click.option("--self-every", type=int, default=4, show_default=True,
              help="Add a self-supervised batch every this many iterations.")
@click.option("--self-weight", type=float, default=0.1, show_default=True,
              help="Weight of the self-supervised loss against the supervised one.")
@click.option("--self-sparse-weight", type=float, default=1.0, show_default=True,
              help="Weight of the SfM keypoint term inside the self-supervised loss (0: photometric only).")
@click.option("--real-val", "real_val", multiple=True, type=click.Path(),
              help="A workspace of real photos (from `cider sfm`) held out from training: best.pt is the "
                   "checkpoint whose depth agrees best (share within 1 %) with its SfM keypoints, instead of "
                   "the best on the synthetic validation; repeatable.")
@click.option("--val-every", type=int, default=None,
              help="Validate (and choose best.pt) every this many iterations (default: the preset's).")
@click.option("--pseudo-labels", "pseudo_labels", multiple=True, type=click.Path(),
              help="A workspace of real photos whose depth stage has run: its own depth where its views "
                   "agree becomes labels (RUN_DIR/data/pseudo/), whose batches add a supervised loss "
                   "(self-training); repeatable. Not also a --real-val.")
@click.option("--pseudo-every", type=int, default=2, show_default=True,
              help="Add a pseudo-labelled batch every this many iterations.")
@click.option("--pseudo-weight", type=float, default=1.0, show_default=True,
              help="Weight of the pseudo-labelled batches' loss against the synthetic one.")
@click.option("--ema", type=float, default=0.0, show_default=True,
              help="Validate and write an exponential moving average of the weights with this decay "
                   "(e.g. 0.999; 0 = off: the last step's weights).")
@click.option("--conf-weight", type=float, default=None,
              help="Weight of the confidence loss (default: the preset's; 0 in paper and cpu).")
@click.option("--grow-scenes", type=int, default=None,
              help="With --data synthetic: keep generating scenes in the background up to this many, "
                   "read afresh every epoch (default: the preset's; off in paper and cpu).")
@click.option("--scene-family", type=click.Choice(["room", "tabletop", "mixed"]), default=None,
              help="Synthetic scenes: objects in a room, objects on a table before plain backgrounds, "
                   "or both (default: the preset's).")
@click.option("--textures", "texture_dir", type=click.Path(), default=None,
              help="A folder of photos whose crops texture synthetic scenes.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda", "mps"]), default="auto", show_default=True)
@click.option("--export", "export_path", type=click.Path(), default=None,
              help="Do not train: write the weights of RUN_DIR/last.pt (the latest iteration; their moving "
                   "average if the run has --ema) to this checkpoint.")
@handle_errors
def train(run_dir, preset, export_path, **o):
    """Train the network into RUN_DIR (checkpoints last.pt and best.pt, log.jsonl)."""
    with signals_held():
        from cider_pipeline.train import loop

    if export_path:
        e = loop.export_last(run_dir, export_path)
        click.echo(f"train: iteration {e['iteration']} of {run_dir} written to {export_path}")
        return
    o["self_supervised"] = list(o["self_supervised"]) or None
    o["real_val"] = list(o["real_val"]) or None
    o["pseudo_labels"] = list(o["pseudo_labels"]) or None
    s = loop.main(run_dir, preset, **o)
    what = "real-photo keypoints" if o["real_val"] else "synthetic validation"
    click.echo(f"train: {s['iterations']} iterations in {s['seconds']:.0f} s; best share within 1 % "
               f"({what}): {s['best_val_within_1']:.3f}; weights in {run_dir}/best.pt")


@cli.group("eval")
def eval_group():
    """Measure poses, depth maps and clouds against ground-truth cameras.

    GT cameras (--gt): a Middlebury *_par.txt, a folder of Strecha *.camera files, a DTU
    cameras.npz, or a COLMAP sparse model. No set has GT depth, so depth and clouds are scored
    against points triangulated from SIFT matches with the GT cameras held fixed.
    """


def _fmt(x, pct=False, digits=1):
    if x is None:
        return "-"
    return f"{100 * x:.{digits}f} %" if pct else f"{x:.4g}"


@eval_group.command("poses")
@click.argument("sparse", type=click.Path())
@click.option("--gt", "gt", required=True, type=click.Path(), help="GT cameras (file or folder).")
@click.option("--images", "image_dir", type=click.Path(), default=None, help="GT images (for DTU names and sizes).")
@click.option("--json", "output", type=click.Path(), default=None, help="Also write the report as JSON here.")
@handle_errors
def eval_poses_cmd(sparse, gt, image_dir, output):
    """Camera poses of a workspace (or COLMAP sparse model) SPARSE against GT, after a robust Sim3."""
    with signals_held():
        from cider_pipeline import evaluate

    r = evaluate.main_poses(sparse, gt, image_dir=image_dir, output=output)
    rot, cen, rel = r["rotation_error_deg"], r["center_error"], r["center_error_rel"]
    click.echo(f"poses: {r['registered']} of {r['total']} GT cameras registered")
    rr = r["relative_rotation_error_deg"]
    click.echo(f"  rotation error (deg): median {_fmt(rot['median'])}, max {_fmt(rot['max'])}; "
               f"relative rotation of camera pairs: median {_fmt(rr['median'])}, max {_fmt(rr['max'])}")
    click.echo(f"  centre error: median {_fmt(cen['median'])}, max {_fmt(cen['max'])} (GT units); "
               f"relative to scene size {_fmt(r['scene_size'])}: median {_fmt(rel['median'], True)}, "
               f"max {_fmt(rel['max'], True)}")
    for name, c in sorted(r["per_camera"].items()):
        click.echo(f"    {name}: {c['rotation_error_deg']:.3f} deg, {c['center_error']:.4g}"
                   + ("" if c["inlier"] else "  (outlier of the alignment)"))
    if r["missing"]:
        click.echo(f"  not registered: {', '.join(r['missing'])}")


@eval_group.command("depth")
@click.argument("out", type=click.Path())
@click.option("--gt", "gt", required=True, type=click.Path(), help="GT cameras (file or folder).")
@click.option("--images", "image_dir", type=click.Path(), default=None,
              help="The GT cameras' photos (default: found beside the camera file).")
@click.option("--min-confidence", type=float, default=None,
              help="Count depths below this confidence as missing (default: use every depth).")
@click.option("--json", "output", type=click.Path(), default=None, help="Also write the report as JSON here.")
@handle_errors
def eval_depth_cmd(out, gt, image_dir, min_confidence, output):
    """Depth maps of the workspace OUT against a sparse GT-camera reference.

    A workspace from SfM is brought to GT scale through the Sim3 of its cameras. The reference
    is cached in OUT/records/eval_reference.npz.
    """
    with signals_held():
        from cider_pipeline import evaluate

    r = evaluate.main_depth(out, gt, image_dir=image_dir, min_confidence=min_confidence, output=output)
    o = r["overall"]
    click.echo(f"depth: {r['views']} views, {o['count']} reference observations"
               + (" (aligned to GT by Sim3)" if r["aligned"] else ""))
    click.echo(f"  median relative error {_fmt(o['median_rel_error'], True)} (signed "
               f"{_fmt(o['median_signed_rel_error'], True, 3)}); within 0.5 % "
               f"{_fmt(o['within_0.5pct'], True)}, 1 % {_fmt(o['within_1pct'], True)}, "
               f"2 % {_fmt(o['within_2pct'], True)}; no depth {_fmt(o['no_depth'], True)}")
    for name, v in sorted(r["per_view"].items()):
        click.echo(f"    {name}: within 1 % {_fmt(v['within_1pct'], True)}, median "
                   f"{_fmt(v['median_rel_error'], True)}, no depth {_fmt(v['no_depth'], True)} ({v['count']})")


@eval_group.command("cloud")
@click.argument("ply", type=click.Path())
@click.option("--gt", "gt", required=True, type=click.Path(), help="GT cameras (file or folder).")
@click.option("--workspace", type=click.Path(), default=None, help="The cloud's workspace (default: the PLY's folder).")
@click.option("--images", "image_dir", type=click.Path(), default=None, help="The GT cameras' photos.")
@click.option("--masks", "mask_dir", type=click.Path(), default=None,
              help="DTU object masks (NNN.png) for the visual-hull precision (strict and within 2 px of the masks).")
@click.option("--threshold", type=float, default=None,
              help="Distance threshold of the F-score in GT units (default 0.5 % of the scene size).")
@click.option("--json", "output", type=click.Path(), default=None, help="Also write the report as JSON here.")
@handle_errors
def eval_cloud_cmd(ply, gt, workspace, image_dir, mask_dir, threshold, output):
    """A fused cloud PLY: accuracy, completeness, F-score against the sparse GT reference."""
    with signals_held():
        from cider_pipeline import evaluate

    r = evaluate.main_cloud(ply, gt, workspace=workspace, image_dir=image_dir, mask_dir=mask_dir,
                            threshold=threshold, output=output)
    click.echo(f"cloud: {r['points']} points against {r['reference_points']} reference points, "
               f"threshold {_fmt(r['threshold'])}")
    click.echo(f"  precision {_fmt(r['precision'], True)}, recall {_fmt(r['recall'], True)}, "
               f"F-score {_fmt(r['fscore'], True)}")
    click.echo(f"  mean accuracy {_fmt(r['mean_accuracy'])}, mean completeness {_fmt(r['mean_completeness'])}")
    if r.get("hull_precision") is not None:
        click.echo(f"  visual-hull precision {_fmt(r['hull_precision'], True)} "
                   f"(majority of views: {_fmt(r.get('hull_precision_majority'), True)}; "
                   f"within {r.get('hull_tolerance_px')} px of the masks: {_fmt(r.get('hull_precision_tol'), True)})")
    if r.get("silhouette_consistency") is not None:
        click.echo(f"  silhouette consistency {_fmt(r['silhouette_consistency'], True)} of the "
                   f"{_fmt(r['silhouette_points'], True)} of points on the object of their nearest view "
                   f"(inside the masks of >= 90 % of their views)")


def main():
    entry.main()


if __name__ == "__main__":
    main()
