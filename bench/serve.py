"""Benchmark: ``citygeo serve`` under load, over loopback only.

Starts ``citygeo serve MAP --workers N --threads T --queue Q`` on 127.0.0.1 (a free port), waits for
``/health``, then:

(a) **Latency and throughput** at ``--clients`` concurrent clients (default 1, 4, 16), each sending label
    maps made from the views of ``--queries`` (a query dataset rendered over MAP: sky where the depth is
    the sky value, building where the faces are, road elsewhere) one after the other, ``--per-client``
    requests each (at least ``--min-requests`` in all), with and without each view's GPS fix
    (``gps_x, gps_y, gps_radius_m``) as the prior. Reported: p50 / p95 latency from the request to the answer,
    requests per second, the 503 count (clients honour ``Retry-After``).
(b) **Memory** over ``--memory`` requests (default 500) from 4 clients: the resident memory of the server
    and its workers (``/proc``) after a warm-up of 50 and at the end; the growth in percent.

Run: ``.venv/bin/python bench/serve.py --map INDEX --queries Q [--workers 2] [--threads 1]``. Prints one
JSON object and a Markdown table (``docs/serving.md``); writes ``bench/out/serve.json``.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def label_maps(queries: Path, n: int) -> list[tuple[bytes, dict[str, str]]]:
    """PNG label maps (Cityscapes ids, twice the view's size) of up to ``n`` valid views, with their GPS priors."""
    from PIL import Image

    from render.store import open_dataset

    ds = open_dataset(queries)
    rows = ds.poses[ds.poses["valid"].astype(bool) & (ds.poses["view"] >= 0)].head(n)
    out = []
    for r in rows.itertuples():
        v = np.array([int(r.view)])
        faces, depth = ds.read("faces", v)[0], ds.read("depth", v)[0]
        lab = np.full(faces.shape, 7, np.uint8)
        lab[depth >= 65535] = 23
        lab[faces > 0] = 11
        buf = io.BytesIO()
        Image.fromarray(np.kron(lab, np.ones((2, 2), np.uint8))).save(buf, format="PNG")
        prior = {}
        if hasattr(r, "gps_x") and np.isfinite(getattr(r, "gps_x", np.nan)):
            prior = {"x": repr(float(r.gps_x)), "y": repr(float(r.gps_y)), "radius_m": repr(float(r.gps_radius_m))}
        out.append((buf.getvalue(), prior))
    if not out:
        raise SystemExit(f"{queries}: no valid views")
    return out


def tree_rss_mb(pid: int) -> float:
    """Resident memory (MB) of a process and its descendants, from /proc."""
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d.name))
    todo, total = [pid], 0
    while todo:
        p = todo.pop()
        todo.extend(kids.get(p, []))
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except OSError:
            pass
    return total / 1024


def run_clients(url: str, maps: list, clients: int, per_client: int, prior: bool) -> dict:
    import httpx

    lat: list[float] = []
    busy = [0]
    errors: list[str] = []
    lock = threading.Lock()

    def client(k: int) -> None:
        with httpx.Client(timeout=600) as c:
            for i in range(per_client):
                png, gps = maps[(k * per_client + i) % len(maps)]
                data = {"label_set": "cityscapes", **(gps if prior else {})}
                t0 = time.perf_counter()
                while True:
                    r = c.post(url + "/locate", files={"labels": ("l.png", png, "image/png")}, data=data)
                    if r.status_code != 503:
                        break
                    with lock:
                        busy[0] += 1
                    time.sleep(float(r.headers.get("retry-after", "1")))
                dt = time.perf_counter() - t0
                with lock:
                    if r.status_code == 200:
                        lat.append(dt)
                    else:
                        errors.append(r.text[:200])

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    a = np.array(lat) if lat else np.array([np.nan])
    return {"clients": clients, "prior": prior, "requests": len(lat), "p50_s": round(float(np.percentile(a, 50)), 3),
            "p95_s": round(float(np.percentile(a, 95)), 3), "throughput_rps": round(len(lat) / wall, 3),
            "busy_503": busy[0], "errors": errors[:3]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", required=True, type=Path, help="an index or a training run folder")
    ap.add_argument("--queries", required=True, type=Path, help="a query dataset rendered over the map")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--queue", type=int, default=32)
    ap.add_argument("--search", default=None)
    ap.add_argument("--clients", default="1,4,16")
    ap.add_argument("--per-client", type=int, default=4)
    ap.add_argument("--min-requests", type=int, default=8)
    ap.add_argument("--memory", type=int, default=500, help="requests of the memory run (0: none)")
    ap.add_argument("-o", "--output", type=Path, default=ROOT / "bench" / "out" / "serve.json")
    args = ap.parse_args()

    maps = label_maps(args.queries, 16)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    cmd = [str(ROOT / ".venv" / "bin" / "citygeo"), "serve", str(args.map), "--port", str(port), "--workers",
           str(args.workers), "--queue", str(args.queue), "-q"]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    if args.search:
        cmd += ["--search", args.search]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, start_new_session=True)
    import httpx

    try:
        while True:
            if proc.poll() is not None:
                raise SystemExit(f"serve exited with {proc.returncode}")
            try:
                if httpx.get(url + "/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        health = httpx.get(url + "/health").json()
        start_s = time.perf_counter() - t0
        rows = []
        for prior in (False, True):
            if prior and not any(g for _, g in maps):
                continue
            for c in (int(v) for v in args.clients.split(",")):
                per = max(args.per_client, -(-args.min_requests // c))
                rows.append(run_clients(url, maps, c, per, prior))
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
        memory = None
        if args.memory:
            run_clients(url, maps, 4, 13, False)  # warm-up: about 50 requests
            m0 = tree_rss_mb(proc.pid)
            res = run_clients(url, maps, 4, -(-args.memory // 4), False)
            m1 = tree_rss_mb(proc.pid)
            memory = {"requests": res["requests"], "rss_after_warmup_mb": round(m0, 1), "rss_end_mb": round(m1, 1),
                      "growth_pct": round(100 * (m1 - m0) / m0, 2), "throughput_rps": res["throughput_rps"]}
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
    out = {"map": str(args.map), "workers": args.workers, "threads": health["threads"], "start_s": round(start_s, 1),
           "cpu_cores": len(os.sched_getaffinity(0)), "load_average": round(os.getloadavg()[0], 2), "rows": rows,
           "memory": memory}
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(out, indent=2))
    print(json.dumps(out))
    print("| clients | prior | requests | p50 (s) | p95 (s) | throughput (req/s) | 503s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['clients']} | {'GPS fix' if r['prior'] else 'none'} | {r['requests']} | {r['p50_s']} | "
              f"{r['p95_s']} | {r['throughput_rps']} | {r['busy_503']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
