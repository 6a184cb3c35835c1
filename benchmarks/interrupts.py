"""Interrupt the stages at random moments and check that nothing crashes and nothing is lost.

Each try copies a starting workspace, starts one stage (``cider sfm``, ``adapt``, ``depth``,
``fuse``, ``mesh`` or ``report``) in a subprocess, sends it SIGINT, SIGTERM or SIGKILL after a
random delay within the stage's uninterrupted run time (so loading, the kernels, training steps,
writing, SfM's threads, fusion, Poisson and the report's drawing are all hit), then checks:

* the exit: 130 after SIGINT / SIGTERM (or 0 when the stage had finished), killed after
  SIGKILL; anything else (a segmentation fault, a traceback) is a **crash**, except a signal
  that lands in the interpreter's own start-up, before cider's entry point runs (counted apart);
* after SIGINT / SIGTERM: the lock released and no temporary file left;
* a rerun of the same command exits 0, and its outputs are the same bytes as an
  uninterrupted run's (depth maps, confidence, colours, ``fused.ply``, ``mesh.ply``, the adapted
  weights ``adapt/cider.pt``; for SfM, whose mapper is not bit-reproducible across threads,
  ``cider check`` must find the workspace intact and its views must load; the report, which
  carries the time it was written, must be a whole page and ``cider check`` must find it intact).

    python benchmarks/interrupts.py --tries 200 --tries-of adapt=10 --json bench/interrupts.json

The result (tries, crashes, files lost, per stage and signal) is printed as a table and
written as JSON; docs/RELIABILITY.md quotes it.  A try counts as "in the running stage" when the
workspace lock was held as the signal went out (the stage past its imports, at its work); the
others landed in the imports and start-up, which must survive a signal just as well.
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
# a short adaptation (its validations, and the state saved with them, come at the end)
ADAPT_ARGS = ["--preset", "fast", "--iterations", "8", "--num-depths", "8", "--crop", "64", "64"]
FUSE_ARGS = ["--min-views", "2"]  # enough points (a few hundred) for the mesh
MESH_ARGS = ["--mesh-preset", "fast"]
STAGES = ("sfm", "adapt", "depth", "fuse", "mesh", "report")
#: each stage: (the state it starts from, its command after the workspace); sfm starts from the photos
RUNS = {"adapt": ("after_sfm", ["adapt", *ADAPT_ARGS]), "depth": ("after_sfm", ["depth", *DEPTH_ARGS]),
        "fuse": ("after_depth", ["fuse", *FUSE_ARGS]), "mesh": ("after_fuse", ["mesh", *MESH_ARGS]),
        "report": ("after_mesh", ["report"])}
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
    for name in ("fused.ply", "mesh.ply", "adapt/cider.pt"):
        if (root / name).exists():
            out[name] = (root / name).read_bytes()
    return out


def temporaries(root: Path) -> list[str]:
    found = []
    for folder, dirs, files in os.walk(root):
        found += [os.path.join(folder, f) for f in files if TEMP.match(f)]
        found += [os.path.join(folder, d) for d in dirs if d.startswith((".run-", ".staging-", ".old-"))]
    return found


def prepare(base: Path, photos: int) -> dict:
    """The starting states, each stage's uninterrupted time, and the outputs each stage leaves
    (``reference[stage]``: what the workspace holds after it).  Every run happens at ``base /
    "work"``, where the tries run: the adapted weights name the workspace they came from."""
    src = base / "photos"
    src.mkdir(parents=True)
    for p in sorted(EXAMPLE.iterdir())[:photos]:
        shutil.copy(p, src / p.name)
    work = base / "work"
    times, reference = {}, {}

    def timed(stage, args, keep_as):
        t = time.perf_counter()
        cider(*args)
        times[stage] = time.perf_counter() - t
        reference[stage] = outputs(work)
        shutil.copytree(work, base / keep_as)

    timed("sfm", ["sfm", src, work, "--sfm-preset", "fast"], "after_sfm")
    for stage in ("depth", "fuse", "mesh", "report"):
        start, cmd = RUNS[stage]
        timed(stage, [cmd[0], work, *cmd[1:]], f"after_{stage}")
    shutil.rmtree(work)
    shutil.copytree(base / RUNS["adapt"][0], work)
    timed("adapt", ["adapt", work, *ADAPT_ARGS], "after_adapt")
    shutil.rmtree(work)
    return {"photos": src, "times": times, "reference": reference}


def one_try(base: Path, state: dict, stage: str, sig: str, delay: float, work: Path) -> dict:
    if work.exists():
        shutil.rmtree(work)
    if stage == "sfm":
        cmd = ["sfm", state["photos"], work, "--sfm-preset", "fast"]
    else:
        start, args = RUNS[stage]
        cmd = [args[0], work, *args[1:]]
        shutil.copytree(base / start, work)
    # faulthandler: a crash prints every thread's Python stack (kept in the result)
    p = subprocess.Popen([*CIDER, *map(str, cmd)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONFAULTHANDLER": "1"})
    time.sleep(delay)
    finished_first = p.poll() is not None
    in_stage = (work / ".cider.lock").exists()  # the stage holds the workspace: past loading, at work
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
         "crash": code not in expected and not startup, "startup": startup, "finished_first": finished_first,
         "in_stage": in_stage and not finished_first}
    if r["crash"]:
        r["stderr"] = err[-1500:]
    if sig != "KILL":
        r["lock_left"] = (work / ".cider.lock").exists()
        r["temporaries"] = temporaries(work)
    rerun = cider(*cmd, check=False)
    r["rerun_exit"] = rerun.returncode
    if rerun.returncode != 0:
        r["rerun_stderr"] = rerun.stderr[-1500:]
    intact = cider("check", work, check=False).returncode == 0
    if stage == "sfm":
        ok = intact and subprocess.run(
            [sys.executable, "-c", f"from cider_pipeline.workspace import load_views; load_views({str(work)!r})"],
            capture_output=True).returncode == 0
        r["lost"] = [] if ok else ["sfm workspace not usable"]
    else:
        got, want = outputs(work), state["reference"][stage]
        r["lost"] = sorted(k for k in set(want) | set(got) if got.get(k) != want.get(k))
        if not intact:
            r["lost"].append("cider check: damaged")
        if stage == "report" and not (work / "report.html").read_text().endswith("</html>\n"):
            r["lost"].append("report.html")
    r["ok"] = (not r["crash"] and r["rerun_exit"] == 0 and not r["lost"]
               and not r.get("lock_left") and not r.get("temporaries"))
    return r


def plan(stages: list[str], tries: int, fixed: dict[str, str]) -> list[str]:
    """The stage of each try: the ``fixed`` ones ``{stage: tries}`` spread evenly through the
    run, the other stages taking turns in the rest."""
    fixed = {s: int(n) for s, n in fixed.items() if s in stages}
    others = [s for s in stages if s not in fixed] or list(fixed)
    schedule = [others[i % len(others)] for i in range(tries - sum(fixed.values()))]
    for stage, n in fixed.items():
        for k in range(n):
            schedule.insert(min(len(schedule), round((k + 0.5) * (len(schedule) + 1) / n)), stage)
    return schedule


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tries", type=int, default=200)
    ap.add_argument("--stages", default=",".join(STAGES))
    ap.add_argument("--tries-of", action="append", default=[], metavar="STAGE=N",
                    help="exactly N of the tries for STAGE, spread evenly among the others (a slow stage: adapt)")
    ap.add_argument("--photos", type=int, default=5, help="photos of the bundled example to use")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    stages = args.stages.split(",")
    schedule = plan(stages, args.tries, dict(t.split("=") for t in args.tries_of))
    with tempfile.TemporaryDirectory(prefix="cider-interrupts-") as tmp:
        base = Path(tmp)
        state = prepare(base, args.photos)
        print("uninterrupted:", ", ".join(f"{k} {v:.1f} s" for k, v in state["times"].items()), flush=True)
        results = []
        for i, stage in enumerate(schedule):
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
                                                           "finished_first": 0, "startup": 0, "in_stage": 0})
        row["startup"] += r["startup"]
        row["in_stage"] += r["in_stage"]
        row["tries"] += 1
        row["crashes"] += r["crash"]
        row["lost"] += len(r["lost"])
        row["failed"] += not r["ok"]
        row["finished_first"] += r["finished_first"]
    print("\n| stage | signal | tries | in the running stage | crashes | files lost | other failures "
          "| finished before the signal | in Python's start-up |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (stage, sig), row in sorted(table.items(), key=lambda kv: (STAGES.index(kv[0][0]), kv[0][1])):
        print(f"| {stage} | {sig} | {row['tries']} | {row['in_stage']} | {row['crashes']} | {row['lost']} | "
              f"{row['failed'] - row['crashes']} | {row['finished_first']} | {row['startup']} |")
    total = {"tries": len(results), "crashes": sum(r["crash"] for r in results),
             "lost": sum(len(r["lost"]) for r in results), "failed": sum(not r["ok"] for r in results),
             "startup": sum(r["startup"] for r in results), "in_stage": sum(r["in_stage"] for r in results),
             "finished_first": sum(r["finished_first"] for r in results)}
    print(f"\ntotal: {total['tries']} tries, {total['in_stage']} in the running stage (its lock held), "
          f"{total['crashes']} crashes, {total['lost']} files lost, {total['failed']} failed; "
          f"{total['finished_first']} finished first, {total['startup']} landed in Python's own start-up")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"times": state["times"], "total": total, "tries": results}, indent=1))
    return 1 if total["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
