"""Candidate places from several retrieval channels: one ranking per channel over the index's positions, fused
by reciprocal rank (Cormack et al. 2009).

A channel ranks **positions** (the index's grid points, the rows of ``skyline/positions.parquet``), each with
a yaw: the descriptor's ranked views become positions by first occurrence (:func:`positions_from_views`),
the skyline ranks positions directly. :func:`fuse` scores a position ``sum_c w_c / (k0 + rank_c)`` over the
channels that ranked it (rank from 1) and keeps, per position, the yaw of the channel that ranked it best;
a position any channel retrieved is in the fused list (nothing retrieved is dropped before it is scored).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

RRF_K = 60.0
"""The reciprocal-rank constant (the usual 60: the first ranks of each channel weigh alike)."""


@dataclass
class Ranking:
    """One channel's positions (indices into the position table), best first, with a yaw each."""

    positions: np.ndarray
    yaw_deg: np.ndarray
    name: str = ""

    def __len__(self) -> int:
        return len(self.positions)


class PositionLookup:
    """Index positions by their coordinates: the position of a view at ``(x, y)``."""

    def __init__(self, xy: np.ndarray, decimals: int = 2) -> None:
        self.decimals = decimals
        key = np.round(np.asarray(xy, np.float64), decimals)
        self._map = {(float(a), float(b)): i for i, (a, b) in enumerate(key)}

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        key = np.round(np.asarray(xy, np.float64), self.decimals)
        return np.array([self._map.get((float(a), float(b)), -1) for a, b in key], np.int64)


def positions_from_views(view_rows: np.ndarray, view_position: np.ndarray, view_yaw: np.ndarray,
                         name: str = "descriptor") -> Ranking:
    """A ranking of positions from ranked database views (``view_rows`` best first, -1 for none): each
    position at its first view's rank, with that view's yaw."""
    rows = np.asarray(view_rows, np.int64)
    rows = rows[rows >= 0]
    pos = np.asarray(view_position)[rows]
    keep = pos >= 0
    rows, pos = rows[keep], pos[keep]
    _, first = np.unique(pos, return_index=True)
    first = np.sort(first)
    return Ranking(pos[first], np.asarray(view_yaw, np.float64)[rows[first]], name)


def fuse(rankings: Sequence[Ranking], weights: Sequence[float] | None = None, k0: float = RRF_K,
         limit: int | None = None) -> Ranking:
    """Reciprocal-rank fusion of channel rankings (see the module doc); ``limit``: the first that many."""
    w = [1.0] * len(rankings) if weights is None else list(weights)
    score: dict[int, float] = {}
    best: dict[int, tuple[int, float]] = {}
    for r, wc in zip(rankings, w, strict=True):
        for rank, (p, yaw) in enumerate(zip(r.positions.tolist(), r.yaw_deg.tolist(), strict=True), start=1):
            score[p] = score.get(p, 0.0) + wc / (k0 + rank)
            if p not in best or rank < best[p][0]:
                best[p] = (rank, yaw)
    order = sorted(score, key=lambda p: (-score[p], best[p][0], p))
    if limit is not None:
        order = order[:limit]
    return Ranking(np.array(order, np.int64), np.array([best[p][1] for p in order], np.float64), "fused")


def recall_at(rankings: Sequence[Ranking], xy: np.ndarray, truth_xy: np.ndarray,
              ks: Sequence[int] = (1, 5, 25, 100), radius_m: float = 5.0) -> dict[str, float]:
    """``{"recall@k": share}``: the share of queries whose ranking holds a position within ``radius_m`` of
    the truth among its first ``k``."""
    first = np.full(len(rankings), np.inf)
    for i, (r, t) in enumerate(zip(rankings, np.asarray(truth_xy, np.float64), strict=True)):
        if len(r):
            d = np.hypot(*(np.asarray(xy)[r.positions] - t).T)
            hit = np.flatnonzero(d < radius_m)
            if len(hit):
                first[i] = hit[0]
    n = max(len(rankings), 1)
    return {f"recall@{k}": float(np.sum(first < k) / n) for k in ks}
