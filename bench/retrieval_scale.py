"""Benchmark: retrieval over place descriptors at district and city sizes (10^5-10^7 rows).

The rows are an index's own descriptors (``--db INDEX``: ``database/descriptors.npy``); beyond the index's size
(and for every size above it) the database is the real rows **plus rows drawn from a Gaussian mixture fitted to
them** (k-means means, per-cluster diagonal variances, weights by cluster size, each draw L2-normalised): the
city-sized figures are on synthetic rows that follow the real ones' clusters, not on built views. The queries
are 256 real rows held out of the database (their grid neighbours stay in it), so a query's neighbours are as
near as a real query's.

For each size: exact search (numpy: one matrix product a block; above ``--exact-in-memory`` rows it streams the
rows in chunks, which is the ground truth and the exact cost), IVF-Flat and IVF-PQ (``PQ_M`` bytes a row, its
``REFINE * k`` candidates re-ranked by the stored descriptors) at several nprobe: recall@25 against exact search
(the share of the exact top 25 found), ms per query on one thread (256 queries a call), bytes per row in memory,
build seconds. The float16 storage's effect on the exact ranking is measured at the real size. IVF-Flat is not
built above ``--flat-max`` rows (its float32 copy would not fit this shared machine's memory).

``--write-measured`` writes the rows into ``learn/retrieval_measured.py`` (what
:func:`learn.place_index.choose_retrieval` picks from). JSON in ``bench/out/retrieval_scale.json``.
Run: ``.venv/bin/python bench/retrieval_scale.py --db INDEX [--sizes 1e5,1e6,1e7]``.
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

K = 25
NQ = 256


class Mixture:
    """A diagonal Gaussian mixture fitted to unit rows (k-means, then per-cluster variance)."""

    def __init__(self, rows: np.ndarray, k: int = 256, seed: int = 0) -> None:
        import faiss

        d = rows.shape[1]
        km = faiss.Kmeans(d, k, niter=20, seed=seed, spherical=True)
        km.train(np.ascontiguousarray(rows, np.float32))
        _, a = km.index.search(np.ascontiguousarray(rows, np.float32), 1)
        a = a.ravel()
        self.mean = np.zeros((k, d), np.float32)
        self.std = np.zeros((k, d), np.float32)
        w = np.bincount(a, minlength=k).astype(np.float64)
        for c in range(k):
            m = rows[a == c]
            if len(m):
                self.mean[c] = m.mean(0)
                self.std[c] = m.std(0) if len(m) > 1 else rows.std(0)
        self.w = w / w.sum()

    def draw(self, n: int, seed: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        c = rng.choice(len(self.w), n, p=self.w)
        x = self.mean[c] + self.std[c] * rng.standard_normal((n, self.mean.shape[1]), np.float32)
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        return x.astype(np.float32)


class Rows:
    """The database of one size: ``real`` rows first, then mixture draws in chunks (made again on demand)."""

    def __init__(self, real: np.ndarray, n: int, mix: Mixture, chunk: int = 500_000) -> None:
        self.real, self.n, self.mix, self.chunk = real[:n], n, mix, chunk

    def chunks(self):
        yield 0, self.real
        lo = len(self.real)
        while lo < self.n:
            hi = min(self.n, lo + self.chunk)
            yield lo, self.mix.draw(hi - lo, seed=lo)
            lo = hi

    def array(self) -> np.ndarray:
        return np.concatenate([c for _, c in self.chunks()])


def exact(rows: Rows, q: np.ndarray, k: int = K) -> tuple[np.ndarray, float]:
    """Exact top-k rows (streamed over the chunks) and ms per query (the matrix products and top-k only)."""
    best_s = np.full((len(q), k), -np.inf, np.float32)
    best_r = np.full((len(q), k), -1, np.int64)
    spent = 0.0
    for lo, c in rows.chunks():
        t0 = time.perf_counter()
        s = q @ c.T
        kk = min(k, s.shape[1])
        top = np.argpartition(-s, kk - 1, axis=1)[:, :kk]
        s_all = np.concatenate([best_s, np.take_along_axis(s, top, 1)], 1)
        r_all = np.concatenate([best_r, top + lo], 1)
        o = np.argsort(-s_all, axis=1, kind="stable")[:, :k]
        best_s, best_r = np.take_along_axis(s_all, o, 1), np.take_along_axis(r_all, o, 1)
        spent += time.perf_counter() - t0
    return best_r, 1e3 * spent / len(q)


def overlap(found: np.ndarray, truth: np.ndarray, k: int = K) -> float:
    return float(np.mean([len(set(a[:k]) & set(b[:k])) / k for a, b in zip(found, truth, strict=True)]))


def ivf_rows(rows: Rows, q: np.ndarray, truth: np.ndarray, backend: str, nlist: int, nprobes: list[int],
             db: np.ndarray | None) -> list[dict]:
    """IVF-Flat / IVF-PQ of ``rows`` built through :class:`learn.place_index.PlaceIndex` where the rows fit
    (``db``), else the same faiss index filled chunk by chunk (IVF-PQ re-ranked through the same code)."""
    import faiss

    from learn.place_index import PQ_M, REFINE, PlaceIndex, _rerank

    t0 = time.perf_counter()
    if db is not None:
        pi = PlaceIndex(db, backend, nlist=nlist, nprobe=nprobes[0])
        index = pi.index
    else:
        d = q.shape[1]
        quant = faiss.IndexFlatIP(d)
        index = (faiss.IndexIVFPQ(quant, d, nlist, PQ_M, 8, faiss.METRIC_INNER_PRODUCT) if backend == "faiss-ivfpq"
                 else faiss.IndexIVFFlat(quant, d, nlist, faiss.METRIC_INNER_PRODUCT))
        sample = np.concatenate([rows.real, rows.mix.draw(max(0, 64 * nlist - len(rows.real)), seed=2**31)])
        index.train(sample[: 64 * nlist])
        for _, c in rows.chunks():
            index.add(c)
        pi = None
    build = time.perf_counter() - t0
    code = PQ_M if backend == "faiss-ivfpq" else 4 * q.shape[1]
    out = []
    for p in nprobes:
        index.nprobe = p
        t1 = time.perf_counter()
        if pi is not None:
            pi.nprobe = p
            _, found = pi.search(q, K)
        elif backend == "faiss-ivfpq":
            _, cand = index.search(q, REFINE * K)
            # the re-ranking reads the candidates' stored rows: made again from their chunks here
            found = _rerank_streamed(rows, q, cand.astype(np.int64), _rerank)
        else:
            _, found = index.search(q, K)
        ms = 1e3 * (time.perf_counter() - t1) / len(q)
        out.append({"backend": backend, "nlist": nlist, "nprobe": p,
                    "pq_m": PQ_M if backend == "faiss-ivfpq" else None, "recall_at_25": round(overlap(found, truth), 4),
                    "ms_per_query": round(ms, 3), "bytes_per_row": code + 8, "build_s": round(build, 1)})
    return out


def _rerank_streamed(rows: Rows, q: np.ndarray, cand: np.ndarray, rerank) -> np.ndarray:
    need = np.unique(cand[cand >= 0])
    vec = {}
    for lo, c in rows.chunks():
        sel = need[(need >= lo) & (need < lo + len(c))]
        for r in sel:
            vec[int(r)] = c[r - lo]
    d = q.shape[1]
    table = np.zeros((len(need) + 1, d), np.float32)
    pos = {r: i for i, r in enumerate(need)}
    for r, i in pos.items():
        table[i] = vec[int(r)]
    local = np.where(cand >= 0, np.vectorize(lambda r: pos.get(int(r), len(need)))(cand), -1)
    _, rr = rerank(table, q, local, K)
    back = np.append(need, -1)
    return np.where(rr >= 0, back[np.where(rr >= 0, rr, len(need))], -1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--db", type=Path, required=True, help="an index whose database/descriptors.npy are the real rows")
    ap.add_argument("--sizes", default="1e5,1e6,1e7")
    ap.add_argument("--nprobes", default="8,16,32,64")
    ap.add_argument("--flat-max", type=float, default=3e6, help="largest size with an IVF-Flat index")
    ap.add_argument("--exact-in-memory", type=float, default=2e6)
    ap.add_argument("--nlist-max", type=int, default=4096, help="cap of nlist (k-means cost on 2 cores)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "retrieval_scale.json")
    ap.add_argument("--write-measured", action="store_true", help="write the rows into learn/retrieval_measured.py")
    args = ap.parse_args()
    import faiss

    from learn.place_index import nlist_for

    faiss.omp_set_num_threads(1)
    real = np.load(args.db / "database" / "descriptors.npy").astype(np.float32)
    real /= np.linalg.norm(real, axis=1, keepdims=True)
    rng = np.random.default_rng(0)
    held = rng.choice(len(real), NQ, replace=False)
    q = real[held]
    keep = np.setdiff1d(np.arange(len(real)), held)
    real = real[rng.permutation(keep)]
    t0 = time.perf_counter()
    mix = Mixture(real, k=max(4, min(256, len(real) // 39)))
    result = {"db": str(args.db), "real_rows": len(real), "queries": NQ, "k": K,
              "mixture": {"components": len(mix.w), "fit_s": round(time.perf_counter() - t0, 1)}, "sizes": []}
    # float16 storage against float32, exact search over the real rows
    r32, _ = exact(Rows(real, len(real), mix), q)
    r16, _ = exact(Rows(real.astype(np.float16).astype(np.float32), len(real), mix), q)
    result["float16_recall_at_25"] = round(overlap(r16, r32), 4)
    print(json.dumps({"real_rows": len(real), "float16_recall_at_25": result["float16_recall_at_25"]}), flush=True)
    nprobes = [int(v) for v in args.nprobes.split(",")]
    measured = []
    for n in (int(float(v)) for v in args.sizes.split(",")):
        rows = Rows(real, n, mix)
        db = rows.array() if n <= args.exact_in_memory else None
        truth, ms = exact(rows, q)
        rec = {"n": n, "synthetic_rows": max(0, n - len(real)), "load_average": round(os.getloadavg()[0], 2),
               "rows": [{"backend": "numpy", "recall_at_25": 1.0, "ms_per_query": round(ms, 3),
                         "bytes_per_row": 4 * q.shape[1] + 0, "build_s": 0.0}]}
        nlist = min(nlist_for(n), args.nlist_max)
        for backend in ("faiss-ivf", "faiss-ivfpq"):
            if backend == "faiss-ivf" and n > args.flat_max:
                continue
            rec["rows"] += ivf_rows(rows, q, truth, backend, nlist, nprobes, db)
        for r in rec["rows"]:
            measured.append({"n": n, **{k: r.get(k) for k in ("backend", "nlist", "nprobe", "pq_m", "recall_at_25",
                                                              "ms_per_query", "bytes_per_row")}})
        result["sizes"].append(rec)
        print(json.dumps(rec), flush=True)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))
    if args.write_measured:
        path = ROOT / "learn" / "retrieval_measured.py"
        text = path.read_text()
        head = text[: text.index("ROWS: tuple")]
        body = ",\n".join("    " + json.dumps(m).replace("null", "None") for m in measured)
        path.write_text(head + "ROWS: tuple[dict[str, Any], ...] = (\n" + body + ",\n)\n")


if __name__ == "__main__":
    main()
