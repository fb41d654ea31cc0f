"""Benchmark: scale-out on this machine: Dask rendering, DDP training, memory while tiling.

Measures, each part in fresh processes:

(a) **Tiling memory**: ``citygeo tiles`` of the largest city model file available (in the folder named by
    ``CITYGEO_BENCH_DATA`` when set, else ``tests/data`` and the embedded sample), its whole extent in
    ``--tile`` metre tiles with ``--jobs 2`` (paper preset), at two tile sizes: peak RSS of the reading
    process (the one pass over the source) and of the tile-building worker processes, against the peak
    RSS of loading the whole file at once (``load_city``).
(b) **Dask rendering**: 3 x 2 tiles of 60 m of the embedded Berlin sample (10 m grid, 4 yaws, 2 pitches)
    rendered by :mod:`render.distributed` at 80x60 in this process, on a ``LocalCluster`` of 1 worker and
    of 2 workers (same units: ``--shards`` parts per tile); views/s over the rendering (cluster start
    excluded) and over the whole call.
(c) **DDP training**: ``torchrun --nproc-per-node 1`` (1 and 2 torch threads) and ``2`` (1 thread each;
    gloo, CPU) on a synthetic dataset (``tests/helpers/datasets.py``), the same global batch; images/s of the job
    (median over the epochs).

The machine may be shared: figures are as measured, the load average is reported; the ratios matter.
Run: ``.venv/bin/python bench/scale_out.py [--quick]``; results are printed as JSON and written to
``bench/out/scale_out.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from citygeo.settings import BERLIN_SAMPLE  # noqa: E402 - after the path insert

SAMPLE = BERLIN_SAMPLE
EXTRA_DATA = Path(os.environ["CITYGEO_BENCH_DATA"]) if os.environ.get("CITYGEO_BENCH_DATA") else None
OUT = ROOT / "bench" / "out"
MODEL_EXT = (".gml", ".gml.gz", ".osm.pbf", ".city.json", ".city.json.gz", ".jsonl", ".obj", ".obj.gz")
RENDER_BBOX = (391400.0, 5817780.0, 391580.0, 5817900.0)  # 3 x 2 tiles of 60 m in Kreuzberg


def largest_source() -> Path:
    """The largest city model file here (by bytes; uncompressed files count as they are)."""
    roots = [EXTRA_DATA] if EXTRA_DATA is not None and EXTRA_DATA.is_dir() else []
    roots += [ROOT / "tests" / "data", SAMPLE.parent]
    files = [p for r in roots for p in r.rglob("*") if p.is_file() and p.name.endswith(MODEL_EXT)]
    return max(files, key=lambda p: p.stat().st_size)


def _child(code: str, *args: str, env: dict[str, str] | None = None) -> dict:
    """Run ``code`` in a fresh Python; it prints one JSON line last."""
    p = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=ROOT,
                       env=env or dict(os.environ))
    if p.returncode != 0:
        raise RuntimeError(p.stderr[-3000:])
    return json.loads(p.stdout.strip().splitlines()[-1])


TILE_CODE = r"""
import json, resource, sys
from pathlib import Path
from citygeo.load import load_city
from citygeo.aoi import GridOptions
from citygeo.tiles import make_tiles
src, out, tile, jobs = Path(sys.argv[1]), Path(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
ext = json.loads(sys.argv[5])
index = make_tiles([src], out, bbox=tuple(ext), tile=tile, options=GridOptions(preset="paper"), jobs=jobs,
                   progress=False)
ru = resource.getrusage
print(json.dumps({"tiles": len(index["tiles"]), "grid": [index["nx"], index["ny"]], "seconds": index["seconds"],
                  "reader_peak_rss_mb": ru(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "worker_peak_rss_mb": ru(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
                  "train_poses_valid": index["counts"]["train_poses_valid"]}))
"""

LOAD_CODE = r"""
import json, resource, sys, time
from citygeo.load import load_city
t = time.perf_counter()
city = load_city(sys.argv[1])
ext = city.extent()
print(json.dumps({"extent": list(ext), "buildings": len(city.buildings), "seconds": time.perf_counter() - t,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def bench_tiling(tiles: tuple[float, ...], jobs: int) -> dict:
    src = largest_source()
    whole = _child(LOAD_CODE, str(src))
    res: dict = {"source": str(src.relative_to(ROOT.parent) if src.is_relative_to(ROOT.parent) else src),
                 "source_mb": round(src.stat().st_size / 1e6, 2), "buildings": whole["buildings"],
                 "preset": "paper", "jobs": jobs, "whole_file_load_peak_rss_mb": round(whole["peak_rss_mb"], 1)}
    for tile in tiles:
        with tempfile.TemporaryDirectory(prefix="citygeo-bench-tiles-") as tmp:
            got = _child(TILE_CODE, str(src), str(Path(tmp) / "t"), str(tile), str(jobs),
                         json.dumps(whole["extent"]))
        res[f"tile_{tile:g}m"] = {k: (round(v, 1) if isinstance(v, float) else v) for k, v in got.items()}
    return res


RENDER_CODE = r"""
import json, sys, time
from render.distributed import render_distributed
tiles, out, dask, shards, w, h, limit = sys.argv[1:8]
t = time.perf_counter()
m = render_distributed(tiles, out, dask=None if dask == "none" else dask, shards=int(shards),
                       image_size_px=(int(w), int(h)),
         limit=int(limit) if limit != "0" else None, progress=False)
d = m["distributed"]
print(json.dumps({"views": m["views"], "units": d["units"], "workers": d["workers"],
                  "render_wall_s": d["render_wall_seconds"], "call_wall_s": time.perf_counter() - t,
                  "views_per_s_render": m["views"] / d["render_wall_seconds"],
                  "views_per_s_call": m["views"] / (time.perf_counter() - t)}))
"""


def bench_render(size: tuple[int, int], shards: int, limit: int) -> dict:
    from citygeo.aoi import GridOptions
    from citygeo.tiles import make_tiles

    with tempfile.TemporaryDirectory(prefix="citygeo-bench-render-") as tmp:
        tiles = Path(tmp) / "tiles"
        make_tiles([SAMPLE], tiles, bbox=RENDER_BBOX, tile=60.0,
                   options=GridOptions(preset="demo", yaw_step=90.0, pitch=(0.0, 6.0)), progress=False)
        res = {}
        for label, dask in (("in_process", "none"), ("dask_1", "local:1"), ("dask_2", "local:2")):
            out = Path(tmp) / label
            res[label] = _child(RENDER_CODE, str(tiles), str(out), dask, str(shards), str(size[0]), str(size[1]),
                                str(limit))
            res[label] = {k: (round(v, 2) if isinstance(v, float) else v) for k, v in res[label].items()}
            shutil.rmtree(out, ignore_errors=True)
    res["ratio_2_over_1_render"] = round(res["dask_2"]["views_per_s_render"] / res["dask_1"]["views_per_s_render"], 2)
    res["image_size"] = list(size)
    return res


def bench_ddp(epochs: int, batch: int, width: int, height: int, arch: str) -> dict:
    sys.path.insert(0, str(ROOT / "tests"))
    from helpers.datasets import make_dataset

    from learn.ddp import torchrun_command, train_argv

    res: dict = {"arch": arch, "global_batch": batch, "image_size": [width, height], "epochs": epochs}
    with tempfile.TemporaryDirectory(prefix="citygeo-bench-ddp-") as tmp:
        ds = make_dataset(Path(tmp) / "ds", width=width, height=height, step=5.0, chunk_views=64)
        for n, threads in ((1, 1), (1, 2), (2, 1)):  # ranks, torch threads per rank
            run = Path(tmp) / f"run{n}x{threads}"
            cfg = {"dataset": str(ds), "run_dir": str(run), "arch": arch, "epochs": epochs, "batch_size": batch,
                   "monitor_views": 32, "progress": False, "device": "cpu", "threads": threads}
            env = dict(os.environ, OMP_NUM_THREADS=str(threads), CITYGEO_DDP_BACKEND="gloo",
                       PYTHONPATH=str(ROOT))
            t = time.perf_counter()
            p = subprocess.run(torchrun_command(n, train_argv(cfg)), capture_output=True, text=True, env=env)
            wall = time.perf_counter() - t
            if p.returncode != 0:
                raise RuntimeError(p.stderr[-3000:])
            hist = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
            ips = sorted(h["images_per_s"] for h in hist)
            res[f"ranks_{n}_threads_{threads}"] = {
                                 "images_per_s": round(ips[len(ips) // 2], 1), "wall_s": round(wall, 1),
                                 "train_loss": [round(h["train_loss"], 4) for h in hist],
                                 "n_fit": json.loads((run / "config.json").read_text())["n_fit"]}
    two = res["ranks_2_threads_1"]["images_per_s"]
    res["ratio_2_ranks_over_1_rank_1_thread"] = round(two / res["ranks_1_threads_1"]["images_per_s"], 2)
    res["ratio_2_ranks_over_1_rank_2_threads"] = round(two / res["ranks_1_threads_2"]["images_per_s"], 2)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller runs (a smoke test of the benchmark)")
    ap.add_argument("--tile", type=float, default=250.0, help="tile size for the tiling part (m)")
    ap.add_argument("--skip", default="", help="comma list of parts to skip: tiling, render, ddp")
    a = ap.parse_args()
    skip = set(filter(None, a.skip.split(",")))
    res: dict = {"cpu_count": os.cpu_count(), "load_before": os.getloadavg()[0]}
    t0 = time.perf_counter()
    if "tiling" not in skip:
        res["tiling"] = bench_tiling((a.tile / 2, a.tile), jobs=2)
        print(json.dumps({"tiling": res["tiling"]}), flush=True)
    if "render" not in skip:
        res["render"] = bench_render((80, 60), shards=2, limit=40 if a.quick else 0)
        print(json.dumps({"render": res["render"]}), flush=True)
    if "ddp" not in skip:
        res["ddp"] = bench_ddp(1 if a.quick else 3, 64, 64, 48, "resnet18-w0.25")
        print(json.dumps({"ddp": res["ddp"]}), flush=True)
    res["load_after"] = os.getloadavg()[0]
    res["seconds"] = round(time.perf_counter() - t0, 1)
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / "scale_out.json"
    if skip and path.is_file():  # keep the skipped parts of the last run
        old = json.loads(path.read_text())
        res.update({k: old[k] for k in ("tiling", "render", "ddp") if k in skip and k in old})
    path.write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
