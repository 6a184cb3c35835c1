"""What a workspace says about its run: the facts the report shows, read from its files.

Nothing is recomputed: the inputs, SfM and fusion come from ``records/*.json`` (what each stage
wrote when it ran), the sparse model from ``sparse/``, the cameras and sources from ``cams/``
and ``pair.txt`` (:func:`cider_pipeline.workspace.load_views`), the share of confident pixels
from ``depth/*_conf.pfm``, the clouds from ``fused.ply`` (and ``mesh.ply`` where ``cider
mesh`` wrote one).  A stage that has not run leaves its part ``None``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import workspace as ws
from ..geometry import Camera
from ..io.colmap import SparseModel, read_model
from ..io.pfm import read_pfm
from ..io.ply import read_ply
from ..utils import CiderError
from ..views import MIN_RELATIVE_SCORE, select_sources

logger = logging.getLogger("cider")

#: the stages in the order a run does them; records of other stages follow in name order
STAGE_ORDER = ("sfm", "adapt", "depth", "fuse", "mesh", "report")
MESH = "mesh.ply"
CONFIDENT = 0.8  # the share of pixels at least this confident (fusion's default threshold)
PAIR_SOURCES = 4  # before depth has run, a view's sources are pair.txt's best this many (depth's default)


@dataclass
class ViewFacts:
    index: int
    name: str
    camera: Camera
    image_path: Path
    sources: list[str]  # names of the sources depth uses (pair.txt's best when depth has not run)
    depth_png: Path | None = None  # previews, when depth wrote them
    conf_png: Path | None = None
    depth_size: tuple[int, int] | None = None  # (width, height) of the depth map
    confident: float | None = None  # share of pixels with confidence >= the threshold
    fused: dict | None = None  # the fuse record's per-view counts


@dataclass
class StageFacts:
    name: str
    seconds: float | None
    settings: dict
    times: dict = field(default_factory=dict)  # the stage's own steps (sfm: extract, match, ...)
    peak_mib: float | None = None  # the process's peak resident memory while the stage ran
    start_mib: float | None = None  # ... and when it started (a pipeline's earlier stages)


@dataclass
class Facts:
    """Everything the report shows about one workspace."""

    root: Path
    views: list[ViewFacts]
    stages: list[StageFacts]
    warnings: list[str]
    inputs: dict | None = None  # found, used, skipped (name, reason); None without an sfm record
    sfm: dict | None = None  # registered, unregistered, reprojection error, track lengths, points
    depth: dict | None = None  # settings, views done
    fusion: dict | None = None  # points, views histogram
    confident_threshold: float = CONFIDENT
    sparse_points: np.ndarray | None = None  # (P, 3) and colours (P, 3) uint8
    sparse_colors: np.ndarray | None = None
    cloud: tuple[np.ndarray, np.ndarray] | None = None  # fused.ply: points, colours
    mesh: tuple[np.ndarray, np.ndarray] | None = None  # mesh.ply's vertices, colours
    mesh_faces: np.ndarray | None = None  # its triangles (T, 3); None when it has none that can be read
    mesh_triangles: int | None = None  # what the mesh record says


def collect(root) -> Facts:
    """The facts of the workspace ``root``; CiderError (one line) when it is not a workspace."""
    root = Path(root)
    views = ws.load_views(root)
    records = read_records(root)
    facts = Facts(root=root, views=[], stages=stage_facts(records), warnings=[])
    model = read_sparse(root, facts.warnings)
    facts.inputs, facts.sfm = sfm_facts(records.get("sfm"), model)
    facts.depth = depth_facts(records.get("depth"), views)
    fuse_record = records.get("fuse")
    facts.views = [view_facts(root, v, views, facts.depth, fuse_record, facts.confident_threshold)
                   for v in views]
    facts.fusion = fusion_facts(root, fuse_record)
    if model is not None:
        facts.sparse_points, facts.sparse_colors = model.points, model.colors
    facts.cloud = read_cloud(root / ws.FUSED) if facts.fusion else None
    if (root / MESH).is_file():  # drawn as triangles; a PLY of another layout as its vertices
        mesh = read_mesh(root / MESH)
        facts.mesh, facts.mesh_faces = ((mesh[0], mesh[1]), mesh[2]) if mesh else (read_cloud(root / MESH), None)
    facts.mesh_triangles = (records.get("mesh") or {}).get("num_triangles")
    facts.warnings = warnings(facts, records) + facts.warnings
    return facts


def read_records(root: Path) -> dict[str, dict]:
    """``{stage: record}`` of every readable ``records/*.json``."""
    d = root / ws.RECORDS
    names = sorted(p.stem for p in d.glob("*.json")) if d.is_dir() else []
    records = {n: ws.read_record(root, n) for n in names}
    return {n: r for n, r in records.items() if isinstance(r, dict)}


def stage_facts(records: dict[str, dict]) -> list[StageFacts]:
    order = [s for s in STAGE_ORDER if s in records] + sorted(set(records) - set(STAGE_ORDER))
    out = []
    for name in order:
        r = records[name]
        summary = r.get("summary") if isinstance(r.get("summary"), dict) else {}
        result = r.get("result") if isinstance(r.get("result"), dict) else {}
        times = summary.get("stage_times") if isinstance(summary.get("stage_times"), dict) else {}
        run = r.get("run") if isinstance(r.get("run"), dict) else {}  # stage.Meter's reading
        seconds = run.get("time_s", times.get("total", summary.get("time_s", result.get("seconds", r.get("time_s")))))
        steps = {k: v for k, v in times.items() if k != "total"}
        out.append(StageFacts(name, _number(seconds), r.get("settings") or summary.get("settings") or {}, steps,
                              _number(run.get("peak_rss_mib")), _number(run.get("start_rss_mib"))))
    return out


def _number(x) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else None


def read_sparse(root: Path, problems: list[str]) -> SparseModel | None:
    """The sparse model ``sparse/``; None when there is none, or (a line in ``problems``) when
    it cannot be read."""
    if not (root / ws.SPARSE).is_dir():
        return None
    try:
        return read_model(root / ws.SPARSE)
    except CiderError as e:
        problems.append(f"sparse model not shown: {e}")
        return None


def sfm_facts(record: dict | None, model: SparseModel | None) -> tuple[dict | None, dict | None]:
    """(inputs, sfm) from the sfm record and the sparse model; inputs is None without a record,
    sfm None without a model."""
    summary = (record or {}).get("summary") or {}
    inputs = None
    if summary:
        skipped = list(summary.get("images_skipped") or [])
        found = summary.get("images")
        inputs = {"found": found, "used": None if found is None else found - len(skipped),
                  "skipped": skipped, "image_dir": summary.get("image_dir"),
                  "from_colmap": summary.get("from_colmap"), "cameras_from": summary.get("cameras_from")}
    if model is None:
        return inputs, None
    tracks = (np.bincount(np.concatenate(model.visibility), minlength=len(model.points)) if model.visibility
              else np.zeros(0, np.int64))
    stats = summary.get("model") or {}
    sfm = {
        "registered": list(model.names),
        "unregistered": list(summary.get("unregistered") or []),
        "rejected": list(summary.get("rejected") or []),
        "other_models": list(summary.get("other_models") or []),
        "points": int(len(model.points)),
        "mean_reprojection_error": stats.get("mean_reprojection_error"),
        "track_length_mean": float(tracks.mean()) if len(tracks) else None,
        "track_lengths": {int(k): int(n) for k, n in enumerate(np.bincount(tracks)) if n and k},
        "recorded": bool(summary),
    }
    return inputs, sfm


def depth_facts(record: dict | None, views: list[ws.View]) -> dict | None:
    if not record:
        return None
    done = record.get("views") if isinstance(record.get("views"), dict) else {}
    return {"settings": record.get("settings") or {}, "done": sorted(int(i) for i in done),
            "missing": [v.name for v in views if str(v.index) not in done]}


def view_facts(root: Path, v: ws.View, views: list[ws.View], depth: dict | None, fuse_record: dict | None,
               threshold: float) -> ViewFacts:
    names = {u.index: u.name for u in views}
    if depth:
        s = depth["settings"]
        used = select_sources(v.sources, int(s.get("num_views", 5)) - 1,
                              float(s.get("min_source_score", MIN_RELATIVE_SCORE)))
    else:
        used = [i for i, _ in v.sources[:PAIR_SOURCES]]
    facts = ViewFacts(v.index, v.name, v.camera, v.image_path, [names[i] for i in used if i in names])
    p = ws.depth_paths(root, v.index)
    facts.depth_png = p["depth_png"] if p["depth_png"].is_file() else None
    facts.conf_png = p["conf_png"] if p["conf_png"].is_file() else None
    if p["conf"].is_file():
        conf = read_pfm(p["conf"])
        facts.depth_size = (int(conf.shape[1]), int(conf.shape[0]))
        facts.confident = float(np.mean(conf >= threshold)) if conf.size else 0.0
    per_view = (fuse_record or {}).get("per_view") or {}
    facts.fused = per_view.get(v.name)
    return facts


def fusion_facts(root: Path, record: dict | None) -> dict | None:
    summary = (record or {}).get("summary") or {}
    if not summary:
        return None
    hist = {int(k): int(n) for k, n in (summary.get("views_histogram") or {}).items()}
    return {"points": int(summary.get("num_points", 0)), "views_histogram": dict(sorted(hist.items())),
            "views": summary.get("num_views"), "skipped_views": list(summary.get("skipped_views") or []),
            "output": summary.get("output"), "present": (root / ws.FUSED).is_file()}


def read_cloud(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """Points and colours of a PLY (a mesh: its vertices); None, with a warning, if unreadable.

    A PLY in the layout cider writes (:mod:`cider_pipeline.io.ply`) is read with numpy;
    others through :func:`~cider_pipeline.io.ply.read_ply` (open3d, whose import alone takes
    longer than the rest of the report).
    """
    if not path.is_file():
        return None
    own = read_own_ply(path)
    if own is not None:
        return own
    try:
        points, colors, _ = read_ply(path)
    except CiderError as e:
        logger.warning("report: %s", e)
        return None
    return points, colors


_OWN_PROPERTIES = [b"property float x", b"property float y", b"property float z", b"property float nx",
                   b"property float ny", b"property float nz", b"property uchar red",
                   b"property uchar green", b"property uchar blue"]
_OWN_RECORD = np.dtype([("xyz", "<f4", 3), ("normal", "<f4", 3), ("rgb", "u1", 3)])


def read_own_ply(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """(points, colours) of a binary PLY of exactly cider's layout; None for any other PLY."""
    with open(path, "rb") as f:
        head = f.read(4096)
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply\n") or end < 0:
        return None
    lines = [ln.strip() for ln in head[:end].split(b"\n")[1:] if ln.strip() and not ln.startswith(b"comment")]
    if (len(lines) != 2 + len(_OWN_PROPERTIES) or lines[0] != b"format binary_little_endian 1.0"
            or not lines[1].startswith(b"element vertex ") or lines[2:] != _OWN_PROPERTIES):
        return None
    count = int(lines[1].split()[2])
    data = np.fromfile(path, dtype=_OWN_RECORD, count=count, offset=end + len(b"end_header\n"))
    if len(data) != count:
        return None
    return data["xyz"].copy(), data["rgb"].copy()


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2", "int16": "<i2",
              "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
              "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8"}


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(vertices (N, 3), colours (N, 3) uint8, triangles (T, 3)) of a binary little-endian PLY
    with a ``vertex`` element of scalar properties (x, y, z, and red, green, blue as uchar)
    followed by a ``face`` element of one list (what open3d and :mod:`cider_pipeline.mesh`
    write), read with numpy; None for any other PLY, or faces that are not all triangles."""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply\n") or end < 0:
        return None
    lines = [ln.split() for ln in head[:end].decode("ascii", "replace").splitlines()[1:]]
    lines = [ln for ln in lines if ln and ln[0] not in ("comment", "obj_info")]
    if not lines or lines[0] != ["format", "binary_little_endian", "1.0"]:
        return None
    elements = []  # [name, count, [property fields]]
    for ln in lines[1:]:
        if ln[0] == "element" and len(ln) == 3 and ln[2].isdigit():
            elements.append([ln[1], int(ln[2]), []])
        elif ln[0] == "property" and elements:
            elements[-1][2].append(ln[1:])
        else:
            return None
    if [e[0] for e in elements[:2]] != ["vertex", "face"]:
        return None
    (_, num_vertices, vprops), (_, num_faces, fprops) = elements[:2]
    if any(len(q) != 2 or q[0] not in _PLY_TYPES for q in vprops) or len(fprops) != 1 or len(fprops[0]) != 4 \
            or fprops[0][0] != "list" or fprops[0][1] not in _PLY_TYPES or fprops[0][2] not in _PLY_TYPES:
        return None
    names = [name for _, name in vprops]
    if not {"x", "y", "z"} <= set(names) or len(set(names)) != len(names):
        return None
    vertex = np.dtype([(name, _PLY_TYPES[t]) for t, name in vprops])
    face = np.dtype([("n", _PLY_TYPES[fprops[0][1]]), ("index", _PLY_TYPES[fprops[0][2]], 3)])
    start = end + len(b"end_header\n")
    v = np.fromfile(path, dtype=vertex, count=num_vertices, offset=start)
    faces = np.fromfile(path, dtype=face, count=num_faces, offset=start + num_vertices * vertex.itemsize)
    if len(v) != num_vertices or len(faces) != num_faces or (faces["n"] != 3).any():
        return None
    triangles = faces["index"].astype(np.int64)
    if len(triangles) and (triangles.min() < 0 or triangles.max() >= num_vertices):
        return None
    vertices = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
    rgb = ("red", "green", "blue")
    colors = (np.stack([v[c] for c in rgb], axis=1) if all(vertex[c] == np.uint8 for c in rgb if c in names)
              and set(rgb) <= set(names) else np.full((num_vertices, 3), 180, np.uint8))
    return vertices, colors, triangles


def warnings(facts: Facts, records: dict[str, dict]) -> list[str]:
    """What the records say was left out, skipped or suspicious, one line each."""
    out = []
    for s in (facts.inputs or {}).get("skipped", []):
        out.append(f"photo {s.get('name')} skipped: {s.get('reason')}")
    sfm = facts.sfm or {}
    for name in sfm.get("unregistered", []):
        out.append(f"photo {name} not registered by SfM")
    for r in sfm.get("rejected", []):
        out.append(f"view {r.get('index')} ({r.get('name')}) rejected: {r.get('reason')}")
    for m in sfm.get("other_models", []):
        where = m.get("workspace")
        out.append(f"another SfM model ({m.get('registered')} images, {m.get('points')} points) "
                   + (f"written to {where}" if where else "not kept"))
    if facts.depth:
        for name in facts.depth["missing"]:
            out.append(f"view {name} has no depth map")
    for name in (facts.fusion or {}).get("skipped_views", []):
        out.append(f"view {name} not fused (no depth map)")
    if facts.fusion and facts.fusion["points"] == 0:
        out.append("fusion kept no points")
    if facts.fusion and not facts.fusion["present"]:
        out.append(f"{ws.FUSED} is missing although fusion ran")
    adapt = (records.get("adapt") or {}).get("result") or {}
    if adapt.get("kept_original"):
        out.append("adapt: kept the starting weights (adaptation did not improve the validation views)")
    for v in adapt.get("skipped_views") or []:
        out.append(f"adapt: view {v.get('name')} skipped: {v.get('reason')}")
    return out
