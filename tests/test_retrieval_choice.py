"""The retrieval choice from measurements (:func:`learn.place_index.choose_retrieval`), IVF-PQ with re-ranking,
the float16 store and the one nprobe (no timing is asserted: the rows below are made-up measurements)."""

from __future__ import annotations

import numpy as np
import pytest

from learn import place_index
from learn.place_index import NPROBE, PlaceIndex, RetrievalChoice, choose_retrieval, load_descriptors, nlist_for

# made-up measurements: exact search is fastest at 1e5, IVF-Flat at 1e6, IVF-PQ at 1e7; nprobe 8 misses
ROWS = [
    {"n": 100_000, "backend": "numpy", "recall_at_25": 1.0, "ms_per_query": 1.0, "bytes_per_row": 512},
    {"n": 100_000, "backend": "faiss-ivf", "nprobe": 32, "recall_at_25": 0.99, "ms_per_query": 1.5,
     "bytes_per_row": 520},
    {"n": 1_000_000, "backend": "numpy", "recall_at_25": 1.0, "ms_per_query": 10.0, "bytes_per_row": 512},
    {"n": 1_000_000, "backend": "faiss-ivf", "nprobe": 8, "recall_at_25": 0.90, "ms_per_query": 0.5,
     "bytes_per_row": 520},
    {"n": 1_000_000, "backend": "faiss-ivf", "nprobe": 32, "recall_at_25": 0.98, "ms_per_query": 2.0,
     "bytes_per_row": 520},
    {"n": 1_000_000, "backend": "faiss-ivfpq", "nprobe": 32, "pq_m": 32, "recall_at_25": 0.97,
     "ms_per_query": 3.0, "bytes_per_row": 40},
    {"n": 10_000_000, "backend": "numpy", "recall_at_25": 1.0, "ms_per_query": 100.0, "bytes_per_row": 512},
    {"n": 10_000_000, "backend": "faiss-ivfpq", "nprobe": 64, "pq_m": 16, "recall_at_25": 0.96,
     "ms_per_query": 4.0, "bytes_per_row": 24},
]


def test_exact_below_the_measured_crossover_ivf_above():
    assert choose_retrieval(50_000, ROWS).backend == "numpy"
    assert choose_retrieval(200_000, ROWS).backend == "numpy"  # nearer 1e5 than 1e6 in log scale
    c = choose_retrieval(800_000, ROWS)
    assert c == RetrievalChoice("faiss-ivf", nlist_for(800_000), 32, None, c.why)  # nprobe 8 misses recall
    assert "n=1000000" in c.why
    big = choose_retrieval(30_000_000, ROWS)  # above the largest measured size: its row
    assert (big.backend, big.nprobe, big.pq_m) == ("faiss-ivfpq", 64, 16)


def test_the_recall_floor_and_the_memory_budget_decide():
    assert choose_retrieval(1_000_000, ROWS, recall_min=0.85).nprobe == 8
    assert choose_retrieval(1_000_000, ROWS, recall_min=0.999).backend == "numpy"
    # 1e6 rows in 100 MB: only the PQ codes fit
    c = choose_retrieval(1_000_000, ROWS, max_bytes=100e6)
    assert (c.backend, c.pq_m) == ("faiss-ivfpq", 32)


def test_no_measurements_is_exact_search():
    assert choose_retrieval(10**8, []).backend == "numpy"
    assert choose_retrieval(0, ROWS).backend == "numpy"


def test_auto_follows_the_module_measurements(monkeypatch):
    monkeypatch.setattr(place_index, "MEASURED", tuple(r for r in ROWS if r["n"] == 1_000_000))
    rng = np.random.default_rng(0)
    db = rng.standard_normal((5000, 16)).astype(np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    idx = PlaceIndex(db)
    assert idx.backend == "faiss-ivf" and idx.nprobe == 32 and idx.index.nprobe == 32
    r = idx.retrieval()
    assert r["backend"] == "faiss-ivf" and r["nlist"] == nlist_for(5000) and r["nprobe"] == 32 and r["why"]


def _clustered(n: int, d: int = 32, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((64, d))
    x = centres[rng.integers(0, 64, n)] + 0.3 * rng.standard_normal((n, d))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def test_ivfpq_reranked_finds_the_exact_neighbours(tmp_path):
    db = _clustered(4000, d=16)
    q = db[:50] + 0.05 * _clustered(50, d=16, seed=1)
    _, exact = PlaceIndex(db, "numpy").search(q, 10)
    pq = PlaceIndex(db, "faiss-ivfpq", nlist=32, nprobe=32, pq_m=8)  # every cell: only the codes can miss
    sims, rows = pq.search(q, 10)
    assert rows.shape == (50, 10) and np.all(np.diff(sims, axis=1) <= 1e-6)  # best first, exact similarities
    np.testing.assert_allclose(sims, np.einsum("qkd,qd->qk", db[rows], q), rtol=1e-5, atol=1e-6)
    recall = np.mean([len(set(a) & set(b)) / 10 for a, b in zip(rows, exact, strict=True)])
    assert recall > 0.9
    pq.save(tmp_path / "f.index")
    back = PlaceIndex.from_meta(db, pq.retrieval(), tmp_path / "f.index")
    assert back.backend == "faiss-ivfpq" and back.pq_m == 8 and back.nprobe == 32
    np.testing.assert_array_equal(back.search(q, 10)[1], rows)


def test_one_nprobe_and_the_stored_one_wins(tmp_path):
    db = _clustered(5000)
    ivf = PlaceIndex(db, "faiss-ivf")
    assert ivf.nprobe == NPROBE
    ivf.save(tmp_path / "f.index")
    assert PlaceIndex.from_meta(db, {"backend": "faiss-ivf", "nlist": ivf.nlist, "nprobe": 7},
                                tmp_path / "f.index").index.nprobe == 7
    assert PlaceIndex.from_meta(db, {"backend": "faiss-ivf"}, tmp_path / "f.index").nprobe == NPROBE


def test_float16_store_round_trip(tmp_path):
    db = _clustered(3000)
    place_index.store_descriptors(tmp_path / "d.npy", db)
    assert np.load(tmp_path / "d.npy").dtype == np.float16
    back = load_descriptors(tmp_path / "d.npy")
    assert back.dtype == np.float32 and np.abs(back - db).max() < 1e-3
    np.save(tmp_path / "old.npy", db)  # an older index's float32
    np.testing.assert_array_equal(load_descriptors(tmp_path / "old.npy"), db)


def test_a_pq_that_does_not_divide_the_dimensions_is_one_error():
    from citygeo.errors import CityGeoError

    with pytest.raises(CityGeoError, match="sub-quantizers"):
        PlaceIndex(_clustered(2000, d=30), "faiss-ivfpq", pq_m=8)
