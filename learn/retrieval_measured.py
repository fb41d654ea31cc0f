"""Retrieval measured on place descriptors: the rows :func:`learn.place_index.choose_retrieval` picks from.

Made by ``bench/retrieval_scale.py`` (see ``docs/scale-out.md``): real descriptors of an index, and beyond its
size rows drawn from a Gaussian mixture fitted to them. Each row: ``n``, ``backend``, ``nprobe``, ``pq_m``,
``recall_at_25`` (the share of exact search's top 25 found), ``ms_per_query`` (one thread, 256 queries a call)
and ``bytes_per_row`` (what the index holds in memory a row).
"""

from __future__ import annotations

from typing import Any

ROWS: tuple[dict[str, Any], ...] = ()
