"""Search over a city's view descriptors: exact (numpy or faiss) or inverted-file (faiss IVF), and recall@k.

:class:`PlaceIndex` holds unit descriptors (n, d) float32 and answers top-k inner-product queries:

* ``numpy``: one matrix product per block of queries and ``argpartition`` (exact);
* ``faiss-flat``: faiss's ``IndexFlatIP`` (exact, SIMD kernels and its own top-k heap);
* ``faiss-ivf``: ``IndexIVFFlat`` with ``nlist`` k-means cells, ``nprobe`` of them visited per query
  (approximate: a query whose true neighbours fall in unvisited cells misses them);
* ``faiss-ivfpq``: ``IndexIVFPQ``, the same cells with each row stored as ``pq_m`` bytes of product-quantizer
  codes (8 bits each): ``REFINE * k`` candidates by the codes, re-ranked by exact similarity over the stored
  descriptors (which can stay on disk, memory-mapped): the search's memory is 1/16 of float32's.

``auto`` asks :func:`choose_retrieval`: the backend and its parameters are picked from measurements of
recall@25 against exact search and ms per query on place descriptors (:data:`MEASURED`, made by
``bench/retrieval_scale.py``), not from a fixed size. :data:`NPROBE` is the one nprobe of the project; the
choice (``backend``, ``nlist``, ``nprobe``, ``pq_m``) is stored in ``index.json`` (``retrieval``) and read back by
:meth:`PlaceIndex.load`. faiss runs on one thread (``faiss.omp_set_num_threads(1)``): on a shared machine its
OpenMP threads thrash like torch's.

The database is stored as float16 (:func:`store_descriptors`, half of float32's bytes, the ranking unchanged
up to ties: measured in ``bench/retrieval_scale.py``) and searched as float32 in memory.

:meth:`PlaceIndex.search_rows` is the exact search within a subset of rows (a GPS prior's disc), a matrix
product over those rows alone.

:func:`recall_at_k`: the share of queries with at least one of their first ``k`` results within
``radius_m`` metres of the query's position (and, with ``yaw_deg``, within that many degrees of its yaw).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.angles import angle_diff_deg
from citygeo.errors import CityGeoError
from citygeo.io import atomic_path

BACKENDS = ("auto", "numpy", "faiss-flat", "faiss-ivf", "faiss-ivfpq")
NPROBE = 32
"""The IVF cells a query visits: the one nprobe of the project (an index stores its own in ``index.json``)."""
PQ_M = 32
"""IVF-PQ code bytes a row (128-d: 4 dimensions a sub-quantizer)."""
REFINE = 4
"""IVF-PQ: ``REFINE * k`` candidates by the codes, re-ranked by the stored descriptors (exact similarities)."""
NLIST_PER_SQRT = 4.0
"""An IVF index has ``NLIST_PER_SQRT * sqrt(n)`` cells."""
RECALL_MIN = 0.95
"""The recall@25 against exact search an approximate index must reach to be chosen."""
QUERY_BLOCK = 256
STORE_DTYPE = np.float16
"""The dtype of ``descriptors.npy`` in an index (an older index's float32 is read as well)."""

MEASURED: tuple[dict[str, Any], ...] = ()
"""Retrieval measured on place descriptors (``bench/retrieval_scale.py``): one row per size and backend with
``n``, ``backend``, ``nprobe``, ``recall_at_25`` (against exact search), ``ms_per_query`` and ``bytes_per_row``.
Filled in below from :mod:`learn.retrieval_measured`."""


@dataclass(frozen=True)
class RetrievalChoice:
    """The retrieval of an index: backend and its parameters, and why (the measured row it follows)."""

    backend: str
    nlist: int | None = None
    nprobe: int | None = None
    pq_m: int | None = None
    why: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def nlist_for(n: int) -> int:
    """IVF cells for ``n`` rows (:data:`NLIST_PER_SQRT` sqrt(n), at least 16, at most n / 39: faiss wants 39
    training points a cell)."""
    return int(max(1, min(max(16, int(NLIST_PER_SQRT * np.sqrt(n))), n // 39)))


def choose_retrieval(n: int, measured: tuple[dict[str, Any], ...] | list[dict[str, Any]] | None = None,
                     recall_min: float = RECALL_MIN, max_bytes: float | None = None) -> RetrievalChoice:
    """The backend for ``n`` rows from measurements (default :data:`MEASURED`).

    At the measured size nearest to ``n`` (in log scale; above the largest, the largest), the fastest of the
    measured backends whose recall@25 against exact search is at least ``recall_min`` and whose
    ``bytes_per_row * n`` fits ``max_bytes`` (exact search always qualifies on recall). So the switch from
    exact to IVF sits where the measurements cross, and IVF-PQ is chosen where it is faster or where the
    memory budget leaves only it. Without measurements: exact search.
    """
    rows = [r for r in (MEASURED if measured is None else measured) if r.get("ms_per_query") is not None]
    if n <= 0 or not rows:
        return RetrievalChoice("numpy", why="no measurements: exact search")
    sizes = sorted({int(r["n"]) for r in rows})
    near = min(sizes, key=lambda m: abs(np.log(m) - np.log(max(n, 1))))
    cands = []
    for r in rows:
        if int(r["n"]) != near:
            continue
        exact = r["backend"] in ("numpy", "faiss-flat")
        if not exact and float(r.get("recall_at_25", 0.0)) < recall_min:
            continue
        if max_bytes is not None and float(r.get("bytes_per_row", 0)) * n > max_bytes:
            continue
        if not exact and n < 39 * 16:
            continue  # too few rows to train cells
        cands.append(r)
    if not cands:  # nothing fits the budget: the smallest measured
        cands = [min((r for r in rows if int(r["n"]) == near), key=lambda r: float(r.get("bytes_per_row", 0)))]
    best = min(cands, key=lambda r: float(r["ms_per_query"]))
    why = (f"fastest with recall@25 >= {recall_min:g} at the measured n={near}: {best['backend']} "
           f"{float(best['ms_per_query']):.3g} ms a query")
    if best["backend"] in ("numpy", "faiss-flat"):
        return RetrievalChoice(best["backend"], why=why)
    pq = int(best.get("pq_m") or PQ_M) if best["backend"] == "faiss-ivfpq" else None
    nlist = nlist_for(n)
    if best.get("nlist"):  # the measured cells per sqrt(row), scaled to n
        nlist = int(max(1, min(max(16, int(best["nlist"] * np.sqrt(n / near))), n // 39)))
    return RetrievalChoice(best["backend"], nlist, int(best.get("nprobe") or NPROBE), pq, why)


def store_descriptors(path: str | Path, descriptors: np.ndarray) -> None:
    """Write the database's descriptors as :data:`STORE_DTYPE` (``.npy``, atomically)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, np.asarray(descriptors).astype(STORE_DTYPE))


def load_descriptors(path: str | Path) -> np.ndarray:
    """The stored descriptors (float16, or an older index's float32) as float32 for the search."""
    return np.load(path).astype(np.float32)


def _faiss() -> Any:
    import faiss

    faiss.omp_set_num_threads(1)
    return faiss


class PlaceIndex:
    """Top-k search over unit descriptors (see the module doc)."""

    def __init__(self, descriptors: np.ndarray, backend: str = "auto", nlist: int | None = None,
                 nprobe: int | None = None, index: Any = None, pq_m: int | None = None) -> None:
        if backend not in BACKENDS:
            raise CityGeoError(f"retrieval backend {backend!r}: use {', '.join(BACKENDS)}")
        self.db = np.ascontiguousarray(descriptors, np.float32)
        if self.db.ndim != 2 or len(self.db) == 0:
            raise CityGeoError("the retrieval database is empty")
        self.choice = choose_retrieval(len(self.db)) if backend == "auto" else None
        if self.choice is not None:
            backend = self.choice.backend
            nlist, nprobe, pq_m = nlist or self.choice.nlist, nprobe or self.choice.nprobe, pq_m or self.choice.pq_m
        self.backend = backend
        self.nlist = int(nlist or nlist_for(len(self.db)))
        self.nprobe = int(nprobe or NPROBE)
        self.pq_m = int(pq_m or PQ_M) if backend == "faiss-ivfpq" else None
        self.index = index
        if self.index is None and backend != "numpy":
            self.index = self._build()
        if backend in ("faiss-ivf", "faiss-ivfpq"):
            self.index.nprobe = self.nprobe

    def _build(self) -> Any:
        faiss = _faiss()
        d = self.db.shape[1]
        if self.backend == "faiss-flat":
            index = faiss.IndexFlatIP(d)
        else:
            quantizer = faiss.IndexFlatIP(d)
            nlist = min(self.nlist, len(self.db))
            if self.backend == "faiss-ivfpq":
                if d % self.pq_m:
                    raise CityGeoError(f"IVF-PQ: {self.pq_m} sub-quantizers do not divide {d} dimensions")
                index = faiss.IndexIVFPQ(quantizer, d, nlist, self.pq_m, 8, faiss.METRIC_INNER_PRODUCT)
            else:
                index = faiss.IndexIVFFlat(quantizer, d, nlist, faiss.METRIC_INNER_PRODUCT)
            rng = np.random.default_rng(0)
            sample = self.db[np.sort(rng.choice(len(self.db), min(len(self.db), max(64 * self.nlist, 256 * 64)),
                                                replace=False))]
            index.train(sample)
        index.add(self.db)
        return index

    def retrieval(self) -> dict[str, Any]:
        """What ``index.json`` stores of this search (``retrieval``): backend, nlist, nprobe, pq_m and the
        choice's reason."""
        ivf = self.backend in ("faiss-ivf", "faiss-ivfpq")
        return {"backend": self.backend, "nlist": self.nlist if ivf else None, "nprobe": self.nprobe if ivf else None,
                "pq_m": self.pq_m, "why": self.choice.why if self.choice is not None else "asked for"}

    def __len__(self) -> int:
        return len(self.db)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Similarities and rows (m, k) of the ``k`` best matches of each query, best first (-1: none)."""
        q = np.ascontiguousarray(np.atleast_2d(queries), np.float32)
        k = int(min(k, len(self.db)))
        if self.backend == "faiss-ivfpq":
            _, cand = self.index.search(q, min(len(self.db), REFINE * k))
            return _rerank(self.db, q, cand.astype(np.int64), k)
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
        if self.backend not in ("faiss-ivf", "faiss-ivfpq"):
            return
        faiss = _faiss()
        with atomic_path(path) as tmp:
            faiss.write_index(self.index, str(tmp))

    @staticmethod
    def load(descriptors: np.ndarray, backend: str, path: str | Path | None, nlist: int | None = None,
             nprobe: int | None = None, pq_m: int | None = None) -> PlaceIndex:
        """The index of :meth:`save` (an IVF index read from ``path``, an exact one rebuilt); ``nprobe`` None:
        :data:`NPROBE`."""
        index = None
        if backend in ("faiss-ivf", "faiss-ivfpq") and path is not None and Path(path).is_file():
            index = _faiss().read_index(str(path))
            if index.ntotal != len(descriptors):
                raise CityGeoError(f"{path}: holds {index.ntotal} descriptors, the index {len(descriptors)}; "
                                   "rebuild the index")
        return PlaceIndex(descriptors, backend, nlist, nprobe, index, pq_m)

    @staticmethod
    def from_meta(descriptors: np.ndarray, retrieval: dict[str, Any], path: str | Path | None) -> PlaceIndex:
        """The search an index's ``index.json`` ``retrieval`` record describes (its stored nprobe, or
        :data:`NPROBE` for an index that stored none)."""
        r = retrieval or {}
        return PlaceIndex.load(descriptors, r.get("backend", "auto"), path, r.get("nlist"), r.get("nprobe"),
                               r.get("pq_m"))


def _rerank(db: np.ndarray, q: np.ndarray, cand: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` best of each query's candidate rows (-1: none) by exact similarity, best first."""
    ok = cand >= 0
    sims = np.einsum("qkd,qd->qk", db[np.where(ok, cand, 0)], q).astype(np.float32)
    sims[~ok] = -np.inf
    order = np.argsort(-sims, axis=1, kind="stable")[:, :k]
    rows = np.take_along_axis(cand, order, axis=1)
    sims = np.take_along_axis(sims, order, axis=1)
    rows[~np.isfinite(sims)] = -1
    return sims, rows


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



def _read_measured() -> tuple[dict[str, Any], ...]:
    from learn.retrieval_measured import ROWS

    return tuple(ROWS)


MEASURED = _read_measured()
