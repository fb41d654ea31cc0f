"""Benchmark: issue 18's goals table on a localization index (by default the whole embedded Kreuzberg strip).

Builds (or reuses) ``--index`` (``citygeo index SAMPLE -o INDEX`` with the default preset; ``--steps`` and
``--calibration`` as given), draws ``--n`` random views uniformly over its free space with a simulated GPS fix
``--gps-error`` metres off (uniform in the disc), renders them over the index, corrupts a copy (edge drop 0.2,
edge add 0.01, one occluder) and prints, as JSON:

* ``build``: the index's build seconds per stage, peak memory, size;
* ``clean`` / ``corrupted``: located with no prior (within 1 m / 5 m, localized share, precision within 5 m,
  wrong answers localized anyway, ms per query);
* ``prior``: the clean views with their GPS prior;
* ``retrieval``: recall@1/5/25 within 5 m of the learned descriptor and of the 20x15 thumbnail descriptor
  (:mod:`learn.retrieval`'s ``thumb``: block means, centred, cosine) over the same database, clean and
  corrupted queries;
* the load average (the machine may be shared: compare within one run).

Run: ``.venv/bin/python bench/index_goals.py [--index DIR] [--n 100]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from citygeo.settings import BERLIN_SAMPLE  # noqa: E402 - after the path insert


def citygeo(*args: str) -> None:
    exe = Path(sys.executable).with_name("citygeo")
    p = subprocess.run([str(exe), *args, "-q"], capture_output=True, text=True)
    if p.returncode:
        raise SystemExit(f"citygeo {' '.join(args)} failed:\n{p.stderr[-2000:]}")


def retrieval_recall(index: Path, queries: dict[str, Path]) -> dict:
    """recall@k within 5 m of the learned and the thumbnail descriptors (see the module doc)."""
    import pandas as pd
    import torch
    from torch.nn import functional

    from learn.descriptor import describe, descriptor_input, load_descriptor
    from learn.place_index import PlaceIndex, recall_at_k
    from locate.index.run import query_images
    from render.store import open_dataset

    model, _ = load_descriptor(index / "descriptor" / "model.pt")
    hw = tuple(model.spec.hw)
    views = pd.read_parquet(index / "database" / "views.parquet")
    ds = open_dataset(index / "views")
    e, f = ds.read("edges", views["view"].to_numpy()), ds.read("faces", views["view"].to_numpy())
    xy, yaw = views[["x", "y"]].to_numpy(), views["yaw_deg"].to_numpy()

    def thumb(x: np.ndarray) -> np.ndarray:
        return functional.adaptive_avg_pool2d(torch.from_numpy(x), (15, 20)).flatten(1).numpy()

    db_t = np.concatenate([thumb(descriptor_input(e[i:i + 8192], f[i:i + 8192], hw)) for i in range(0, len(e), 8192)])
    mean = db_t.mean(0, keepdims=True)
    db_t = db_t - mean
    db_t /= np.maximum(np.linalg.norm(db_t, axis=1, keepdims=True), 1e-12)
    learned = PlaceIndex(np.load(index / "database" / "descriptors.npy"), "numpy")
    thumbs = PlaceIndex(db_t, "numpy")
    out = {}
    for name, path in queries.items():
        q, qe, qf = query_images(open_dataset(path), None)
        x = descriptor_input(qe, qf, hw)
        qt = thumb(x) - mean
        qt /= np.maximum(np.linalg.norm(qt, axis=1, keepdims=True), 1e-12)
        qxy, qyaw = q[["x", "y"]].to_numpy(), q["yaw_deg"].to_numpy()
        out[name] = {"learned": recall_at_k(learned.search(describe(model, x), 25)[1], xy, yaw, qxy, qyaw),
                     "thumb": recall_at_k(thumbs.search(qt, 25)[1], xy, yaw, qxy, qyaw), "n": len(q)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", type=Path, default=ROOT / "bench" / "out" / "strip")
    ap.add_argument("--work", type=Path, default=None, help="query folders (default: next to the index)")
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--gps-error", type=float, default=30.0)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--calibration", type=int, default=None)
    args = ap.parse_args()
    idx = args.index
    extra = [*(["--steps", str(args.steps)] if args.steps else []),
             *(["--calibration", str(args.calibration)] if args.calibration else [])]
    citygeo("index", str(BERLIN_SAMPLE), "-o", str(idx), *extra)
    work = args.work or idx.with_name(idx.name + "-goals")
    work.mkdir(parents=True, exist_ok=True)
    q = work / "queries.parquet"
    if not q.is_file():
        citygeo("queries", str(idx), "-o", str(q), "--n", str(args.n), "--seed", str(args.seed),
                "--gps-error", str(args.gps_error))
    citygeo("render", str(idx), "--poses", str(q), "-o", str(work / "clean"))
    if not (work / "corrupted" / "render.json").is_file():
        citygeo("corrupt", str(work / "clean"), "-o", str(work / "corrupted"), "--edge-drop", "0.2",
                "--edge-add", "0.01", "--occluders", "1", "--seed", str(args.seed))
    meta = json.loads((idx / "index.json").read_text())
    result = {"build": {"seconds": {k: v["seconds"] for k, v in meta["stages"].items()},
                        "build_seconds": meta["build_seconds"], "peak_memory_mb": meta["peak_memory_mb"],
                        "size_bytes": meta["size_bytes"], "counts": meta["counts"],
                        "calibration": {k: meta["confidence"].get(k) for k in ("threshold", "localized_share",
                                                                                "precision_5m", "n")}}}
    keys = ("n", "within_1m", "within_5m", "xy_err_median_m", "localized_share", "precision_5m",
            "wrong_confident_share", "wrong_high_confidence_share", "ms_per_query", "cpu_ms_per_query",
            "recall_at", "load_average")
    for way, (qset, flags) in {"clean": ("clean", ["--no-prior"]), "corrupted": ("corrupted", ["--no-prior"]),
                               "prior": ("clean", [])}.items():
        out = work / f"located-{way}"
        citygeo("locate", str(idx), str(work / qset), "-o", str(out), *flags)
        m = json.loads((out / "metrics.json").read_text())
        result[way] = {k: m.get(k) for k in keys}
        print(json.dumps({way: result[way]}), flush=True)
    result["retrieval"] = retrieval_recall(idx, {"clean": work / "clean", "corrupted": work / "corrupted"})
    result["load_average"] = round(os.getloadavg()[0], 2)
    print(json.dumps(result, indent=1))
    (work / "goals.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
