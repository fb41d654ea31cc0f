"""Benchmark: a localization index against its area, and retrieval with faiss against numpy.

(a) **Index against area**: ``citygeo index`` of areas of growing size: ``aoi`` (the README's 60 x 60 m AOI
    around 52.4999 N, 13.4015 E), ``quarter`` (the west quarter of the embedded Kreuzberg strip), ``strip``
    (the whole strip, 1 km x 0.33 km) and ``mitte`` (the Berlin Mitte OSM extract, extruded; about 0.8 km²),
    each with the ``default`` preset (``--steps`` and ``--calibration`` as given); then ``--queries`` random
    views over each index, rendered and located with no prior and with a 30 m GPS prior. Printed per area:
    km², tiles, views, descriptors, index bytes, build seconds per stage, peak memory, ms per query (no prior
    / prior), within 5 m. An index already in ``--out`` is reused (the build resumes, a finished one returns).
(b) **Search**: top-128 inner-product search of 256 queries over synthetic unit descriptors (128-d) of
    100K, 1M and (without ``--quick``) 4M rows: numpy (one matrix product per block), faiss ``IndexFlatIP``
    and faiss ``IndexIVFFlat`` (nlist = 4 sqrt(n), nprobe 32; the share of the exact top-128 it finds, low
    on structureless random vectors), ms per query on one thread. ``--db INDEX``: the same backends on an
    index's own database queried with its calibration views (recall@1/5/25 within 5 m, and recall@25 against
    exact search: the share of numpy's top 25 each backend finds; IVF-PQ is re-ranked, see learn.place_index).
    Retrieval at 10^5-10^7 rows is ``bench/retrieval_scale.py``.

The machine may be shared: the load average is printed beside every figure; compare within one run.
Run: ``.venv/bin/python bench/index_scale.py [--areas aoi,strip] [--quick] [--search-only]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from citygeo.settings import BERLIN_SAMPLE  # noqa: E402 - after the path insert

MITTE = ROOT / "tests" / "data" / "berlin_mitte_leipziger.osm.pbf"
AREAS = {
    "aoi": (BERLIN_SAMPLE, ["--bbox", "391380,5817810,391440,5817870"]),
    "quarter": (BERLIN_SAMPLE, ["--bbox", "390998,5817683,391244,5818017"]),
    "strip": (BERLIN_SAMPLE, []),
    "mitte": (MITTE, []),
}


def citygeo(*args: str) -> str:
    exe = Path(sys.executable).with_name("citygeo")
    p = subprocess.run([str(exe), *args, "-q"], capture_output=True, text=True)
    if p.returncode:
        raise SystemExit(f"citygeo {' '.join(args)} failed:\n{p.stderr[-2000:]}")
    return p.stdout


def area_row(name: str, out: Path, steps: int, calibration: int, queries: int) -> dict:
    src, flags = AREAS[name]
    idx = out / name
    t0 = time.perf_counter()
    citygeo("index", str(src), "-o", str(idx), *flags, "--steps", str(steps), "--calibration", str(calibration))
    wall = time.perf_counter() - t0
    meta = json.loads((idx / "index.json").read_text())
    q = out / f"{name}-queries.parquet"
    citygeo("queries", str(idx), "-o", str(q), "--n", str(queries), "--seed", "1", "--gps-error", "30")
    citygeo("render", str(idx), "--poses", str(q), "-o", str(out / f"{name}-Q"))
    res = {}
    for mode, extra in (("no_prior", ["--no-prior"]), ("prior_30m", [])):
        citygeo("locate", str(idx), str(out / f"{name}-Q"), "-o", str(out / f"{name}-{mode}"), *extra)
        m = json.loads((out / f"{name}-{mode}" / "metrics.json").read_text())
        res[mode] = {k: m.get(k) for k in ("n", "within_1m", "within_5m", "localized_share", "precision_5m",
                                          "ms_per_query", "cpu_ms_per_query", "load_average")}
    x0, y0, x1, y1 = meta["extent"]["bbox"]
    return {"area": name, "preset": meta["preset"], "km2": round((x1 - x0) * (y1 - y0) / 1e6, 4),
            "tiles": meta["counts"]["tiles"],
            "views": meta["counts"]["views"], "descriptors": meta["counts"]["descriptors"],
            "index_bytes": meta["size_bytes"], "build_seconds": meta["build_seconds"],
            "stage_seconds": {k: v["seconds"] for k, v in meta["stages"].items()},
            "peak_memory_mb": meta["peak_memory_mb"], "wall_s": round(wall, 1), **res,
            "load_average": round(os.getloadavg()[0], 2)}


def search_rows(sizes: list[int], d: int = 128, nq: int = 256, k: int = 128) -> list[dict]:
    from learn.place_index import PlaceIndex

    rng = np.random.default_rng(0)
    out = []
    for n in sizes:
        db = rng.standard_normal((n, d)).astype(np.float32)
        db /= np.linalg.norm(db, axis=1, keepdims=True)
        q = db[rng.choice(n, nq, replace=False)] + 0.3 * rng.standard_normal((nq, d)).astype(np.float32)
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        row: dict = {"n": n, "load_average": round(os.getloadavg()[0], 2)}
        exact = None
        for backend in ("numpy", "faiss-flat", "faiss-ivf"):
            t0 = time.perf_counter()
            idx = PlaceIndex(db, backend)
            build = time.perf_counter() - t0
            t1 = time.perf_counter()
            _, rows = idx.search(q, k)
            ms = 1e3 * (time.perf_counter() - t1) / nq
            if exact is None:
                exact = rows
            rec = float(np.mean([len(set(a) & set(b)) / k for a, b in zip(rows, exact, strict=True)]))
            row[backend] = {"ms_per_query": round(ms, 3), "build_s": round(build, 2), "recall_vs_exact": round(rec, 3)}
        out.append(row)
        print(json.dumps(row), flush=True)
    return out


def real_rows(index: Path, nprobes: tuple[int, ...] = (8, 32, 128)) -> dict:
    """numpy against faiss (flat, IVF at several nprobe) on an index's own database, queried with the
    descriptors of its calibration views (real off-grid queries): ms per query and recall@25 within 5 m."""
    import pandas as pd

    from learn.descriptor import describe, descriptor_input, load_descriptor
    from learn.place_index import PlaceIndex, recall_at_k
    from locate.index.run import query_images
    from render.store import open_dataset

    db = np.load(index / "database" / "descriptors.npy").astype(np.float32)  # float16 in a newer index
    views = pd.read_parquet(index / "database" / "views.parquet")
    model, _ = load_descriptor(index / "descriptor" / "model.pt")
    q, e, f = query_images(open_dataset(index / "calibration" / "clean"), None)
    qd = describe(model, descriptor_input(e, f, model.spec.hw))
    xy, yaw = views[["x", "y"]].to_numpy(), views["yaw_deg"].to_numpy()
    qxy, qyaw = q[["x", "y"]].to_numpy(), q["yaw_deg"].to_numpy()
    out = {"n": len(db), "queries": len(q), "load_average": round(os.getloadavg()[0], 2)}
    configs = [("numpy", {}), ("faiss-flat", {})] + [("faiss-ivf", {"nprobe": p}) for p in nprobes] + \
        [("faiss-ivfpq", {"nprobe": p}) for p in nprobes]
    exact = None
    for backend, kw in configs:
        t0 = time.perf_counter()
        idx = PlaceIndex(db, backend, **kw)
        build = time.perf_counter() - t0
        t1 = time.perf_counter()
        _, rows = idx.search(qd, 25)
        ms = 1e3 * (time.perf_counter() - t1) / len(q)
        exact = rows if exact is None else exact  # numpy: the exact top 25
        name = backend + (f"-nprobe{kw['nprobe']}" if kw else "")
        vs_exact = float(np.mean([len(set(a) & set(b)) / 25 for a, b in zip(rows, exact, strict=True)]))
        out[name] = {"ms_per_query": round(ms, 3), "build_s": round(build, 2), "recall_vs_exact@25": round(vs_exact, 4),
                     **recall_at_k(rows, xy, yaw, qxy, qyaw)}
    print(json.dumps(out), flush=True)
    return out


BERLIN_KM2 = 890.0


def plot(rows: list[dict], path: Path) -> None:
    """Index size, build time, peak memory and ms per query against area (log-log), each measured index a
    point (labelled with its preset), and the straight-line extrapolation of the largest one to Berlin."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sys.path.insert(0, str(ROOT))
    from citygeo.io import write_figure

    keys = (("index_bytes", "index size (bytes)"), ("build_seconds", "build time (s, 2 shared cores)"),
            ("peak_memory_mb", "peak memory (MB)"), ("ms_no_prior", "ms per query, no prior"))
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
    big = max(rows, key=lambda r: r["km2"])
    for ax, (k, label) in zip(axes, keys, strict=True):
        grows = k in ("index_bytes", "build_seconds")
        for r in rows:
            ax.plot(r["km2"], r[k], "o", color="tab:blue" if r.get("preset") == "default" else "tab:gray")
            ax.annotate(f"{r['area']} ({r.get('preset', '')})", (r["km2"], r[k]), fontsize=7,
                        xytext=(4, -10), textcoords="offset points")
        ax.set_xscale("log")
        if grows:
            ax.set_yscale("log")
            ax.plot([big["km2"], BERLIN_KM2], [big[k], big[k] * BERLIN_KM2 / big["km2"]], "--", color="tab:red",
                    label="linear in area to Berlin (890 km²)")
            ax.legend(fontsize=7, loc="upper left")
        else:
            ax.set_ylim(0, 1.3 * max(r[k] for r in rows))
        ax.set_xlabel("area (km²)")
        ax.set_title(label, fontsize=9)
    fig.tight_layout()
    write_figure(fig, path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--areas", default="aoi,quarter,strip,mitte")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "index_scale")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--calibration", type=int, default=60)
    ap.add_argument("--queries", type=int, default=40)
    ap.add_argument("--quick", action="store_true", help="smaller search sizes")
    ap.add_argument("--search-only", action="store_true")
    ap.add_argument("--db", type=Path, default=None, help="also search this index's own database (real queries)")
    ap.add_argument("--plot-from", type=Path, default=None,
                    help="only draw docs/figures/index_scale.png from a JSON list of measured rows")
    args = ap.parse_args()
    if args.plot_from is not None:
        plot(json.loads(args.plot_from.read_text()), ROOT / "docs" / "figures" / "index_scale.png")
        return
    import faiss

    faiss.omp_set_num_threads(1)
    result = {"search": search_rows([100_000, 1_000_000] if args.quick else [100_000, 1_000_000, 4_000_000])}
    if args.db is not None:
        result["search_real"] = real_rows(args.db)
    if not args.search_only:
        args.out.mkdir(parents=True, exist_ok=True)
        result["areas"] = []
        for name in args.areas.split(","):
            row = area_row(name, args.out, args.steps, args.calibration, args.queries)
            row["ms_no_prior"] = row["no_prior"]["ms_per_query"]
            print(json.dumps(row), flush=True)
            result["areas"].append(row)
    (ROOT / "bench" / "out").mkdir(exist_ok=True)
    (ROOT / "bench" / "out" / "index_scale.json").write_text(json.dumps(result, indent=2))
    if result.get("areas"):
        plot(result["areas"], ROOT / "bench" / "out" / "index_scale.png")


if __name__ == "__main__":
    main()
