"""Retrieval baseline cost: query time and memory against the database size, beside the regressor.

    .venv/bin/python bench/retrieval.py                         # synthetic descriptors, 1K .. 300K views
    .venv/bin/python bench/retrieval.py --sizes 1000,100000,1000000 --threads 2 --out bench_retrieval.json

For each database size N (random unit descriptors in the real format: ``thumb`` of edges+faces is
2 x 20 x 15 = 600 float16 values, ``learned`` of resnet18-w0.25 is 128) it measures the exact search
(:func:`learn.retrieval.search`, top-4, blocks of queries) in ms per query, and the database memory
(descriptors + 4 float32 pose values per view). Beside it: the ``thumb`` descriptor's cost per image
(from decoded 80x60 images), and the regressor's inference ms/image (the model alone, batches of 256,
as ``learn.evaluate`` measures it) and its parameter memory. The search time grows linearly with N, the
regressor's does not depend on the number of training views at all. Both use ``--threads`` torch threads
(default 1: with more threads than free cores torch's OpenMP threads thrash on a shared machine).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def timed(fn, seconds: float) -> float:
    """Mean seconds per call of ``fn`` over about ``seconds`` after one warm-up call."""
    fn()
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return dt / n


def search_costs(sizes: list[int], dims: int, queries: int, seconds: float) -> list[dict]:
    from learn.retrieval import normalize, search

    rng = np.random.default_rng(0)
    rows = []
    for n in sizes:
        raw = rng.standard_normal((n, dims), dtype=np.float32)
        db = normalize(raw, np.zeros((1, dims), np.float32))
        del raw
        q = db[rng.integers(0, n, queries)]
        s = timed(lambda: search(q, db, 4), seconds)  # noqa: B023 - called within the iteration
        rows.append({"dims": dims, "n_db": n, "db_bytes": int(db.nbytes + n * 16),
                     "search_ms_per_query": 1e3 * s / queries})
        print(f"  dims {dims:4d}  N {n:>9,d}  memory {rows[-1]['db_bytes'] / 2**20:9.1f} MiB  "
              f"search {rows[-1]['search_ms_per_query']:8.3f} ms/query", flush=True)
    return rows


def descriptor_cost(seconds: float) -> float:
    from learn.retrieval import Describer

    images = (np.random.default_rng(1).random((256, 2, 60, 80)) < 0.3).astype(np.float32)
    d = Describer("thumb", ("edges", "faces"))
    return 1e3 * timed(lambda: d(images), seconds) / len(images)


def regressor_cost(arch: str, hw: tuple[int, int], seconds: float) -> dict:
    import torch

    from learn.models import build_model, count_parameters

    model = build_model(arch, 2).eval()
    x = torch.rand(256, 2, *hw)

    def run() -> None:
        with torch.inference_mode():
            model(x)

    ms = 1e3 * timed(run, seconds) / len(x)
    return {"arch": arch, "image": f"{hw[1]}x{hw[0]}", "inference_ms_per_image": ms,
            "model_bytes": 4 * count_parameters(model)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="1000,10000,100000,300000", help="database sizes (comma-separated)")
    p.add_argument("--dims", default="600,128", help="descriptor lengths (thumb of edges+faces, learned)")
    p.add_argument("--queries", type=int, default=512)
    p.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    p.add_argument("--archs", default="resnet18-w0.25,resnet50")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads for search and regressor alike (1: steady on a shared machine)")
    p.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)

    sizes = [int(s) for s in args.sizes.split(",")]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print("exact search, top-4:")
    search = [r for d in args.dims.split(",") for r in search_costs(sizes, int(d), args.queries, args.seconds)]
    desc = descriptor_cost(args.seconds)
    print(f"thumb descriptor (edges+faces 80x60 -> 600): {desc:.4f} ms/image")
    print("regressor (model alone, batches of 256):")
    reg = []
    for arch in args.archs.split(","):
        for hw in ((60, 80), (120, 160)):
            r = regressor_cost(arch, hw, args.seconds)
            reg.append(r)
            print(f"  {arch:16s} {r['image']:8s} {r['inference_ms_per_image']:8.3f} ms/image  "
                  f"model {r['model_bytes'] / 2**20:7.1f} MiB", flush=True)
    if args.out:
        args.out.write_text(json.dumps({"search": search, "thumb_descriptor_ms_per_image": desc,
                                        "regressor": reg}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
