"""Retrieval measured on place descriptors: the rows :func:`learn.place_index.choose_retrieval` picks from.

Made by ``bench/retrieval_scale.py`` (see ``docs/scale-out.md``): real descriptors of an index, and beyond its
size rows drawn from a Gaussian mixture fitted to them. Each row: ``n``, ``backend``, ``nprobe``, ``pq_m``,
``recall_at_25`` (the share of exact search's top 25 found), ``ms_per_query`` (one thread, 256 queries a call)
and ``bytes_per_row`` (what the index holds in memory a row).

Measured 2026-12-22 on 2 cores shared with six other engineers' jobs (load average 24-29, so the ms are several
times an idle machine's; the ratios between backends are what the choice uses): the real rows are the 11,505
descriptors of a default-preset index of the Delft 3dfier model (one 250 m tile), and every size above them is
mostly Gaussian-mixture draws (256 components fitted to the real rows). IVF-PQ is 32-byte codes with 4 x k
candidates re-ranked exactly; nlist 1024 (capped: k-means on 2 loaded cores).
"""

from __future__ import annotations

from typing import Any

ROWS: tuple[dict[str, Any], ...] = (
    {"n": 100000, "backend": "numpy", "nlist": None, "nprobe": None, "pq_m": None,
     "recall_at_25": 1.0, "ms_per_query": 34.231, "bytes_per_row": 512},
    {"n": 100000, "backend": "faiss-ivf", "nlist": 1024, "nprobe": 8, "pq_m": None,
     "recall_at_25": 0.8277, "ms_per_query": 2.251, "bytes_per_row": 520},
    {"n": 100000, "backend": "faiss-ivf", "nlist": 1024, "nprobe": 16, "pq_m": None,
     "recall_at_25": 0.9363, "ms_per_query": 3.5, "bytes_per_row": 520},
    {"n": 100000, "backend": "faiss-ivf", "nlist": 1024, "nprobe": 32, "pq_m": None,
     "recall_at_25": 0.9842, "ms_per_query": 6.339, "bytes_per_row": 520},
    {"n": 100000, "backend": "faiss-ivf", "nlist": 1024, "nprobe": 64, "pq_m": None,
     "recall_at_25": 0.9977, "ms_per_query": 9.602, "bytes_per_row": 520},
    {"n": 100000, "backend": "faiss-ivfpq", "nlist": 1024, "nprobe": 8, "pq_m": 32,
     "recall_at_25": 0.8156, "ms_per_query": 0.973, "bytes_per_row": 40},
    {"n": 100000, "backend": "faiss-ivfpq", "nlist": 1024, "nprobe": 16, "pq_m": 32,
     "recall_at_25": 0.9225, "ms_per_query": 1.427, "bytes_per_row": 40},
    {"n": 100000, "backend": "faiss-ivfpq", "nlist": 1024, "nprobe": 32, "pq_m": 32,
     "recall_at_25": 0.9694, "ms_per_query": 1.438, "bytes_per_row": 40},
    {"n": 100000, "backend": "faiss-ivfpq", "nlist": 1024, "nprobe": 64, "pq_m": 32,
     "recall_at_25": 0.9819, "ms_per_query": 2.134, "bytes_per_row": 40},
    {"n": 1000000, "backend": "numpy", "nlist": None, "nprobe": None, "pq_m": None,
     "recall_at_25": 1.0, "ms_per_query": 261.94, "bytes_per_row": 512},
    {"n": 1000000, "backend": "faiss-ivf", "nlist": 1024, "nprobe": 8, "pq_m": None,
     "recall_at_25": 0.8042, "ms_per_query": 8.67, "bytes_per_row": 520},
    {"n": 1000000, "backend": "faiss-ivf", "nlist": 1024, "nprobe": 16, "pq_m": None,
     "recall_at_25": 0.9189, "ms_per_query": 15.103, "bytes_per_row": 520},
    {"n": 1000000, "backend": "faiss-ivf", "nlist": 1024, "nprobe": 32, "pq_m": None,
     "recall_at_25": 0.9786, "ms_per_query": 41.739, "bytes_per_row": 520},
    {"n": 1000000, "backend": "faiss-ivf", "nlist": 1024, "nprobe": 64, "pq_m": None,
     "recall_at_25": 0.9966, "ms_per_query": 90.985, "bytes_per_row": 520},
    {"n": 1000000, "backend": "faiss-ivfpq", "nlist": 1024, "nprobe": 8, "pq_m": 32,
     "recall_at_25": 0.7103, "ms_per_query": 3.168, "bytes_per_row": 40},
    {"n": 1000000, "backend": "faiss-ivfpq", "nlist": 1024, "nprobe": 16, "pq_m": 32,
     "recall_at_25": 0.8106, "ms_per_query": 5.433, "bytes_per_row": 40},
    {"n": 1000000, "backend": "faiss-ivfpq", "nlist": 1024, "nprobe": 32, "pq_m": 32,
     "recall_at_25": 0.8592, "ms_per_query": 8.453, "bytes_per_row": 40},
    {"n": 1000000, "backend": "faiss-ivfpq", "nlist": 1024, "nprobe": 64, "pq_m": 32,
     "recall_at_25": 0.8713, "ms_per_query": 19.173, "bytes_per_row": 40},
)
