"""Speed and memory: network inference, fusion against COLMAP's, SfM stages, end to end.

    python benchmarks/speed.py inference --out bench/speed_inference.json
    python benchmarks/speed.py inference --sizes 640x480 --depths 96 --models base,cider   # a quick run
    python benchmarks/speed.py fusion WS --gt GT [--images IMAGES --masks MASKS]
    python benchmarks/speed.py sfm --out bench/speed_sfm.json
    python benchmarks/speed.py e2e --out bench/speed_e2e.json

``inference``: for each model preset x size x D (N views, random weights, ``for_inference``
applied) one child process builds the network and random inputs, runs a warm-up forward at a
small size, then one timed forward (``--repeats`` for more).  Reported per run: wall time of the
forward, the child's peak RSS (``ru_maxrss``) and its RSS just before the timed forward
("base"), so ``peak - base`` is the forward's own working memory; each as a ratio to the Base
model of the same size and D measured in the same invocation.  FLOPs are the network's own: every
convolution's 2 x MACs for the layer shapes of a whole-volume forward (:func:`nominal_conv_flops`,
on the meta device; the cost volume, softmax and regression are not counted, so the rate is a
lower bound).  Work the streamed inference path does beyond that (halo planes of its depth
slabs) is not credited.  The
achieved rate is given as a share of a large float32 matrix product's rate measured in the same
invocation with the same threads.  On a GPU, peak memory is ``torch.cuda.max_memory_allocated``.

Timings on the project machine are 2-core CPU figures on a shared machine: compare ratios
within one invocation.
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

MODELS = ("base", "agc", "agc-idr", "cider")
SIZES = ("1600x1200", "1920x1056")
DEPTHS = (192, 256)


def _rss_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def synthetic_input(width: int, height: int, num_views: int, seed: int = 0):
    """Random images and a row of cameras looking at a scene 2..6 units away (float32, CPU)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    images = torch.rand(1, num_views, 3, height, width, generator=g)
    f = 0.8 * width
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]]).expand(1, num_views, 3, 3).clone()
    R = torch.eye(3).expand(1, num_views, 3, 3).clone()
    t = torch.zeros(1, num_views, 3)
    for i in range(1, num_views):
        t[0, i, 0] = 0.15 * ((i + 1) // 2) * (1 if i % 2 else -1)
    return images, K, R, t, torch.tensor([2.0]), torch.tensor([6.0])


def conv_flops(model, fn):
    """Run ``fn()`` with hooks counting 2 x multiply-adds of every conv module called; returns
    (result, flops).  (The inference engine calls its layers' convolutions directly, unseen by
    hooks: count with :func:`nominal_conv_flops`.)"""
    from torch import nn

    total = [0]

    def hook(m, inp, out):
        k = 1
        for s in m.kernel_size:
            k *= s
        if isinstance(m, (nn.ConvTranspose3d, nn.ConvTranspose2d)):
            n = inp[0].numel() // inp[0].shape[1]          # every input voxel scatters k x Cout
        else:
            n = out.numel() // out.shape[1]
        total[0] += 2 * n * k * m.in_channels * m.out_channels // m.groups

    hs = [m.register_forward_hook(hook) for m in model.modules()
          if isinstance(m, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose3d, nn.ConvTranspose2d))]
    try:
        res = fn()
    finally:
        for h in hs:
            h.remove()
    return res, total[0]


def nominal_conv_flops(model, B: int, N: int, H: int, W: int, D: int) -> int:
    """Conv FLOPs of one forward of the network as defined (2 x MACs): counted by :func:`conv_flops`
    on a copy of ``model`` on the meta device (shapes only, no arithmetic), with the regularisation's
    own forward run whole, layer by layer.  The streamed path recomputes a few halo planes per depth slab;
    that extra work is not the network's and is not counted here."""
    import copy

    import torch

    meta = copy.deepcopy(model).to("meta")
    fmt = torch.channels_last_3d if not meta.regularization.heads[-1].weight.is_contiguous() \
        else torch.contiguous_format
    G = meta.regularization.res.conv9[0].in_channels

    def fwd():
        with torch.inference_mode():
            meta.feature(torch.empty(B * N, 3, H, W, device="meta"))
            cost = torch.empty(B, G, D, H // 4, W // 4, device="meta").contiguous(memory_format=fmt)
            meta.regularization(cost, all_heads=False)

    return conv_flops(meta, fwd)[1]


def child(args) -> dict:
    """One measurement (runs in its own process)."""
    import torch

    from cider_pipeline.depth import steady_malloc_for
    from cider_pipeline.model import CIDER, PRESETS
    from cider_pipeline.model.engine import InferenceOptions, for_inference

    options = InferenceOptions(depth_slab=args.depth_slab, plane_blocks=not args.no_plane_blocks,
                               plane_heads=not args.no_plane_heads, fused_ops=not args.no_fused_ops,
                               plane_convs=not args.no_plane_convs)
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    torch.manual_seed(0)
    model = CIDER(PRESETS[args.model])
    model = for_inference(model.eval(), options, channels_last_3d=not args.no_channels_last).to(dev)
    w, h = (int(x) for x in args.size.split("x"))

    def run(inp, D):
        images, K, R, t, dmin, dmax = (x.to(dev) for x in inp)
        with torch.inference_mode():
            out = model(images, K, R, t, dmin, dmax, D)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        return out

    # what `cider depth` does before a large forward (unless measuring glibc's own behaviour)
    steady = False if args.no_steady_malloc else steady_malloc_for(model.config, h // 4, w // 4,
                                                                   args.num_depths, args.views)
    run(synthetic_input(160, 128, args.views), 16)          # warm-up: oneDNN primitives, allocator
    # the matmul rate in this process just before and after the timed forwards: the machine's speed
    # can change during a grid of several minutes (other jobs on shared cores)
    own_rate0 = matmul_rate(device=args.device, threads=args.threads)
    inp = synthetic_input(w, h, args.views)
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    base_rss = _rss_bytes()
    times = []
    for r in range(args.repeats):
        t0 = time.perf_counter()
        run(inp, args.num_depths)
        times.append(time.perf_counter() - t0)
    res = {"model": args.model, "size": args.size, "num_depths": args.num_depths, "views": args.views,
           "device": str(dev), "threads": torch.get_num_threads(), "seconds": min(times), "all_seconds": times,
           "base_rss": base_rss, "peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
           "conv_flops": nominal_conv_flops(model, 1, args.views, h, w, args.num_depths),
           "channels_last": not args.no_channels_last, "depth_slab": args.depth_slab,
           "plane_blocks": options.plane_blocks, "plane_heads": options.plane_heads,
           "fused_ops": options.fused_ops, "plane_convs": options.plane_convs,
           "malloc_mmap_threshold": os.environ.get("MALLOC_MMAP_THRESHOLD_"), "steady_malloc": steady,
           "thp_mem_alloc": os.environ.get("THP_MEM_ALLOC_ENABLE")}
    res["forward_rss"] = res["peak_rss"] - base_rss
    res["own_matmul_gflops_before_after"] = [own_rate0, matmul_rate(device=args.device, threads=args.threads)]
    if dev.type == "cuda":
        res["peak_gpu"] = torch.cuda.max_memory_allocated()
        res["forward_gpu"] = res["peak_gpu"] - base
    res["gflops"] = res["conv_flops"] / res["seconds"] / 1e9
    return res


def matmul_rate(n: int = 4096, device: str = "cpu", threads: int = 0, repeats: int = 3) -> float:
    """GFLOP/s of an n x n float32 matrix product (best of ``repeats``)."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    dev = torch.device(device)
    a = torch.randn(n, n, device=dev)
    b = torch.randn(n, n, device=dev)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        if dev.type == "cuda":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return 2 * n ** 3 / best / 1e9


#: the on / off switches of `speed.py inference` that each child takes as given: flag -> help
CHILD_SWITCHES = {
    "--no-channels-last": "keep the regularisation's weights and activations in the contiguous layout",
    "--no-plane-blocks": "warp each view's planes as one batch element (grid_sample on one thread)",
    "--no-plane-heads": "run the output heads as 3D convolutions",
    "--no-fused-ops": "run the streamed path's convolutions as torch modules, the ReLUs and sums as passes of "
                      "their own",
    "--no-plane-convs": "run the residual block's convolutions and the U-Nets' transposed ones in oneDNN (as "
                        "--no-fused-ops says), not on the compiled AVX-512 kernel",
    "--no-steady-malloc": "leave glibc's mmap threshold to glibc even for large forwards (cider depth fixes it "
                          "at 8 MiB above depth.STEADY_MALLOC_BYTES; the peak then varies from run to run)",
}


def run_child(model, size, D, args) -> dict:
    cmd = [sys.executable, __file__, "_child", "--model", model, "--size", size, "--num-depths", str(D),
           "--views", str(args.views), "--device", args.device, "--repeats", str(args.repeats),
           "--threads", str(args.threads)]
    for flag in CHILD_SWITCHES:
        if getattr(args, flag[2:].replace("-", "_")):
            cmd.append(flag)
    if args.depth_slab is not None:
        cmd += ["--depth-slab", str(args.depth_slab)]
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    if args.huge_pages:   # PyTorch's transparent huge pages for blocks >= 2 MiB (not `cider depth`'s default)
        env["THP_MEM_ALLOC_ENABLE"] = "1"
    if args.fixed_mmap:  # glibc: blocks above 1 MiB always mapped on their own (a steady peak)
        env["MALLOC_MMAP_THRESHOLD_"] = str(1 << 20)
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if p.returncode != 0:
        tail = (p.stderr or "").strip().splitlines()[-3:]
        return {"model": model, "size": size, "num_depths": D, "error": " | ".join(tail) or f"rc {p.returncode}"}
    return json.loads(p.stdout.strip().splitlines()[-1])


def inference(args) -> dict:
    models = args.models.split(",")
    sizes = args.sizes.split(",")
    depths = [int(d) for d in args.depths.split(",")]
    rate0 = matmul_rate(device=args.device, threads=args.threads)
    rows = []
    for size in sizes:
        for D in depths:
            group = []
            for m in models:
                r = run_child(m, size, D, args)
                group.append(r)
                print(json.dumps(r), file=sys.stderr, flush=True)
            base = next((r for r in group if r["model"] == "base" and "error" not in r), None)
            for r in group:
                if base is not None and "error" not in r:
                    r["time_vs_base"] = r["seconds"] / base["seconds"]
                    r["peak_vs_base"] = r["peak_rss"] / base["peak_rss"]
                    r["forward_vs_base"] = r["forward_rss"] / base["forward_rss"]
            rows += group
    rate1 = matmul_rate(device=args.device, threads=args.threads)
    rate = (rate0 + rate1) / 2
    for r in rows:
        if "gflops" in r:
            r["share_of_matmul"] = r["gflops"] / rate
            r["share_of_own_matmul"] = r["gflops"] / (sum(r["own_matmul_gflops_before_after"]) / 2)
    return {"matmul_gflops": rate, "matmul_gflops_before_after": [rate0, rate1], "rows": rows,
            "views": args.views, "device": args.device}


def print_inference(res: dict) -> None:
    gb = 1024 ** 3
    print(f"float32 matmul 4096^2: {res['matmul_gflops']:.1f} GFLOP/s "
          f"(before {res['matmul_gflops_before_after'][0]:.1f}, after {res['matmul_gflops_before_after'][1]:.1f})")
    print("| model | size | D | N | time s | x Base | peak RSS GiB | x Base | forward GiB | x Base | "
          "conv GFLOP | GFLOP/s | share of matmul | share of its own matmul |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in res["rows"]:
        if "error" in r:
            print(f"| {r['model']} | {r['size']} | {r['num_depths']} | | error: {r['error'][:80]} ||||||||||")
            continue
        def ratio(k):
            return f"{r[k]:.2f}" if k in r else "-"
        print(f"| {r['model']} | {r['size']} | {r['num_depths']} | {r['views']} | {r['seconds']:.1f} | "
              f"{ratio('time_vs_base')} | {r['peak_rss'] / gb:.2f} | {ratio('peak_vs_base')} | "
              f"{r['forward_rss'] / gb:.2f} | {ratio('forward_vs_base')} | {r['conv_flops'] / 1e9:.0f} | "
              f"{r['gflops']:.1f} | {100 * r.get('share_of_matmul', 0):.0f} % | "
              f"{100 * r.get('share_of_own_matmul', 0):.0f} % |")


def phases(args) -> dict:
    """Where one CIDER forward's time goes, in this process: the stages' wall times (the feature
    net's forward and the inference engine's stages wrapped with timers), ``--repeats`` forwards
    after a warm-up, with or without the compiled plane convolutions (``--no-plane-convs``)."""
    import torch

    from cider_pipeline.depth import steady_malloc_for
    from cider_pipeline.model import CIDER, PRESETS
    from cider_pipeline.model.engine import InferenceOptions, for_inference, inference, ops, streamed

    options = InferenceOptions(plane_convs=not args.no_plane_convs)
    w, h = (int(x) for x in args.size.split("x"))
    torch.manual_seed(0)
    model = for_inference(CIDER(PRESETS["cider"]).eval(), options)
    steady_malloc_for(model.config, h // 4, w // 4, args.num_depths, args.views)
    reg = model.regularization
    spent: dict = {}

    def timed(obj, name, key):
        """``obj.name`` timed into ``spent[key]``; ``key`` may be a function of the call's first
        argument (the layer) that gives the key, or None for a call not timed."""
        f = getattr(obj, name)

        def g(*a, **k):
            which = key(a[0]) if callable(key) else key
            t0 = time.perf_counter()
            out = f(*a, **k)
            if which is not None:
                spent[which] = spent.get(which, 0.0) + time.perf_counter() - t0
            return out
        setattr(obj, name, g)

    unet_number = {id(u): i + 1 for i, u in enumerate(reg.unets)}
    full_resolution = {id(u.conv6): i + 1 for i, u in enumerate(reg.unets)}
    timed(model.feature, "forward", "features")
    timed(inference, "cost_volume", "features + cost volume")
    timed(streamed, "residual_block", "residual block")
    timed(streamed, "unet", lambda u: f"U-Net {unet_number[id(u)]}")
    timed(streamed, "deconv_add_relu", lambda layer: f"U-Net {full_resolution[id(layer)]} full-resolution "
          "transposed layer" if id(layer) in full_resolution else None)
    timed(ops, "head_by_planes", "heads")
    inp = synthetic_input(w, h, args.views)
    runs = []
    with torch.inference_mode():
        model(*synthetic_input(160, 128, args.views), 16)          # warm-up
        for _ in range(args.repeats):
            spent.clear()
            t0 = time.perf_counter()
            model(*inp, args.num_depths)
            runs.append({"total": time.perf_counter() - t0, **spent})
    for r in runs:
        print(" | ".join(f"{k} {v:.2f} s" for k, v in r.items()))
    return {"size": args.size, "num_depths": args.num_depths, "views": args.views,
            "plane_convs": options.plane_convs, "threads": torch.get_num_threads(), "runs": runs}


def conv_layer(args) -> dict:
    """One residual-block convolution (3x3x3, ``--cin`` to ``--cout`` channels, ReLU) over
    ``--planes`` planes of the 1/4 feature size of ``--size``: the compiled kernel
    (``agckernel.conv_planes``, AVX-512 only) against oneDNN's fused operator
    (``ops.conv``), each into a fresh output tensor and into one written before; the fastest
    of ``--repeats``, alternating, in this process."""
    import torch

    from cider_pipeline.model.engine import InferenceOptions, agckernel, ops

    w, h = (int(x) // 4 for x in args.size.split("x"))
    x = torch.randn(1, args.cin, args.planes, h, w).contiguous(memory_format=torch.channels_last_3d)
    layer = torch.nn.Sequential(torch.nn.Conv3d(args.cin, args.cout, 3, padding=1), torch.nn.ReLU()).to(
        memory_format=torch.channels_last_3d)
    if not agckernel.conv_usable(layer[0], x):
        raise SystemExit("speed.py conv: the compiled kernel has no fast version here (not built, or no AVX-512)")
    weights = agckernel.conv_weights(layer[0])
    reused = torch.empty((1, args.cout, args.planes, h, w)).contiguous(memory_format=torch.channels_last_3d)
    reused.zero_()

    def kernel(out=None):
        out = torch.empty_like(reused) if out is None else out
        agckernel.conv_planes(agckernel.plane_addresses(x), agckernel.plane_addresses(out), h, w, args.cin,
                              weights, 0, args.planes, relu=True)

    cases = {"kernel, fresh output": kernel, "kernel, output written before": lambda: kernel(reused),
             "oneDNN, fresh output": lambda: ops.conv(layer, x, InferenceOptions())}
    best = {k: float("inf") for k in cases}
    with torch.inference_mode():
        for fn in cases.values():
            fn()                                                       # warm-up
        for _ in range(args.repeats):
            for k, fn in cases.items():
                t0 = time.perf_counter()
                fn()
                best[k] = min(best[k], time.perf_counter() - t0)
    flops = 2 * 27 * args.cin * args.cout * args.planes * h * w
    print(f"| {args.cin} -> {args.cout} channels, {args.planes} planes of {w}x{h} | s | GFLOP/s |\n|---|---|---|")
    for k, v in best.items():
        print(f"| {k} | {v:.4f} | {flops / v / 1e9:.0f} |")
    return {"size": args.size, "cin": args.cin, "cout": args.cout, "planes": args.planes, "flops": flops,
            "threads": torch.get_num_threads(), "best_s": best}


def _eval_cloud(ply, ws, gt, images, masks):
    from cider_pipeline import evaluate

    r = evaluate.main_cloud(ply, gt, workspace=ws, image_dir=images, mask_dir=masks, progress=False)
    keep = ("precision", "recall", "fscore", "f_score", "hull_precision", "num_points", "threshold")
    return {k: r[k] for k in keep if k in r}


def fusion(args) -> dict:
    """Our fuser against pycolmap.stereo_fusion on the same workspace's depth maps."""
    import pycolmap

    from cider_pipeline import fuse
    from cider_pipeline.fuse import kernel as fusekernel

    ws = Path(args.workspace)
    ours_ply = Path(args.out_dir) / "ours.ply"
    colmap_ply = Path(args.out_dir) / "colmap.ply"
    ours_ply.parent.mkdir(parents=True, exist_ok=True)
    o = pycolmap.StereoFusionOptions()
    times = {"ours": [], "colmap": []}
    for _ in range(max(1, args.repeats)):   # alternating, so that load changes hit both alike
        t0 = time.perf_counter()
        s = fuse.main(ws, args.preset, output=ours_ply, overwrite=True, progress=False)
        times["ours"].append(time.perf_counter() - t0)
        o.min_num_pixels = s["settings"]["min_views"]       # the same consistency rules where COLMAP has them
        o.max_reproj_error = s["settings"]["max_reproj_error"]
        o.max_depth_error = s["settings"]["max_rel_depth_diff"]
        if s["settings"].get("max_normal_error") is not None:  # else COLMAP's own check (10 deg)
            o.max_normal_error = s["settings"]["max_normal_error"]
        t0 = time.perf_counter()
        rec = pycolmap.stereo_fusion(colmap_ply, ws, input_type="geometric", options=o, output_type="ply")
        times["colmap"].append(time.perf_counter() - t0)
    t_ours, t_colmap = min(times["ours"]), min(times["colmap"])
    res = {"workspace": str(ws), "repeats": len(times["ours"]), "preset": args.preset,
           "ours": {"seconds": t_ours, "first_seconds": times["ours"][0], "all_seconds": times["ours"],
                    "points": s["num_points"],
                    "compiled_kernel": fusekernel.KERNEL is not None},  # CIDER_FUSION_KERNEL=0: numpy
           "colmap": {"seconds": t_colmap, "first_seconds": times["colmap"][0], "all_seconds": times["colmap"],
                      "points": rec.num_points3D(),
                      "options": {"min_num_pixels": o.min_num_pixels, "max_reproj_error": o.max_reproj_error,
                                  "max_depth_error": o.max_depth_error, "max_normal_error": o.max_normal_error}}}
    res["time_ratio_colmap_over_ours"] = t_colmap / t_ours
    if args.gt:
        res["ours"]["eval"] = _eval_cloud(ours_ply, ws, args.gt, args.images, args.masks)
        res["colmap"]["eval"] = _eval_cloud(colmap_ply, ws, args.gt, args.images, args.masks)
    print(json.dumps(res, indent=1))
    return res


def sfm_stages(args) -> dict:
    from cider_pipeline import sfm

    data = REPO.parent / "shared" / "data"
    sets = {"dtu_scan37": data / "dtu_scan37" / "images", "fountain-P11": data / "fountain-P11" / "images",
            "templeSparseRing": REPO / "examples" / "templeSparseRing" / "images"}
    res = {}
    for name in args.sets.split(","):
        out = Path(args.out_dir) / name
        t0 = time.perf_counter()
        s = sfm.main(sets[name], out, args.preset, overwrite=True, progress=False)
        res[name] = {"seconds": time.perf_counter() - t0, "registered": s.get("registered"),
                     "images": s.get("images"), "stage_times": s.get("stage_times")}
        print(name, json.dumps(res[name]), flush=True)
    return res


def e2e(args) -> dict:
    """`cider reconstruct` of the bundled example, seconds per stage (from its summaries)."""
    import shutil

    from cider_pipeline import depth, fuse, sfm

    out = Path(args.out_dir)
    if out.exists():
        shutil.rmtree(out)
    photos = REPO / "examples" / "templeSparseRing" / "images"
    t = {}
    t0 = time.perf_counter()
    s = sfm.main(photos, out, "default", progress=False)
    t["sfm"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    d = depth.main(out, "default", num_depths=args.num_depths, progress=False)
    t["depth"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    f = fuse.main(out, progress=False)
    t["fuse"] = time.perf_counter() - t0
    res = {"seconds": t, "total": sum(t.values()), "registered": s.get("registered"),
           "thp_mem_alloc": os.environ.get("THP_MEM_ALLOC_ENABLE"),
           "views_with_depth": d["computed"] + d["skipped"], "num_depths": d["num_depths"],
           "points": f["num_points"]}
    print(json.dumps(res, indent=1))
    return res


def train_rate(args) -> dict:
    """Training iterations per second (forward, loss, backward, RMSprop step) at a training
    preset's crop, D (its fixed D, or the mean of its depth choices), views and batch size, on
    random inputs (the data loader is not timed)."""
    import torch

    from cider_pipeline.model import CIDER, PRESETS, cider_loss
    from cider_pipeline.train.loop import confs

    c = confs[args.preset]
    D = c["num_depths"] if not c.get("depth_choices") else int(round(sum(c["depth_choices"]) / len(c["depth_choices"])))
    w, h = c["crop"]
    torch.manual_seed(0)
    model = CIDER(PRESETS["cider"]).train()
    opt = torch.optim.RMSprop(model.parameters(), lr=1e-3)
    images, K, R, t, dmin, dmax = synthetic_input(w, h, c["num_views"])
    B = c["batch_size"]
    images, K, R, t = (x.expand(B, *x.shape[1:]).contiguous() for x in (images, K, R, t))
    dmin, dmax = dmin.expand(B), dmax.expand(B)
    gt = torch.full((B, h // 4, w // 4), 3.0)
    times = []
    for i in range(args.iterations + 1):
        t0 = time.perf_counter()
        out = model(images, K, R, t, dmin, dmax, D)
        loss, _ = cider_loss(out["depths"], gt, gt > 0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i:  # the first is a warm-up
            times.append(time.perf_counter() - t0)
    res = {"preset": args.preset, "crop": [w, h], "num_depths": D, "batch_size": B, "views": c["num_views"],
           "seconds_per_iteration": sorted(times)[len(times) // 2], "all_seconds": times,
           "threads": torch.get_num_threads(),
           "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20}
    res["iterations_per_second"] = 1.0 / res["seconds_per_iteration"]
    print(json.dumps(res))
    return res


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("inference", help="network time / memory / FLOP rate per model, size and D")
    a.add_argument("--models", default=",".join(MODELS))
    a.add_argument("--sizes", default=",".join(SIZES), help="comma-separated WxH (multiples of 4)")
    a.add_argument("--depths", default=",".join(str(d) for d in DEPTHS))
    a.add_argument("--views", type=int, default=5)
    a.add_argument("--repeats", type=int, default=1)
    a.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    a.add_argument("--device", default="cpu")
    for flag, text in CHILD_SWITCHES.items():
        a.add_argument(flag, action="store_true", help=text)
    a.add_argument("--huge-pages", action="store_true",
                   help="run the children with THP_MEM_ALLOC_ENABLE=1 (PyTorch's transparent huge pages; faster "
                        "here in a fresh process, slower in a whole `cider depth` run: docs/BENCHMARKS.md)")
    a.add_argument("--depth-slab", type=int, default=None,
                   help="depth planes per slab of the streamed regularisation (0: not streamed; default: "
                        "the network's default_depth_slab)")
    a.add_argument("--fixed-mmap", action="store_true",
                   help="run the children with MALLOC_MMAP_THRESHOLD_=1048576 (glibc's threshold fixed at 1 MiB: "
                        "the same peak in every run; docs/BENCHMARKS.md)")
    a.add_argument("--out", default=None, help="JSON output path")
    c = sub.add_parser("_child")
    c.add_argument("--model")
    c.add_argument("--size")
    c.add_argument("--num-depths", type=int)
    c.add_argument("--views", type=int)
    c.add_argument("--repeats", type=int, default=1)
    c.add_argument("--threads", type=int, default=0)
    c.add_argument("--device", default="cpu")
    for flag in CHILD_SWITCHES:
        c.add_argument(flag, action="store_true")
    c.add_argument("--depth-slab", type=int, default=None)
    ph = sub.add_parser("phases", help="where one CIDER forward's time goes, stage by stage (in this process)")
    ph.add_argument("--size", default="1600x1200")
    ph.add_argument("--num-depths", type=int, default=192)
    ph.add_argument("--views", type=int, default=5)
    ph.add_argument("--repeats", type=int, default=2)
    ph.add_argument("--no-plane-convs", action="store_true", help=CHILD_SWITCHES["--no-plane-convs"])
    ph.add_argument("--out", default=None, help="JSON output path")
    cv = sub.add_parser("conv", help="one residual-block convolution: the compiled kernel against oneDNN")
    cv.add_argument("--size", default="1600x1200", help="input WxH; the layer runs at 1/4 of it")
    cv.add_argument("--planes", type=int, default=14)
    cv.add_argument("--cin", type=int, default=16)
    cv.add_argument("--cout", type=int, default=16)
    cv.add_argument("--repeats", type=int, default=3)
    cv.add_argument("--out", default=None, help="JSON output path")
    f = sub.add_parser("fusion", help="our fuser against pycolmap.stereo_fusion on one workspace "
                                      "(CIDER_FUSION_KERNEL=0 in the environment: our numpy path)")
    f.add_argument("workspace")
    f.add_argument("--gt", default=None, help="GT cameras for `cider eval cloud`")
    f.add_argument("--images", default=None)
    f.add_argument("--masks", default=None)
    f.add_argument("--preset", default="default",
                   help="our fusion preset; COLMAP gets its normal check where the preset has one, "
                        "else keeps its own (10 deg)")
    f.add_argument("--out-dir", default="bench/speed_fusion")
    f.add_argument("--repeats", type=int, default=3,
                   help="runs of each fuser, alternating; the fastest is reported (the first too)")
    f.add_argument("--out", default=None)
    s_ = sub.add_parser("sfm", help="SfM stage times")
    s_.add_argument("--sets", default="dtu_scan37,fountain-P11")
    s_.add_argument("--preset", default="default")
    s_.add_argument("--out-dir", default="bench/speed_sfm")
    s_.add_argument("--out", default=None)
    e = sub.add_parser("e2e", help="cider reconstruct of the bundled example, per stage")
    e.add_argument("--num-depths", type=int, default=None)
    e.add_argument("--out-dir", default="bench/speed_e2e")
    e.add_argument("--out", default=None)
    tr = sub.add_parser("train", help="training iterations per second at a training preset")
    tr.add_argument("--preset", default="paper", help="train/loop.py preset (paper = `cider train`'s default)")
    tr.add_argument("--iterations", type=int, default=3)
    tr.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.cmd == "_child":
        print(json.dumps(child(args)))
        return
    if args.cmd == "inference":
        res = inference(args)
        print_inference(res)
    elif args.cmd == "phases":
        res = phases(args)
    elif args.cmd == "conv":
        res = conv_layer(args)
    elif args.cmd == "fusion":
        res = fusion(args)
    elif args.cmd == "sfm":
        res = sfm_stages(args)
    elif args.cmd == "e2e":
        res = e2e(args)
    elif args.cmd == "train":
        res = train_rate(args)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
