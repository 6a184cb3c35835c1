"""Peak memory of `cider fuse` against the number of views, on synthetic workspaces, in one piece or in tiles.

    flock /tmp/cider-cpu.lock nice python benchmarks/fuse_memory.py --views 100,300,1000 --out bench/fuse_memory.json
    flock /tmp/cider-cpu.lock nice python benchmarks/fuse_memory.py --scene ground --views 1000 --tiles 0,4,16 \
        --out bench/fuse_tiles_ground.json

For each view count N a workspace is written under ``bench/fuse_memory/N_WxH`` (kept between runs):
``--scene sphere`` (default): N cameras on a slow spiral around the unit sphere (distance 3, all
looking at its centre), each view's depth map the exact depth of the sphere; ``--scene ground``
(``bench/fuse_memory/ground_N_WxH``): N cameras on a square grid 2 above the plane z = 0, 0.4
apart, each looking down at a point 0.3 beside it, the exact depth of the plane: each view sees a
patch of the ground, as in an aerial survey.  Depth maps ``--size`` (default 160x120 depth
pixels), confidence 1, a colour map, and as sources the 10 nearest views (along the spiral; on the
grid).  Then one child process per N and per entry of ``--tiles`` (0: one piece, else ``cider fuse
--tiles T``; ``mem=SIZE``: ``--max-memory SIZE``) runs ``fuse.main`` on it; reported: its peak RSS (``ru_maxrss``), its RSS before
fusing (Python, numpy, torch imported), the difference (fusion's own), the points, the seconds
and the PLY's content hash (the same in every row of a workspace).  The depth maps are small, so
that 1,000 views stay quick; fusion's memory per view grows with the pixels of a view.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

NUM_SOURCES = 10


def spiral_cameras(n: int, width: int, height: int):
    """``n`` cameras on a spiral around the origin (two turns, heights -0.8..0.8), looking at it."""
    from cider_pipeline.geometry import Camera, look_at

    cams = []
    for i in range(n):
        a = 4 * np.pi * i / n
        z = -0.8 + 1.6 * i / max(1, n - 1)
        R, t = look_at([3 * np.cos(a), 3 * np.sin(a), z], [0, 0, 0])
        f = 1.2 * width
        K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
        cams.append(Camera(K, R, t, width, height, name=f"{i:06d}.png"))
    return cams


def sphere_depth(cam) -> np.ndarray:
    """Depth (along the optical axis) of the unit sphere at every pixel centre of ``cam`` (0: missed)."""
    u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    rays_cam = np.linalg.inv(cam.K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])  # z = 1
    d = cam.R.T @ rays_cam  # world direction per unit of depth
    c = cam.center
    a, b, cc = (d * d).sum(0), 2 * (c @ d), c @ c - 1.0
    disc = b * b - 4 * a * cc
    t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0)
    return np.where(t > 0, t, 0).reshape(cam.height, cam.width).astype(np.float32)


def ground_cameras(n: int, width: int, height: int):
    """``n`` cameras on a square grid 0.4 apart at height 2, each looking down at a point 0.3 beside it."""
    from cider_pipeline.geometry import Camera, look_at

    side = int(np.ceil(np.sqrt(n)))
    cams = []
    for i in range(n):
        x, y = 0.4 * (i % side), 0.4 * (i // side)
        a = 2.4 * i  # the direction of the tilt, varied
        R, t = look_at([x, y, 2.0], [x + 0.3 * np.cos(a), y + 0.3 * np.sin(a), 0.0], up=[0.0, 1.0, 0.0])
        f = 1.2 * width
        K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
        cams.append(Camera(K, R, t, width, height, name=f"{i:06d}.png"))
    return cams


def ground_depth(cam) -> np.ndarray:
    """Depth (along the optical axis) of the plane z = 0 at every pixel centre of ``cam`` (0: missed)."""
    u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    d = cam.R.T @ (np.linalg.inv(cam.K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))
    with np.errstate(divide="ignore"):
        t = -cam.center[2] / d[2]
    return np.where(t > 0, t, 0).reshape(cam.height, cam.width).astype(np.float32)


def make_workspace(root: Path, n: int, width: int, height: int, scene: str = "sphere") -> Path:
    from cider_pipeline import workspace as ws
    from cider_pipeline.io import mvsnet
    from cider_pipeline.io.images import write_image
    from cider_pipeline.io.pfm import write_pfm

    if (root / "pair.txt").exists():
        return root
    cams = (spiral_cameras if scene == "sphere" else ground_cameras)(n, width, height)
    depth_of = sphere_depth if scene == "sphere" else ground_depth
    (root / ws.IMAGES).mkdir(parents=True, exist_ok=True)
    (root / ws.CAMS).mkdir(exist_ok=True)
    rng = np.random.default_rng(0)
    for i, cam in enumerate(cams):
        color = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
        write_image(root / ws.IMAGES / cam.name, color)
        mvsnet.write_cam(root / ws.CAMS / mvsnet.cam_filename(i), cam.extrinsic, cam.K, 1.5, 4.5)
        p = ws.depth_paths(root, i)
        write_image(p["color"], color)
        mvsnet.write_cam(p["cam"], cam.extrinsic, cam.K, 1.5, 4.5)
        write_pfm(p["conf"], np.ones((height, width), np.float32))
        write_pfm(p["depth"], depth_of(cam))
    pairs = []
    centres = np.array([c.center for c in cams])
    for i in range(n):
        if scene == "sphere":
            near = sorted((j for j in range(n) if j != i), key=lambda j: (abs(j - i), j))[:NUM_SOURCES]
            pairs.append([(j, 100.0 - abs(j - i)) for j in near])
        else:
            dist = np.linalg.norm(centres - centres[i], axis=1)
            near = [int(j) for j in np.argsort(dist, kind="stable") if j != i][:NUM_SOURCES]
            pairs.append([(j, float(100.0 - dist[j])) for j in near])
    mvsnet.write_pair(root / ws.PAIR, pairs)
    (root / ws.NAMES).write_text("".join(f"{c.name}\n" for c in cams))
    return root


def _rss() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def child(root: Path, tiles: str) -> None:
    """Fuse ``root`` in this process (``tiles`` "0": in one piece) and print the measurement as JSON."""
    import torch  # noqa: F401 - imported by the stage's package, as in `cider fuse`

    from cider_pipeline import fuse
    from cider_pipeline.utils import content_fingerprint

    base = _rss()
    t = time.perf_counter()
    if tiles.startswith("mem="):  # cider fuse --max-memory
        from cider_pipeline.device import parse_memory

        s = fuse.main(root, progress=False, overwrite=True, max_memory=parse_memory(tiles[4:]))
    else:
        s = fuse.main(root, progress=False, overwrite=True, tiles=None if tiles == "0" else tiles)
    seconds = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps({"base_bytes": base, "peak_bytes": peak, "fusion_bytes": peak - base,
                      "points": s["num_points"], "seconds": seconds, "tiles": s.get("tiles"),
                      "ply": content_fingerprint(root / "fused.ply")[1]}))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", default="100,300,1000")
    ap.add_argument("--size", default="160x120", help="depth map WxH")
    ap.add_argument("--scene", choices=["sphere", "ground"], default="sphere")
    ap.add_argument("--tiles", default="0",
                    help="comma-separated: 0 (one piece), cider fuse --tiles values, or mem=SIZE (--max-memory SIZE)")
    ap.add_argument("--tiles-of", help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "fuse_memory.json")
    ap.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(a.child, a.tiles_of or "0")
        return
    w, h = (int(x) for x in a.size.split("x"))
    results = []
    for n in (int(x) for x in a.views.split(",")):
        name = f"{n}_{w}x{h}" if a.scene == "sphere" else f"ground_{n}_{w}x{h}"
        root = make_workspace(REPO / "bench" / "fuse_memory" / name, n, w, h, a.scene)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
        for tiles in a.tiles.split(","):
            out = subprocess.run([sys.executable, __file__, "--child", str(root), "--tiles-of", tiles], env=env,
                                 check=True, capture_output=True, text=True).stdout
            r = {"views": n, "size": a.size, "scene": a.scene, "tiles_asked": tiles,
                 **json.loads(out.strip().splitlines()[-1])}
            r["fusion_bytes_per_view"] = r["fusion_bytes"] / n
            results.append(r)
            print(json.dumps(r), flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
