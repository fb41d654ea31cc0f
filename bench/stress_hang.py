"""Stress bench: the localization and rendering paths, run again and again beside busy processes (issue 26).

Paths (``--paths``, all by default), each a fresh ``citygeo`` process as a user runs it, on tiny inputs built
once into ``--work`` from the embedded Berlin sample (an AOI, a 96-view dataset, a one-epoch run, 8 query
views; a two-tile index and 12 query views with a simulated GPS fix):

* ``aoi``: ``citygeo locate RUN QUERIES`` (default search), ``aoi-fast``: the same with ``--search fast``;
* ``index-prior``: ``citygeo locate INDEX QUERIES`` (the queries' GPS fix), ``index-anywhere``: with ``--no-prior``;
* ``render``: ``citygeo render AOI --poses POSES``;
* ``scorer``: the scorer's own loop (:meth:`render.compare.HypothesisScorer.score_many`, ``--scorer-rounds``).

``--busy K`` busy processes (default cores + 2: they outnumber the cores) run all the while, every other one in
a process session of its own (``setsid``), as other users' work is scheduled. The bench watches each child's CPU
time (its threads', from ``/proc``) and counts a **hang** when it stops growing for ``--stall`` seconds (the
child's stacks are then printed with gdb where installed, and it is killed). Bounded by ``--rounds`` (runs of
each path) and ``--minutes``. Prints one JSON object: per path and in all, runs, hangs, the longest run.

Run: ``.venv/bin/python bench/stress_hang.py --rounds 6`` (``make stress``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SAMPLE = ROOT / "citygeo" / "samples" / "berlin_lod2_3910_5817.gml.gz"
CENTER_XY = "391490,5817850"  # the test suite's small Berlin AOI (citygeo.settings.SAMPLE_CENTER_XY)
INDEX_FLAGS = ["--bbox", "391400,5817800,391500,5817850", "--tile", "50", "--margin", "60", "--preset", "demo",
               "--step", "10", "--size", "40x30", "--steps", "12", "--calibration", "10"]
PATHS = ("aoi", "aoi-fast", "index-prior", "index-anywhere", "render", "scorer")

SCORER = r"""
import sys
import numpy as np
from citygeo.bundle import read_bundle
from citygeo.queries import free_space_poses
from render.camera import Camera, CameraPoses
from render.compare import HypothesisScorer
from render.scene import CityScene
from render.variant import setup_variant
setup_variant(None)
b = read_bundle(sys.argv[1])
scorer = HypothesisScorer(CityScene(b.mesh()), Camera(40, 30, 60.0))
truths = free_space_poses(b, 4, seed=0)[["x", "y", "yaw_deg", "pitch_deg", "z"]].to_numpy()
qe, qf = scorer.render(CameraPoses.from_array(truths, b.origin))
queries = [scorer.prepare(qe[i], qf[i]) for i in range(len(truths))]
rng = np.random.default_rng(0)
for _ in range(int(sys.argv[2])):
    items = [(q, CameraPoses.from_array(t + rng.normal(0, 1, (int(rng.integers(8, 200)), 5)) * [3, 3, 10, 3, 0],
                                        b.origin)) for t, q in zip(truths, queries)]
    scorer.score_many(items)
"""


def cli(*argv: object) -> list[str]:
    return [sys.executable, "-m", "pipeline", *(str(a) for a in argv), "-q"]


def setup(work: Path) -> dict[str, Path]:
    """The tiny inputs (built once; a rerun reuses them)."""
    w = {k: work / k for k in ("aoi", "D", "R", "q.parquet", "Q", "index", "iq.parquet", "IQ")}
    steps = [
        (w["aoi"] / "aoi.json", cli("aoi", SAMPLE, "-o", w["aoi"], "--center-xy", CENTER_XY, "--size", "40",
                                    "--preset", "demo", "--step", "10", "--yaw-step", "30", "--pitch", "0:12:6")),
        (w["D"] / "render.json", cli("render", w["aoi"], "-o", w["D"], "--size", "40x30", "--limit", "96")),
        (w["R"] / "metrics.json", cli("train", w["D"], "-o", w["R"], "--task", "A", "--input", "edges+faces",
                                      "--epochs", "1", "--threads", "1", "--monitor-views", "0",
                                      "--batch-size", "32")),
        (w["q.parquet"], cli("queries", w["aoi"], "-o", w["q.parquet"], "--n", "8", "--seed", "1")),
        (w["Q"] / "render.json", cli("render", w["aoi"], "--poses", w["q.parquet"], "-o", w["Q"], "--size",
                                     "40x30")),
        (w["index"] / "index.json", cli("index", SAMPLE, "-o", w["index"], *INDEX_FLAGS)),
        (w["iq.parquet"], cli("queries", w["index"], "-o", w["iq.parquet"], "--n", "12", "--seed", "5",
                              "--gps-error", "20")),
        (w["IQ"] / "render.json", cli("render", w["index"], "--poses", w["iq.parquet"], "-o", w["IQ"])),
    ]
    for done, argv in steps:
        if not done.exists():
            print("setup:", " ".join(argv[3:]), file=sys.stderr, flush=True)
            subprocess.run(argv, check=True, cwd=ROOT)
    return w


def command(path: str, w: dict[str, Path], out: Path, scorer_rounds: int) -> list[str]:
    if path == "aoi":
        return cli("locate", w["R"], w["Q"], "-o", out)
    if path == "aoi-fast":
        return cli("locate", w["R"], w["Q"], "-o", out, "--search", "fast")
    if path == "index-prior":
        return cli("locate", w["index"], w["IQ"], "-o", out)
    if path == "index-anywhere":
        return cli("locate", w["index"], w["IQ"], "-o", out, "--no-prior")
    if path == "render":
        return cli("render", w["aoi"], "--poses", w["q.parquet"], "-o", out, "--size", "40x30", "--no-resume")
    return [sys.executable, "-c", SCORER, str(w["aoi"]), str(scorer_rounds)]


def cpu_ticks(pid: int) -> int:
    """User + system clock ticks of a process, all its threads (0 once it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12])
    except (OSError, IndexError, ValueError):
        return 0


def stack(pid: int) -> str:
    gdb = shutil.which("gdb")
    if gdb is None:
        return "(no gdb: install it for the hung child's stacks)"
    r = subprocess.run([gdb, "-p", str(pid), "-batch", "-ex", "thread apply all bt 12"], capture_output=True,
                       text=True, timeout=120)
    return "\n".join(line for line in r.stdout.splitlines() if line.startswith(("#", "Thread")))


def run_one(argv: list[str], stall: float, env: dict[str, str]) -> dict:
    t0 = time.monotonic()
    p = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    last_ticks, last_change = -1, time.monotonic()
    while p.poll() is None:
        ticks = cpu_ticks(p.pid)
        now = time.monotonic()
        if ticks != last_ticks:
            last_ticks, last_change = ticks, now
        elif now - last_change > stall:
            st = stack(p.pid)
            p.kill()
            p.wait()
            return {"hang": True, "seconds": round(now - t0, 1), "stack": st}
        time.sleep(1.0)
    err = p.stderr.read().decode(errors="replace")[-2000:] if p.stderr else ""  # type: ignore[union-attr]
    return {"hang": False, "seconds": round(time.monotonic() - t0, 1), "rc": p.returncode,
            **({"stderr": err} if p.returncode else {})}


def busy(k: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=bool(i % 2),
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for i in range(k)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paths", default=",".join(PATHS), help="comma-separated: " + ", ".join(PATHS))
    ap.add_argument("--rounds", type=int, default=6, help="runs of each path")
    ap.add_argument("--minutes", type=float, default=60.0, help="stop starting runs after this long")
    ap.add_argument("--stall", type=float, default=90.0, help="seconds of flat CPU time that count as a hang")
    ap.add_argument("--busy", type=int, default=(os.cpu_count() or 1) + 2)
    ap.add_argument("--scorer-rounds", type=int, default=200)
    ap.add_argument("--work", type=Path, default=ROOT / "bench" / "out" / "stress")
    args = ap.parse_args()
    paths = [p for p in args.paths.split(",") if p]
    bad = [p for p in paths if p not in PATHS]
    if bad:
        sys.exit(f"stress_hang: unknown path {bad[0]!r}; use {', '.join(PATHS)}")
    args.work.mkdir(parents=True, exist_ok=True)
    w = setup(args.work)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    hogs = busy(args.busy)
    t_end = time.monotonic() + 60 * args.minutes
    per: dict[str, list[dict]] = {p: [] for p in paths}
    try:
        for r in range(args.rounds):
            for p in paths:
                if time.monotonic() > t_end:
                    break
                res = run_one(command(p, w, args.work / "runs" / f"{p}-{r}", args.scorer_rounds), args.stall, env)
                per[p].append(res)
                print(json.dumps({"path": p, "round": r, **{k: v for k, v in res.items() if k != "stack"}}),
                      file=sys.stderr, flush=True)
                if res.get("stack"):
                    print(res["stack"], file=sys.stderr, flush=True)
            shutil.rmtree(args.work / "runs", ignore_errors=True)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    every = [x for rs in per.values() for x in rs]
    summary = {p: {"runs": len(rs), "hangs": sum(x["hang"] for x in rs), "failed": sum(x.get("rc", 0) != 0
                                                                                       for x in rs),
                   "longest_s": max((x["seconds"] for x in rs), default=0.0)} for p, rs in per.items()}
    print(json.dumps({"runs": len(every), "hangs": sum(x["hang"] for x in every),
                      "failed": sum(x.get("rc", 0) != 0 for x in every),
                      "longest_s": max((x["seconds"] for x in every), default=0.0), "busy": args.busy,
                      "stall_s": args.stall, "paths": summary}))


if __name__ == "__main__":
    main()
