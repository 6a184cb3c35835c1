"""Interrupt the stages at random moments and check that nothing crashes and nothing is lost.

Each try copies a starting workspace, starts one stage (``cider sfm``, ``depth`` or ``fuse``) in
a subprocess, sends it SIGINT, SIGTERM or SIGKILL after a random delay within the stage's
uninterrupted run time (so loading, the kernels, writing, SfM's threads and fusion are all
hit), then checks:

* the exit: 130 after SIGINT / SIGTERM (or 0 when the stage had finished), killed after
  SIGKILL; anything else (a segmentation fault, a traceback) is a **crash**, except a signal
  that lands in the interpreter's own start-up, before cider's entry point runs (counted apart);
* after SIGINT / SIGTERM: the lock released and no temporary file left;
* a rerun of the same command exits 0, and its outputs are the same bytes as an
  uninterrupted run's (depth maps, confidence, colours and ``fused.ply``; for SfM, whose
  mapper is not bit-reproducible across threads, ``cider check`` must find the workspace intact
  and its views must load).

    python benchmarks/interrupts.py --tries 200 --json bench/interrupts.json

The result (tries, crashes, files lost, per stage and signal) is printed as a table and
written as JSON; docs/RELIABILITY.md quotes it.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "templeSparseRing" / "images"
CIDER = [sys.executable, "-c", "from cli.entry import main; main()"]
TEMP = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp")
DEPTH_ARGS = ["--max-size", "160", "--num-depths", "16", "--num-views", "3"]
SIGNALS = {"INT": signal.SIGINT, "TERM": signal.SIGTERM, "KILL": signal.SIGKILL}


def cider(*args, check=True, **kw):
    p = subprocess.run([*CIDER, *map(str, args)], capture_output=True, text=True, **kw)
    if check and p.returncode != 0:
        raise SystemExit(f"cider {' '.join(map(str, args))} failed ({p.returncode}):\n{p.stderr[-2000:]}")
    return p


def outputs(root: Path) -> dict[str, bytes]:
    """The bytes that must be the same after any interruption and rerun."""
    out = {}
    for p in sorted((root / "depth").glob("*")) if (root / "depth").is_dir() else []:
        if p.suffix in (".pfm", ".png", ".txt") and not p.name.startswith("."):
            out[f"depth/{p.name}"] = p.read_bytes()
    if (root / "fused.ply").exists():
        out["fused.ply"] = (root / "fused.ply").read_bytes()
    return out


def temporaries(root: Path) -> list[str]:
    found = []
    for folder, dirs, files in os.walk(root):
        found += [os.path.join(folder, f) for f in files if TEMP.match(f)]
        found += [os.path.join(folder, d) for d in dirs if d.startswith((".run-", ".staging-", ".old-"))]
    return found


def prepare(base: Path, photos: int) -> dict:
    """The starting states and the reference outputs, with each stage's uninterrupted time."""
    src = base / "photos"
    src.mkdir(parents=True)
    for p in sorted(EXAMPLE.iterdir())[:photos]:
        shutil.copy(p, src / p.name)
    times = {}
    t = time.perf_counter()
    cider("sfm", src, base / "after_sfm", "--sfm-preset", "fast")
    times["sfm"] = time.perf_counter() - t
    shutil.copytree(base / "after_sfm", base / "after_depth")
    t = time.perf_counter()
    cider("depth", base / "after_depth", *DEPTH_ARGS)
    times["depth"] = time.perf_counter() - t
    shutil.copytree(base / "after_depth", base / "reference")
    t = time.perf_counter()
    cider("fuse", base / "reference")
    times["fuse"] = time.perf_counter() - t
    return {"photos": src, "times": times, "reference": outputs(base / "reference")}


def one_try(base: Path, state: dict, stage: str, sig: str, delay: float, work: Path) -> dict:
    if work.exists():
        shutil.rmtree(work)
    if stage == "sfm":
        start, cmd = None, ["sfm", state["photos"], work, "--sfm-preset", "fast"]
    elif stage == "depth":
        start, cmd = base / "after_sfm", ["depth", work, *DEPTH_ARGS]
    else:
        start, cmd = base / "after_depth", ["fuse", work]
    if start is not None:
        shutil.copytree(start, work)
    # faulthandler: a crash prints every thread's Python stack (kept in the result)
    p = subprocess.Popen([*CIDER, *map(str, cmd)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONFAULTHANDLER": "1"})
    time.sleep(delay)
    finished_first = p.poll() is not None
    if not finished_first:
        p.send_signal(SIGNALS[sig])
    _, err = p.communicate(timeout=600)
    code = p.returncode
    expected = {0} | ({-signal.SIGKILL} if sig == "KILL" else {130})
    # a signal in the interpreter's own start-up (site, the editable install's finder), before
    # cider's entry point has run and set its handlers: Python's default reply, not cider's
    # (a traceback through <frozen site>, or killed by the signal with nothing printed: Python had
    # not yet installed even its own SIGINT handler)
    startup = code not in expected and "cli/entry.py" not in err and (
        "<frozen site>" in err or (code in (-signal.SIGINT, -signal.SIGTERM) and not err.strip()))
    r = {"stage": stage, "signal": sig, "delay_s": round(delay, 3), "exit": code,
         "crash": code not in expected and not startup, "startup": startup, "finished_first": finished_first}
    if r["crash"]:
        r["stderr"] = err[-1500:]
    if sig != "KILL":
        r["lock_left"] = (work / ".cider.lock").exists()
        r["temporaries"] = temporaries(work)
    rerun = cider(*cmd, check=False)
    r["rerun_exit"] = rerun.returncode
    if rerun.returncode != 0:
        r["rerun_stderr"] = rerun.stderr[-1500:]
    if stage == "sfm":
        ok = cider("check", work, check=False).returncode == 0 and subprocess.run(
            [sys.executable, "-c", f"from cider_pipeline.workspace import load_views; load_views({str(work)!r})"],
            capture_output=True).returncode == 0
        r["lost"] = [] if ok else ["sfm workspace not usable"]
    else:
        got = outputs(work)
        want = {k: v for k, v in state["reference"].items() if stage == "fuse" or k != "fused.ply"}
        r["lost"] = sorted(k for k in want if got.get(k) != want[k])
    r["ok"] = (not r["crash"] and r["rerun_exit"] == 0 and not r["lost"]
               and not r.get("lock_left") and not r.get("temporaries"))
    return r


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tries", type=int, default=200)
    ap.add_argument("--stages", default="sfm,depth,fuse")
    ap.add_argument("--photos", type=int, default=5, help="photos of the bundled example to use")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    stages = args.stages.split(",")
    with tempfile.TemporaryDirectory(prefix="cider-interrupts-") as tmp:
        base = Path(tmp)
        state = prepare(base, args.photos)
        print("uninterrupted:", ", ".join(f"{k} {v:.1f} s" for k, v in state["times"].items()), flush=True)
        results = []
        for i in range(args.tries):
            stage = stages[i % len(stages)]
            sig = rng.choice(list(SIGNALS))
            delay = rng.uniform(0.0, 0.9 * state["times"][stage])  # within the run, not after it
            r = one_try(base, state, stage, sig, delay, base / "work")
            results.append(r)
            print(f"{i + 1:4d} {stage:5s} {sig:4s} at {delay:6.2f} s: exit {r['exit']}, "
                  f"{'ok' if r['ok'] else 'FAILED ' + json.dumps({k: r[k] for k in r if k not in ('stage',)})}",
                  flush=True)
    table = {}
    for r in results:
        row = table.setdefault((r["stage"], r["signal"]), {"tries": 0, "crashes": 0, "lost": 0, "failed": 0,
                                                           "finished_first": 0, "startup": 0})
        row["startup"] += r["startup"]
        row["tries"] += 1
        row["crashes"] += r["crash"]
        row["lost"] += len(r["lost"])
        row["failed"] += not r["ok"]
        row["finished_first"] += r["finished_first"]
    print("\n| stage | signal | tries | crashes | files lost | other failures | finished before the signal "
          "| in Python's start-up |")
    print("|---|---|---|---|---|---|---|---|")
    for (stage, sig), row in sorted(table.items()):
        print(f"| {stage} | {sig} | {row['tries']} | {row['crashes']} | {row['lost']} | "
              f"{row['failed'] - row['crashes']} | {row['finished_first']} | {row['startup']} |")
    total = {"tries": len(results), "crashes": sum(r["crash"] for r in results),
             "lost": sum(len(r["lost"]) for r in results), "failed": sum(not r["ok"] for r in results),
             "startup": sum(r["startup"] for r in results)}
    print(f"\ntotal: {total['tries']} tries, {total['crashes']} crashes, {total['lost']} files lost, "
          f"{total['failed']} failed; {total['startup']} landed in Python's own start-up")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"times": state["times"], "total": total, "tries": results}, indent=1))
    return 1 if total["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
