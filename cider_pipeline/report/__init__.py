"""`cider report`: one self-contained page ``OUT/report.html`` that shows what a run did.

:func:`main` is a short chain: read what the workspace says (:mod:`.collect`), draw its
pictures (:mod:`.render`: thumbnails, the cloud and the mesh from two or three of the views'
cameras, the cameras and sparse points from above) and write the page (:mod:`.html`).  The report is
cheap, so it is written anew on every run (atomically, under the workspace lock) and recorded
in ``OUT/records/report.json`` (its time, peak memory and fingerprint); a workspace after any
stage (sfm only, say) gets a report whose later sections say the stage has not run.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

from tqdm import tqdm

from ..io.images import read_image
from ..stage import Stage, measured, running
from ..utils import CiderError, atomic_write_text
from . import html
from .collect import Facts, StageFacts, ViewFacts, collect
from .render import render_camera, render_mesh, render_points, thumbnail, top_view

logger = logging.getLogger("cider")

REPORT = "report.html"
THUMBNAIL = 240  # longest side of the per-view thumbnails, pixels
RENDER = 480  # longest side of the cloud renders and the top view
NUM_RENDERS = 3


def main(workspace_dir, *, output=None, progress: bool = True) -> dict:
    """Write the report of the workspace ``workspace_dir`` to ``output`` (default
    ``OUT/report.html``).  Returns ``output``, ``bytes``, ``views``, ``sections`` (the stages
    the report found records of), ``warnings`` (how many) and ``seconds``.  CiderError (one line) for a folder that is
    not a workspace."""
    t0 = time.perf_counter()
    root = Path(workspace_dir)
    if not root.is_dir():
        raise CiderError(f"{root}: workspace folder does not exist")
    output = root / REPORT if output is None else Path(output)
    with running(root, create=False):
        facts = collect(root)
        pictures = draw(facts, progress)
        facts.stages = [s for s in facts.stages if s.name != "report"] + [this_run(root)]
        text = html.page(facts, pictures)
        atomic_write_text(output, text)
        stage = Stage(root, "report")
        stage.write_record(output=str(output.resolve()), outputs=stage.fingerprints([output]))
    size = output.stat().st_size
    logger.debug("report: %s (%.1f MB, %d views)", output, size / 1e6, len(facts.views))
    return {"output": str(output), "bytes": size, "views": len(facts.views),
            "sections": [s.name for s in facts.stages], "warnings": len(facts.warnings),
            "seconds": round(time.perf_counter() - t0, 3)}


def this_run(root: Path) -> StageFacts:
    """The report's own row of the stage table: this run so far (its record is written after
    the page)."""
    run = measured(root) or {}
    return StageFacts("report", run.get("time_s"), {}, peak_mib=run.get("peak_rss_mib"),
                      start_mib=run.get("start_rss_mib"))


def draw(facts: Facts, progress: bool = True) -> dict:
    """The pictures of the page as data URIs (see :func:`cider_pipeline.report.html.page`)."""
    pictures = {"views": {}, "renders": [], "mesh": [], "top": None}
    for v in tqdm(facts.views, desc="report", unit="view", disable=not progress):
        pictures["views"][v.index] = view_thumbnails(v)
    if facts.views:
        pictures["top"] = html.data_uri(top_view([v.camera for v in facts.views], facts.sparse_points,
                                                 facts.sparse_colors, size=RENDER))
    for v in render_views(facts.views):
        caption = f"seen from view {v.index} ({v.name})"
        camera = render_camera(v.camera, RENDER)
        if facts.cloud is not None and len(facts.cloud[0]):
            image = render_points(camera, *facts.cloud, radius=splat_radius(v))
            pictures["renders"].append((caption, html.data_uri(image)))
        if facts.mesh is not None and len(facts.mesh[0]):
            if facts.mesh_faces is not None:  # its triangles
                image = render_mesh(camera, facts.mesh[0], facts.mesh_faces, facts.mesh[1])
            else:  # a mesh file whose faces cannot be read: its vertices
                image = render_points(camera, *facts.mesh, radius=splat_radius(v))
            pictures["mesh"].append((caption, html.data_uri(image)))
    return pictures


def splat_radius(v: ViewFacts) -> int:
    """Splats about as wide as a depth pixel seen at the render's size (the fused points are
    about one per depth pixel), so that a surface is drawn without holes: 1 to 4 pixels."""
    if v.depth_size is None:
        return 1
    return int(min(4, max(1, round(RENDER / max(v.depth_size) / 2))))


def render_views(views: list[ViewFacts], count: int = NUM_RENDERS) -> list[ViewFacts]:
    """Up to ``count`` views spread over the list (first, middle, last)."""
    if len(views) <= count:
        return list(views)
    picks = sorted({round(k * (len(views) - 1) / (count - 1)) for k in range(count)})
    return [views[k] for k in picks]


def view_thumbnails(v: ViewFacts) -> dict:
    """``photo``, ``depth``, ``conf``: data URIs of the view's thumbnails (absent if not there)."""
    out = {}
    for key, path in (("photo", v.image_path), ("depth", v.depth_png), ("conf", v.conf_png)):
        if path is None:
            continue
        try:
            image = read_photo(v) if key == "photo" else read_image(path)
            out[key] = html.data_uri(thumbnail(image, THUMBNAIL))
        except CiderError as e:
            logger.warning("report: %s", e)
    return out


def read_photo(v: ViewFacts):
    """The view's image, a JPEG decoded at the smallest scale that still gives a thumbnail."""
    try:
        return read_image(v.image_path, reduction(v.image_path, max(v.camera.width, v.camera.height)))
    except ValueError:  # a .jpg that is not a JPEG: decoded whole
        return read_image(v.image_path)


def reduction(path: Path, long_side: int) -> int:
    """The largest JPEG decoding reduction (1, 2, 4, 8) that keeps the photo at least a thumbnail."""
    if path.suffix.lower() not in (".jpg", ".jpeg"):
        return 1
    for r in (8, 4, 2):
        if long_side / r >= THUMBNAIL:
            return r
    return 1
