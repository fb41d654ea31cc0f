"""Search over a city's view descriptors: exact (numpy or faiss) or inverted-file (faiss IVF), and recall@k.

:class:`PlaceIndex` holds unit descriptors (n, d) float32 and answers top-k inner-product queries:

* ``numpy``: one matrix product per block of queries and ``argpartition`` (exact);
* ``faiss-flat``: faiss's ``IndexFlatIP`` (exact, SIMD kernels and its own top-k heap);
* ``faiss-ivf``: ``IndexIVFFlat`` with ``nlist`` k-means cells (4 sqrt(n)), ``nprobe`` (32) of them visited per query
  (approximate: a query whose true neighbours fall in unvisited cells misses them).

``auto`` picks ``numpy`` below :data:`IVF_FROM` descriptors and ``faiss-ivf`` from there. Measured on 2
shared cores (``bench/index_scale.py``, 256 queries a call): exact search is a matrix product, and numpy's
BLAS beat faiss's one-thread flat index (20 against 46 ms a query at 100K, 223 against 338 at 1M); the IVF
index answered in 1-3 ms, 85x faster at 1M, and its cost grows with ``nprobe * n / nlist`` instead of ``n``,
so it is what makes a city-sized database searchable (``docs/scale-out.md``). faiss runs on one
thread (``faiss.omp_set_num_threads(1)``): on a shared machine its OpenMP threads thrash like torch's.

:meth:`PlaceIndex.search_rows` is the exact search within a subset of rows (a GPS prior's disc), a matrix
product over those rows alone.

:func:`recall_at_k`: the share of queries with at least one of their first ``k`` results within
``radius_m`` metres of the query's position (and, with ``yaw_deg``, within that many degrees of its yaw).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from citygeo.angles import angle_diff_deg
from citygeo.errors import CityGeoError
from citygeo.io import atomic_path

BACKENDS = ("auto", "numpy", "faiss-flat", "faiss-ivf")
IVF_FROM = 1_000_000
"""``auto`` uses an IVF index from this many descriptors (exact search below it)."""
QUERY_BLOCK = 256


def _faiss() -> Any:
    import faiss

    faiss.omp_set_num_threads(1)
    return faiss


class PlaceIndex:
    """Top-k search over unit descriptors (see the module doc)."""

    def __init__(self, descriptors: np.ndarray, backend: str = "auto", nlist: int | None = None,
                 nprobe: int = 32, index: Any = None) -> None:
        if backend not in BACKENDS:
            raise CityGeoError(f"retrieval backend {backend!r}: use {', '.join(BACKENDS)}")
        self.db = np.ascontiguousarray(descriptors, np.float32)
        if self.db.ndim != 2 or len(self.db) == 0:
            raise CityGeoError("the retrieval database is empty")
        if backend == "auto":
            backend = "faiss-ivf" if len(self.db) >= IVF_FROM else "numpy"
        self.backend = backend
        self.nlist = int(nlist or max(16, int(4 * np.sqrt(len(self.db)))))
        self.nprobe = int(nprobe)
        self.index = index
        if self.index is None and backend != "numpy":
            self.index = self._build()
        if backend == "faiss-ivf":
            self.index.nprobe = self.nprobe

    def _build(self) -> Any:
        faiss = _faiss()
        d = self.db.shape[1]
        if self.backend == "faiss-flat":
            index = faiss.IndexFlatIP(d)
        else:
            quantizer = faiss.IndexFlatIP(d)
            index = faiss.IndexIVFFlat(quantizer, d, min(self.nlist, len(self.db)), faiss.METRIC_INNER_PRODUCT)
            rng = np.random.default_rng(0)
            sample = self.db[rng.choice(len(self.db), min(len(self.db), 64 * self.nlist), replace=False)]
            index.train(sample)
        index.add(self.db)
        return index

    def __len__(self) -> int:
        return len(self.db)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Similarities and rows (m, k) of the ``k`` best matches of each query, best first (-1: none)."""
        q = np.ascontiguousarray(np.atleast_2d(queries), np.float32)
        k = int(min(k, len(self.db)))
        if self.backend != "numpy":
            sims, rows = self.index.search(q, k)
            return sims, rows.astype(np.int64)
        sims = np.empty((len(q), k), np.float32)
        rows = np.empty((len(q), k), np.int64)
        for s in range(0, len(q), QUERY_BLOCK):
            block = q[s:s + QUERY_BLOCK] @ self.db.T
            top = np.argpartition(-block, k - 1, axis=1)[:, :k] if k < block.shape[1] else \
                np.broadcast_to(np.arange(block.shape[1]), block.shape).copy()
            val = np.take_along_axis(block, top, axis=1)
            order = np.argsort(-val, axis=1, kind="stable")
            rows[s:s + len(block)] = np.take_along_axis(top, order, axis=1)
            sims[s:s + len(block)] = np.take_along_axis(val, order, axis=1)
        return sims, rows

    def search_rows(self, query: np.ndarray, rows: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` best of ``rows`` for one query (exact): similarities and rows, best first."""
        rows = np.asarray(rows, np.int64)
        if len(rows) == 0:
            return np.zeros(0, np.float32), rows
        sims = self.db[rows] @ np.asarray(query, np.float32).ravel()
        k = min(int(k), len(rows))
        top = np.argpartition(-sims, k - 1)[:k] if k < len(rows) else np.arange(len(rows))
        top = top[np.argsort(-sims[top], kind="stable")]
        return sims[top], rows[top]

    def save(self, path: str | Path) -> None:
        """The faiss index (IVF: its trained cells) to ``path``; nothing for an exact index, which is rebuilt
        from the descriptors in a fraction of a second."""
        if self.backend != "faiss-ivf":
            return
        faiss = _faiss()
        with atomic_path(path) as tmp:
            faiss.write_index(self.index, str(tmp))

    @staticmethod
    def load(descriptors: np.ndarray, backend: str, path: str | Path | None, nlist: int | None = None,
             nprobe: int = 32) -> PlaceIndex:
        """The index of :meth:`save` (an IVF index read from ``path``, an exact one rebuilt)."""
        index = None
        if backend == "faiss-ivf" and path is not None and Path(path).is_file():
            index = _faiss().read_index(str(path))
            if index.ntotal != len(descriptors):
                raise CityGeoError(f"{path}: holds {index.ntotal} descriptors, the index {len(descriptors)}; "
                                   "rebuild the index")
        return PlaceIndex(descriptors, backend, nlist, nprobe, index)


def recall_at_k(rows: np.ndarray, db_xy: np.ndarray, db_yaw: np.ndarray, q_xy: np.ndarray, q_yaw: np.ndarray,
                ks: tuple[int, ...] = (1, 5, 25), radius_m: float = 5.0, yaw_deg: float | None = None
                ) -> dict[str, float]:
    """``{"recall@k": share}`` for each ``k`` (see the module doc); ``rows`` (m, K) best first."""
    rows = np.asarray(rows, np.int64)
    ok = rows >= 0
    safe = np.where(ok, rows, 0)
    hit = ok & (np.hypot(db_xy[safe, 0] - q_xy[:, :1], db_xy[safe, 1] - q_xy[:, 1:2]) < radius_m)
    if yaw_deg is not None:
        d = angle_diff_deg(db_yaw[safe], q_yaw[:, None])
        hit &= d <= yaw_deg
    return {f"recall@{k}": float(hit[:, :k].any(axis=1).mean()) if len(hit) else float("nan") for k in ks}
