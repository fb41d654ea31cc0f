"""Benchmark: render-and-compare scoring against the raw trace, and localization time per query.

(a) **Scoring rate**, at each ``--sizes``: ``--queries`` queries rendered at random free-space poses of the
    AOI, ``--hypotheses`` random hypotheses around each (±3 m, ±10° yaw, ±3° pitch). Measured alternately,
    over ``--rounds`` rounds, on the same hypotheses in the same process:

    * ``raw_full``: the raw Embree trace of the whole mesh (distance and primitive, evaluated; the ground
      plane's two triangles in the tree, as every trace was before the closed-form ground plane),
    * ``raw``: the raw trace as the tracer runs it now (:meth:`render.scene.WavefrontTracer.trace_raw`),
    * ``single_small``: :meth:`~render.compare.HypothesisScorer.score`, one query per call, ``--small``
      hypotheses per launch (the size of one pattern-search round of the localizer today),
    * ``single``: one query per call, all its hypotheses (launches of up to ``MAX_LANES`` pixels),
    * ``batched``: :meth:`~render.compare.HypothesisScorer.score_many` over all queries at once.

    Each in launches of at most ``MAX_LANES`` pixels. Reported: rays/s (hypotheses x pixels per wall
    second), rays per CPU second of the process (robust to a shared machine), hypotheses per launch, and
    the ratio of each to ``raw`` (goal: scoring >= 0.8 of the raw trace) and to ``raw_full``.
(b) **Per query** (with ``--run`` and ``--query-set``): :func:`locate.localize_dataset` on ``--limit``
    queries: ms per query (network and retrieval included), hypotheses per query, and the accuracy.

Run: ``.venv/bin/python bench/locate.py [--aoi AOI] [--sizes 80x60,160x120] [--run RUN --query-set DATASET]``;
without ``--aoi`` the demo's 60x60 m AOI of the embedded Berlin sample is built into ``bench/out``. Prints
JSON and writes ``bench/out/locate.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from citygeo.settings import DEFAULT_FOV_DEG  # noqa: E402 - after the path insert

OUT = ROOT / "bench" / "out"


def demo_aoi(path: Path) -> Path:
    from citygeo.aoi import GridOptions, build_aoi
    from pipeline.demo import DEMO_PRESETS as PRESETS
    from pipeline.demo import SAMPLE

    if not (path / "aoi.json").is_file():
        pre = PRESETS["demo"]
        build_aoi([SAMPLE], path, center_xy=pre["center_xy"], size_m=pre["size"],
                  options=GridOptions(preset="paper", step=pre["step"], yaw_step=pre["yaw_step"], pitch=pre["pitch"]))
    return path


def scoring_rate(aoi: Path, size: tuple[int, int], fov: float, n_queries: int, n_hyp: int, small: int,
                 rounds: int) -> dict:
    import drjit as dr

    from citygeo.bundle import read_bundle
    from citygeo.queries import free_space_poses
    from render.camera import Camera, CameraPoses
    from render.compare import HypothesisScorer
    from render.scene import CityScene, WavefrontTracer
    from render.variant import setup_variant

    variant = setup_variant(None)
    bundle = read_bundle(aoi)
    scene = CityScene(bundle.mesh())
    camera = Camera(size[0], size[1], fov)
    scorer = HypothesisScorer(scene, camera)
    full_scene = CityScene(bundle.mesh())
    full_scene.ground_plane = None  # the two ground triangles in Embree's tree, as before
    full = WavefrontTracer(full_scene, camera)
    truths = free_space_poses(bundle, n_queries, seed=0)[["x", "y", "yaw_deg", "pitch_deg", "z"]].to_numpy()
    qe, qf = scorer.render(CameraPoses.from_array(truths, bundle.origin))
    queries = [scorer.prepare(qe[i], qf[i]) for i in range(n_queries)]
    rng = np.random.default_rng(1)
    items = []
    for t, q in zip(truths, queries, strict=True):
        hyp = t + rng.normal(0, 1, (n_hyp, 5)) * [3.0, 3.0, 10.0, 3.0, 0.0]
        items.append((q, CameraPoses.from_array(hyp, bundle.origin)))
    every = CameraPoses.concat([v for _, v in items], camera)
    n_all, big = len(every), scorer.max_views
    launches: dict[str, int] = {}

    def raw(tracer: WavefrontTracer) -> Callable[[], int]:
        def run() -> int:
            for lo in range(0, n_all, big):
                _, prim = tracer.trace_raw(every.take(slice(lo, lo + big)))
                prim.numpy()  # wait for the launch (as the scorer waits for its counts)
            return -(-n_all // big)
        return run

    def single(per_launch: int) -> Callable[[], int]:
        def run() -> int:
            k = 0
            for q, v in items:
                for lo in range(0, len(v), per_launch):
                    scorer.score(q, v.take(slice(lo, lo + per_launch)))
                    k += 1
            return k
        return run

    def batched() -> int:
        before = scorer.launches
        scorer.score_many(items)
        return scorer.launches - before

    cases = {"raw_full": raw(full), "raw": raw(scorer.tracer), "single_small": single(small),
             "single": single(big), "batched": batched}
    rates: dict[str, list[float]] = {k: [] for k in cases}
    cpu: dict[str, list[float]] = {k: [] for k in cases}
    for name, run in cases.items():  # compile the kernels
        launches[name] = run()
    dr.sync_thread()
    rays = n_all * camera.pixels
    for _ in range(rounds):
        for name, run in cases.items():
            t0, c0 = time.perf_counter(), time.process_time()
            run()
            dr.sync_thread()
            rates[name].append(rays / (time.perf_counter() - t0))
            cpu[name].append(rays / max(time.process_time() - c0, 1e-9))
    med = {k: float(np.median(v)) for k, v in rates.items()}
    med_cpu = {k: float(np.median(v)) for k, v in cpu.items()}
    out = {"variant": variant.name, "size": list(size), "pixels": camera.pixels, "queries": n_queries,
           "hypotheses": n_all, "rounds": rounds, "max_views_per_launch": big}
    for k in cases:
        out[k] = {"M_rays_per_s": round(med[k] / 1e6, 2), "M_rays_per_cpu_s": round(med_cpu[k] / 1e6, 2),
                  "hypotheses_per_s": round(med[k] / camera.pixels, 1),
                  "hypotheses_per_launch": round(n_all / launches[k], 1),
                  "over_raw": round(med[k] / med["raw"], 3), "over_raw_full": round(med[k] / med["raw_full"], 3),
                  "rounds_M_rays_per_s": [round(x / 1e6, 2) for x in rates[k]]}
    return out


def per_query(run: Path, queries: Path, limit: int) -> dict:
    from locate.run import localize_dataset

    t0 = time.perf_counter()
    res = localize_dataset(run, queries, None, limit=limit)
    m = res["metrics"]
    keys = ("n", "within_1m", "within_5m", "xy_err_median_m", "ms_per_query", "hypotheses_per_query")
    return {**{k: m.get(k) for k in keys}, "network": {k: m["network"].get(k) for k in keys if k in m["network"]},
            "wall_s": round(time.perf_counter() - t0, 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--aoi", type=Path, default=None)
    ap.add_argument("--sizes", default="80x60,160x120")
    ap.add_argument("--fov", type=float, default=DEFAULT_FOV_DEG)
    ap.add_argument("--queries", type=int, default=8, help="queries scored together")
    ap.add_argument("--hypotheses", type=int, default=384, help="hypotheses per query")
    ap.add_argument("--small", type=int, default=96, help="hypotheses per launch of the single_small case")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--run", type=Path, default=None)
    ap.add_argument("--query-set", type=Path, default=None, help="a rendered query dataset, with --run")
    ap.add_argument("--limit", type=int, default=50)
    args = ap.parse_args()
    from render.camera import parse_image_size_px

    OUT.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    aoi = args.aoi or demo_aoi(OUT / "locate_aoi")
    result: dict = {"aoi": str(aoi), "scoring": [
        scoring_rate(aoi, parse_image_size_px(s), args.fov, args.queries, args.hypotheses, args.small, args.rounds)
        for s in args.sizes.split(",")]}
    if args.run is not None and args.query_set is not None:
        result["per_query"] = per_query(args.run, args.query_set, args.limit)
    result["load_average"] = {"start": round(load0[0], 2), "end": round(os.getloadavg()[0], 2),
                              "cores": os.cpu_count()}
    (OUT / "locate.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
