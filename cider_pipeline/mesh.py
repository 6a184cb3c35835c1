"""The mesh stage: a coloured triangle surface ``OUT/mesh.ply`` from the fused cloud.

The surface is open3d's screened Poisson reconstruction of ``fused.ply`` with the cloud's own
normals (``cider fuse`` writes them facing the cameras, i.e. out of the object).  Its octree
depth is chosen from the cloud (:func:`auto_depth`): the finest cells about ``cell`` median
point spacings wide, so the grid is as fine as the points whatever the scene's size and unit
(``depth`` set to a number overrides it).  Poisson closes every surface it makes, so three cuts
keep only what the cloud supports:

1. the share ``trim`` of vertices with the lowest Poisson density (where fewest points were)
   is removed: it cleans the sheets Poisson extends from the cloud's edges and the blobs
   around stray points, and on an evenly sampled surface it opens a few small holes where
   the sampling happens to be thinnest (``trim`` 0 turns it off);
2. the surface is cropped to the cloud's bounding box, enlarged by ``margin`` of its size on
   every side, so no "airbag" closes over the open side of a scene;
3. triangles with a vertex farther than ``max_gap`` times the cloud's median point spacing
   from every cloud point are removed, so holes in the cloud stay holes in the mesh.

Optionally the mesh is decimated to ``max_triangles`` (quadric decimation).  Each vertex takes
the colour of its nearest cloud point.  Poisson runs single-threaded: open3d's multi-threaded
solve gives slightly different vertices from run to run, the single-threaded one the same
bytes for the same cloud and settings.

The result is written atomically as PLY (binary, colours and normals) or OBJ (open3d's
writers) or GLB (:mod:`cider_pipeline.io.gltf`), and recorded in ``OUT/records/mesh.json`` with the cloud's fingerprint
and the settings, so a rerun with the same cloud and settings keeps it.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import open3d as o3d
from tqdm import tqdm

from . import workspace as ws
from .io.gltf import write_glb
from .io.ply import read_ply
from .stage import Stage, require_intact, resolve_preset, running
from .utils import CiderError, atomic_path, file_fingerprint

logger = logging.getLogger("cider")

# depth: Poisson octree depth (a grid of 2^depth cells over the cloud's extent), or "auto":
# cells about `cell` median point spacings wide (auto_depth); trim: the share of vertices of
# lowest density removed; margin: the crop box's enlargement (share of the cloud's size per
# side); max_gap: the largest distance of a kept vertex from the cloud, in median point
# spacings; max_triangles: decimation budget (None: no decimation).  The figures that chose
# them: docs/MESH.md
confs = {
    "fast": {"depth": "auto", "cell": 2.0, "trim": 0.02, "margin": 0.02, "max_gap": 1.5, "max_triangles": 200_000},
    "default": {"depth": "auto", "cell": 1.0, "trim": 0.02, "margin": 0.02, "max_gap": 1.5, "max_triangles": None},
    "high": {"depth": "auto", "cell": 0.5, "trim": 0.02, "margin": 0.02, "max_gap": 1.5, "max_triangles": None},
}

#: the depths "auto" chooses from
AUTO_DEPTHS = (6, 12)

#: open3d's Poisson grid spans the cloud's bounding cube enlarged by this factor (its ``scale``)
POISSON_SCALE = 1.1

FORMATS = ("ply", "obj", "glb")

#: fewer cloud points (with normals) than this are no surface to reconstruct
MIN_POINTS = 100

#: the median point spacing is measured on at most this many points of the cloud (evenly strided)
SPACING_SAMPLE = 20_000


def main(workspace_dir, conf: str = "default", *, depth: int | None = None, trim: float | None = None,
         max_triangles: int | None = None, max_gap: float | None = None, format: str = "ply",
         overwrite: bool = False, progress: bool = True) -> dict:
    """Mesh ``OUT/fused.ply`` into ``OUT/mesh.FORMAT`` (module docstring).

    ``max_triangles`` of 0 turns the preset's decimation off.  Returns a summary: ``output``,
    ``num_vertices``, ``num_triangles``, ``num_points`` (of the cloud), ``time_s``,
    ``settings`` and ``skipped`` (True when an up-to-date mesh was kept).
    """
    root = Path(workspace_dir)
    settings = resolve_settings(conf, {"depth": depth, "trim": trim, "max_triangles": max_triangles,
                                       "max_gap": max_gap}, format)
    cloud_path = root / ws.FUSED
    output = root / f"mesh.{settings['format']}"
    with running(root, create=False):
        if not cloud_path.is_file():
            raise CiderError(f"no fused cloud {cloud_path}; run 'cider fuse' first")
        require_intact(root, "fuse", [cloud_path])
        stage = Stage(root, "mesh", settings, {"fused": file_fingerprint(cloud_path)}, overwrite=overwrite)
        record = stage.up_to_date(outputs=[output], check=lambda r: r.get("output") == output.name
                                  and not stage.damaged(r.get("outputs")))
        if record is not None:
            return {**_summary(root, record), "skipped": True}

        points, colors, normals = read_cloud(cloud_path)
        depth = (auto_depth(points, settings["cell"]) if settings["depth"] == "auto" else settings["depth"])
        with tqdm(total=4, desc="mesh", unit="step", disable=not progress) as steps:
            mesh, density = poisson(points, normals, depth)
            steps.update()
            mesh = trim_to_cloud(mesh, density, points, settings)
            steps.update()
            mesh = decimate(mesh, settings["max_triangles"])
            steps.update()
            color_from_cloud(mesh, points, colors)
            write_mesh(output, mesh)
            steps.update()
        stage.write_record(settings=settings, inputs=stage.inputs, output=output.name,
                           outputs=stage.fingerprints([output]),
                           num_points=int(len(points)), poisson_depth=depth, num_vertices=len(mesh.vertices),
                           num_triangles=len(mesh.triangles))
        return {**_summary(root, stage.record), "skipped": False}


def resolve_settings(conf: str, overrides: dict, fmt: str) -> dict:
    """The preset ``conf`` with the overrides that are not None, checked; ``format`` added."""
    settings = resolve_preset("mesh", confs, conf, overrides)
    if fmt not in FORMATS:
        raise CiderError(f"unknown mesh format {fmt!r} (choose from {', '.join(FORMATS)})")
    if settings["depth"] != "auto" and not (isinstance(settings["depth"], (int, np.integer))
                                            and 1 <= int(settings["depth"]) <= 14):
        raise CiderError(f"mesh: --depth must be in 1..14, not {settings['depth']}")
    if not 0 <= settings["trim"] < 1:
        raise CiderError(f"mesh: --trim must be in [0, 1), not {settings['trim']}")
    if settings["max_gap"] <= 0:
        raise CiderError(f"mesh: the largest gap must be positive, not {settings['max_gap']}")
    if settings["max_triangles"] is not None and settings["max_triangles"] < 0:
        raise CiderError(f"mesh: --max-triangles must be positive (0: no decimation), not {settings['max_triangles']}")
    if settings["cell"] <= 0:
        raise CiderError(f"mesh: the cell size must be positive, not {settings['cell']}")
    depth = settings["depth"] if settings["depth"] == "auto" else int(settings["depth"])
    return {**settings, "depth": depth, "format": fmt}


def read_cloud(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The points, colours and unit normals of the cloud at ``path`` (those without a normal
    left out).  Raises CiderError for an unreadable cloud, one without normals or a tiny one."""
    points, colors, normals = read_ply(path)
    if len(points) < MIN_POINTS:
        raise CiderError(f"{path}: {len(points)} points, too few to mesh (at least {MIN_POINTS})")
    length = np.linalg.norm(normals, axis=1)
    ok = np.isfinite(length) & (length > 1e-6) & np.isfinite(points).all(axis=1)
    if not ok.any():
        raise CiderError(f"{path}: the cloud has no normals (the mesh needs the normals 'cider fuse' writes)")
    if ok.sum() < MIN_POINTS:
        raise CiderError(f"{path}: {int(ok.sum())} points with normals, too few to mesh (at least {MIN_POINTS})")
    if not ok.all():
        logger.warning("%s: %d points without a normal left out of the mesh", path, int((~ok).sum()))
    return points[ok], colors[ok], normals[ok] / length[ok, None]


def auto_depth(points: np.ndarray, cell: float) -> int:
    """The octree depth whose finest cells are nearest (in log scale) to ``cell`` median point
    spacings (:func:`median_spacing`) wide, within :data:`AUTO_DEPTHS`."""
    extent = POISSON_SCALE * float((points.max(axis=0) - points.min(axis=0)).max())
    depth = round(np.log2(max(extent / (cell * median_spacing(points)), 1.0)))
    return int(np.clip(depth, *AUTO_DEPTHS))


def poisson(points: np.ndarray, normals: np.ndarray, depth: int):
    """Screened Poisson surface of the oriented points (single-threaded: the same result every
    run): ``(open3d TriangleMesh, density per vertex)``."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    cloud.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=depth, n_threads=1)
    return mesh, np.asarray(density)


def trim_to_cloud(mesh, density: np.ndarray, points: np.ndarray, settings: dict):
    """The part of the Poisson surface the cloud supports: the vertices of lowest density, those
    outside the enlarged bounding box and those far from the cloud removed, with their triangles."""
    vertices = np.asarray(mesh.vertices)
    lo, hi = points.min(axis=0), points.max(axis=0)
    pad = settings["margin"] * (hi - lo).max()
    outside = (vertices < lo - pad).any(axis=1) | (vertices > hi + pad).any(axis=1)
    far = nearest(points, vertices)[1] > settings["max_gap"] * median_spacing(points)
    mesh.remove_vertices_by_mask(low_density(density, settings["trim"]) | outside | far)
    mesh.remove_unreferenced_vertices()
    if len(mesh.triangles) == 0:
        raise CiderError("mesh: no surface left after trimming (is the cloud a surface, with normals out of it?)")
    return mesh


def low_density(density: np.ndarray, trim: float) -> np.ndarray:
    """Vertex mask: the share ``trim`` of the vertices with the lowest Poisson density."""
    if trim <= 0:
        return np.zeros(len(density), bool)
    return density < np.quantile(density, trim)


def median_spacing(points: np.ndarray) -> float:
    """The median distance of a cloud point to its nearest other point (on an even sample)."""
    sample = points[:: max(1, len(points) // SPACING_SAMPLE)]
    _, dist = nearest(points, sample, k=2)
    spacing = float(np.median(dist[:, 1]))
    return spacing if spacing > 0 else float(np.linalg.norm(points.max(axis=0) - points.min(axis=0))) * 1e-3


def nearest(points: np.ndarray, queries: np.ndarray, k: int = 1):
    """``(index, distance)`` of the ``k`` nearest of ``points`` to each query (open3d's exact
    search); with ``k`` = 1 both are flat."""
    search = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.ascontiguousarray(points, np.float64)))
    search.knn_index()
    index, dist2 = search.knn_search(o3d.core.Tensor(np.ascontiguousarray(queries, np.float64)), k)
    index, dist = index.numpy(), np.sqrt(dist2.numpy())
    return (index[:, 0], dist[:, 0]) if k == 1 else (index, dist)


def decimate(mesh, max_triangles: int | None):
    """``mesh`` with at most ``max_triangles`` triangles (quadric decimation; None or 0: as it is)."""
    if not max_triangles or len(mesh.triangles) <= max_triangles:
        return mesh
    mesh = mesh.simplify_quadric_decimation(int(max_triangles))
    mesh.remove_unreferenced_vertices()
    return mesh


def color_from_cloud(mesh, points: np.ndarray, colors: np.ndarray) -> None:
    """Give every vertex the colour of its nearest cloud point; normals from the triangles."""
    index, _ = nearest(points, np.asarray(mesh.vertices))
    mesh.vertex_colors = o3d.utility.Vector3dVector(colors[index].astype(np.float64) / 255.0)
    mesh.compute_vertex_normals()


def write_mesh(path: Path, mesh) -> None:
    """Write ``mesh`` to ``path`` atomically in the format its suffix names: GLB with
    :func:`~cider_pipeline.io.gltf.write_glb`, PLY and OBJ with open3d."""
    if path.suffix == ".glb":
        colors = np.round(np.asarray(mesh.vertex_colors) * 255).astype(np.uint8)
        write_glb(path, np.asarray(mesh.vertices), np.asarray(mesh.triangles), colors, np.asarray(mesh.vertex_normals))
        return
    with atomic_path(path) as tmp, o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False,
                                          write_vertex_normals=True, write_vertex_colors=True):
            raise CiderError(f"{path}: open3d could not write the mesh")
        if path.suffix == ".obj":  # open3d names the object after the file: the temporary one
            text = Path(tmp).read_text().replace(f"# object name: {Path(tmp).stem}\n",
                                                 f"# object name: {path.stem}\n", 1)
            Path(tmp).write_text(text)


def _summary(root: Path, record: dict) -> dict:
    return {"output": str(root / record["output"]), "num_points": record.get("num_points"),
            "poisson_depth": record.get("poisson_depth"),
            "num_vertices": record.get("num_vertices"), "num_triangles": record.get("num_triangles"),
            "time_s": (record.get("run") or {}).get("time_s", record.get("time_s")),
            "settings": record.get("settings")}
