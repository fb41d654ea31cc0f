"""Reproducer: Dr.Jit's thread-pool resize that never returns (issue 26, ``docs/threads.md``).

Each child process runs one of these loops for ``--seconds`` and reports its iteration count every few
iterations; the parent counts a **hang** when a child reports nothing for ``--stall`` seconds (its stack is
then printed with gdb where gdb is installed, and the child is killed):

* ``bare``: ``dr.set_thread_count(P)`` (``--pool``, default 2), a random pause of up to 200 µs (the time a new
  worker needs to start
  and park), ``dr.set_thread_count(1)``: the resize alone;
* ``pattern``: the scorer's per-launch pattern before the fix (``render.compare.serial_count``): a kernel on
  the pool, ``sync_thread``, ``set_thread_count(1)``, a short reduction, ``set_thread_count(pool)``;
* ``fixed``: the same kernels with the pool sized once at start-up (:func:`render.threads.configure`), no
  resize per launch.

``--busy K`` busy processes run beside them (default: cores + 1), every other one in a process session of its
own (``setsid``), as other users' work is scheduled. Prints one JSON line: children, hangs, iterations,
resizes per hang. Run: ``.venv/bin/python bench/hang_repro.py --mode bare --children 6 --seconds 20``.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CHILD = r"""
import os, random, sys, time
mode, secs, pool = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
if mode == "fixed":
    from render.threads import configure
    configure(pool)
import drjit as dr
from drjit.llvm import UInt32
rng = random.Random(os.getpid())
x = dr.arange(UInt32, 4096)
print(0, flush=True)
t0, n = time.time(), 0
while time.time() - t0 < secs:
    if mode == "bare":
        dr.set_thread_count(pool)
        end = time.perf_counter() + rng.random() * 200e-6
        while time.perf_counter() < end:
            pass
        dr.set_thread_count(1)
    else:
        y = x * 3 + n
        dr.eval(y)
        dr.sync_thread()
        if mode == "pattern":
            dr.set_thread_count(1)
        z = dr.sum(y)
        z.numpy()
        if mode == "pattern":
            dr.set_thread_count(pool)
    n += 1
    if n % 16 == 0:
        print(n, flush=True)
print("done", n, flush=True)
"""


def busy(k: int) -> list[subprocess.Popen]:
    """``k`` busy-looping processes, every other one in its own session."""
    code = "while True: pass"
    return [subprocess.Popen([sys.executable, "-c", code], start_new_session=bool(i % 2),
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for i in range(k)]


def stack(pid: int) -> str:
    """Every thread's native stack (gdb), or a note."""
    gdb = shutil.which("gdb")
    if gdb is None:
        return "(no gdb)"
    r = subprocess.run([gdb, "-p", str(pid), "-batch", "-ex", "thread apply all bt 12"], capture_output=True,
                       text=True, timeout=120)
    return "\n".join(line for line in r.stdout.splitlines() if line.startswith(("#", "Thread")))


def run_child(mode: str, seconds: float, stall: float, show_stack: bool, pool: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-c", CHILD, mode, str(seconds), str(pool)], stdout=subprocess.PIPE, env=env)
    fd = p.stdout.fileno()  # type: ignore[union-attr]
    last, n, buf, t0 = time.monotonic(), 0, "", time.monotonic()
    while True:
        ready, _, _ = select.select([fd], [], [], 0.2)
        chunk = os.read(fd, 65536).decode() if ready else ""
        if chunk:
            buf += chunk
            last = time.monotonic()
            *lines, buf = buf.split("\n")
            for line in lines:
                parts = line.split()
                if parts and parts[-1].isdigit():
                    n = int(parts[-1])
        if p.poll() is not None:
            return {"hang": False, "iterations": n, "rc": p.returncode, "s": round(time.monotonic() - t0, 1)}
        if time.monotonic() - last > stall:
            st = stack(p.pid) if show_stack else ""
            p.kill()
            p.wait()
            return {"hang": True, "iterations": n, "stack": st, "s": round(time.monotonic() - t0, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mode", choices=("bare", "pattern", "fixed"), default="bare")
    ap.add_argument("--children", type=int, default=6, help="child processes, one after another")
    ap.add_argument("--seconds", type=float, default=20.0, help="each child's loop time")
    ap.add_argument("--stall", type=float, default=60.0, help="seconds without progress that count as a hang")
    ap.add_argument("--pool", type=int, default=2, help="the pool size the loops resize to (and back from 1)")
    ap.add_argument("--busy", type=int, default=(os.cpu_count() or 1) + 1)
    ap.add_argument("--stack", action="store_true", help="print the first hung child's stacks (gdb)")
    args = ap.parse_args()
    hogs = busy(args.busy)
    results = []
    try:
        for _ in range(args.children):
            r = run_child(args.mode, args.seconds, args.stall, args.stack and not any(x["hang"] for x in results),
                          args.pool)
            results.append(r)
            if r.get("stack"):
                print(r["stack"], file=sys.stderr)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    hangs = sum(r["hang"] for r in results)
    its = sum(r["iterations"] for r in results)
    resizes = 2 * its if args.mode != "fixed" else 0
    print(json.dumps({"mode": args.mode, "pool": args.pool, "children": len(results), "hangs": hangs, "iterations": its,
                      "resizes": resizes, "busy": args.busy,
                      "resizes_per_hang": round(resizes / hangs) if hangs else None,
                      "runs": [{k: v for k, v in r.items() if k != "stack"} for r in results]}))


if __name__ == "__main__":
    main()
