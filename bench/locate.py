"""Benchmark: render-and-compare scoring against the raw trace, and localization time per query.

(a) **Scoring rate**: ``--hypotheses`` random poses around random free-space positions of the AOI are
    scored against one query (:class:`render.compare.HypothesisScorer`: trace ids, edges and faces, the
    score's counts inside Dr.Jit) and, alternately in the same run, traced raw
    (:meth:`render.scene.WavefrontTracer.trace_raw`: distance and primitive only, evaluated), in launches of
    ``--batch`` views at the query size. ``ratio`` = scored per second / traced per second (goal >= 0.8),
    medians over ``--rounds`` rounds; the process CPU time per hypothesis is reported too, since the
    machine may be shared.
(b) **Per query** (with ``--run`` and ``--queries``): :func:`locate.localize_dataset` on ``--limit``
    queries: ms per query (network and retrieval included), hypotheses per query, and the accuracy.

Run: ``.venv/bin/python bench/locate.py --aoi AOI [--size 80x60] [--run RUN --queries DATASET]``; without
``--aoi`` the demo's 60x60 m AOI of the embedded Berlin sample is built into ``bench/out``. Prints JSON and
writes ``bench/out/locate.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "bench" / "out"


def demo_aoi(path: Path) -> Path:
    from citygeo.aoi import build_aoi
    from pipeline.demo import DEMO_PRESETS as PRESETS
    from pipeline.demo import SAMPLE

    if not (path / "aoi.json").is_file():
        pre = PRESETS["demo"]
        build_aoi([SAMPLE], path, center_xy=pre["center_xy"], size=pre["size"], preset="paper", step=pre["step"],
                  yaw_step=pre["yaw_step"], pitch=pre["pitch"])
    return path


def scoring_rate(aoi: Path, size: tuple[int, int], fov: float, n: int, batch: int, rounds: int) -> dict:
    from citygeo.bundle import read_bundle
    from citygeo.queries import free_space_poses
    from render.camera import Camera
    from render.compare import HypothesisScorer, camera_inputs
    from render.scene import CityScene
    from render.variant import setup_variant

    variant = setup_variant(None)
    bundle = read_bundle(aoi)
    scene = CityScene(bundle.mesh())
    scorer = HypothesisScorer(scene, Camera(size[0], size[1], fov))
    centre = free_space_poses(bundle, 1, seed=0)[["x", "y", "yaw_deg", "pitch_deg", "z"]].to_numpy()
    o, r = camera_inputs(centre, bundle.origin)
    qe, qf = scorer.render(o, r)
    query = scorer.prepare(qe[0], qf[0])
    rng = np.random.default_rng(1)
    hyp = centre + rng.normal(0, 1, (n, 5)) * [3.0, 3.0, 10.0, 3.0, 0.0]
    o, r = camera_inputs(hyp, bundle.origin)
    tracer = scorer.tracer

    def scored() -> tuple[float, float]:
        t0, c0 = time.perf_counter(), time.process_time()
        for lo in range(0, n, batch):
            scorer.score(query, o[lo:lo + batch], r[lo:lo + batch])
        return n / (time.perf_counter() - t0), (time.process_time() - c0) / n * 1e3

    def raw() -> tuple[float, float]:
        t0, c0 = time.perf_counter(), time.process_time()
        for lo in range(0, n, batch):
            _, prim = tracer.trace_raw(o[lo:lo + batch], r[lo:lo + batch])
            prim.numpy()  # wait for the launch (as the scorer waits for its counts)
        return n / (time.perf_counter() - t0), (time.process_time() - c0) / n * 1e3

    scored(), raw()  # compile the kernels
    s_rate, s_cpu, r_rate, r_cpu = [], [], [], []
    for _ in range(rounds):
        a, b = scored()
        s_rate.append(a)
        s_cpu.append(b)
        a, b = raw()
        r_rate.append(a)
        r_cpu.append(b)
    med = float(np.median(s_rate)), float(np.median(r_rate))
    return {"variant": variant.name, "size": list(size), "hypotheses": n, "batch": batch, "rounds": rounds,
            "scored_per_s": round(med[0], 1), "raw_trace_per_s": round(med[1], 1),
            "ratio": round(med[0] / med[1], 3),
            "scored_cpu_ms_per_hypothesis": round(float(np.median(s_cpu)), 4),
            "raw_cpu_ms_per_hypothesis": round(float(np.median(r_cpu)), 4),
            "ratio_cpu": round(float(np.median(r_cpu)) / float(np.median(s_cpu)), 3)}


def per_query(run: Path, queries: Path, limit: int) -> dict:
    from locate.run import localize_dataset

    t0 = time.perf_counter()
    res = localize_dataset(run, queries, None, limit=limit)
    m = res["metrics"]
    keys = ("n", "within_1m", "within_5m", "xy_err_median_m", "ms_per_query", "hypotheses_per_query")
    return {**{k: m.get(k) for k in keys}, "prior": {k: m["prior"].get(k) for k in keys if k in m["prior"]},
            "wall_s": round(time.perf_counter() - t0, 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--aoi", type=Path, default=None)
    ap.add_argument("--size", default="80x60")
    ap.add_argument("--fov", type=float, default=60.0)
    ap.add_argument("--hypotheses", type=int, default=4096)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--run", type=Path, default=None)
    ap.add_argument("--queries", type=Path, default=None)
    ap.add_argument("--limit", type=int, default=50)
    args = ap.parse_args()
    from render.camera import parse_image_size_px as parse_size

    OUT.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    aoi = args.aoi or demo_aoi(OUT / "locate_aoi")
    result = {"aoi": str(aoi), "scoring": scoring_rate(aoi, parse_size(args.size), args.fov, args.hypotheses,
                                                         args.batch, args.rounds)}
    if args.run is not None and args.queries is not None:
        result["per_query"] = per_query(args.run, args.queries, args.limit)
    result["load_average"] = {"start": round(load0[0], 2), "end": round(os.getloadavg()[0], 2),
                              "cores": os.cpu_count()}
    (OUT / "locate.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
