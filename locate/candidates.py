"""Where to look: the one narrow interface between a map and the localizer (:mod:`locate.engine`).

A map (an AOI run, an index) supplies only :class:`Candidates` for a query and an optional prior: seed
poses with scores, each row labelled with the channel that proposed it and the tile whose scene holds it.
Everything after that (verification, refinement, confidence, the prediction row, the figure) is the same
code for every map.

A map's candidates come from **channels**: callables ``channel(query, prior, k) -> Candidates`` each
returning its own ranked list (best first). :func:`fuse` merges them by reciprocal rank (RRF: a row's
fused score is the sum over channels of ``1 / (RRF_K + rank)``), keeping each row's best channel as its
``source``, so a new channel (the skyline, a photo-trained descriptor) plugs in by being appended to the
map's list, nothing else. :func:`truth_rank` is the rank of the first candidate near a known truth (the
candidate stage's recall@K and the miss accounting of :mod:`locate.run`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from citygeo.angles import angle_diff_deg

RRF_K = 60.0
"""The reciprocal-rank constant (Cormack et al. 2009): ranks beyond a few dozen weigh alike."""
NEAR_M = 5.0
"""A candidate within this distance of the truth holds it (the 5 m of "within 5 m")."""
RECALL_AT = (1, 5, 25, 100)
"""The K of the candidate stage's recall@K in ``metrics.json``."""


@dataclass
class Candidates:
    """Seed poses for one query, best first.

    ``poses`` (n, 4 to 7: x, y, yaw, pitch[, z, roll, fov]; :data:`locate.search.POSE_COLUMNS`), ``scores``
    (n,: higher is better, comparable within a channel only), ``source`` (n,: the channel of each row, e.g.
    ``network``, ``thumb``, ``descriptor``, ``skyline``) and ``tile`` (n,: the index tile whose scene holds
    the row; 0 for an AOI). ``note``: why there are none, where there are none.
    """

    poses: np.ndarray
    scores: np.ndarray
    source: np.ndarray
    tile: np.ndarray
    note: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        p = np.asarray(self.poses, np.float64)
        self.poses = p.reshape(0, 4) if p.size == 0 else np.atleast_2d(p)
        n = len(self.poses)
        self.scores = np.asarray(self.scores, np.float64).reshape(n)
        self.source = np.asarray(self.source, dtype=object).reshape(n)
        self.tile = np.asarray(self.tile, np.int64).reshape(n)

    @staticmethod
    def empty(note: str | None = None) -> Candidates:
        return Candidates(np.zeros((0, 4)), np.zeros(0), np.zeros(0, object), np.zeros(0, np.int64), note)

    @staticmethod
    def of(poses: np.ndarray, scores: np.ndarray | None, source: str, tile: np.ndarray | int = 0) -> Candidates:
        """One channel's candidates (``scores`` default: descending by rank)."""
        p = np.atleast_2d(np.asarray(poses, np.float64))
        ok = np.isfinite(p[:, :4]).all(axis=1) if len(p) else np.zeros(0, bool)
        n = len(p)
        s = -np.arange(n, dtype=np.float64) if scores is None else np.asarray(scores, np.float64).reshape(n)
        t = np.broadcast_to(np.asarray(tile, np.int64), (n,))
        return Candidates(p[ok], s[ok], np.full(int(ok.sum()), source, object), t[ok])

    def __len__(self) -> int:
        return len(self.poses)

    def head(self, k: int) -> Candidates:
        return Candidates(self.poses[:k], self.scores[:k], self.source[:k], self.tile[:k], self.note, self.extra)

    def channels(self) -> dict[str, int]:
        """How many rows each channel proposed."""
        names, counts = np.unique(self.source.astype(str), return_counts=True)
        return {str(n): int(c) for n, c in zip(names, counts, strict=True)}


Channel = Callable[[Any, Any, int], Candidates]
"""A candidate channel: ``(query, prior or None, k) -> Candidates`` ranked best first."""


def fuse(lists: Sequence[Candidates], k: int, *, same_m: float = 1.0, same_deg: float = 10.0) -> Candidates:
    """Reciprocal-rank fusion of channels' ranked lists into one list of at most ``k`` rows.

    Rows of different channels within ``same_m`` metres and ``same_deg`` degrees of yaw are one place (their
    reciprocal ranks add up; the first channel's pose is kept). One list is returned as it is (cut to ``k``).
    """
    notes = [c.note for c in lists if c.note]
    lists = [c for c in lists if len(c)]
    if not lists:
        return Candidates.empty(notes[0] if notes else None)
    if len(lists) == 1:
        return lists[0].head(k)
    rows: list[tuple[np.ndarray, str, int]] = []
    fused: list[float] = []
    total = sum(len(c) for c in lists)
    xy = np.zeros((total, 2))
    yaw = np.zeros(total)
    for c in lists:
        for rank in range(len(c)):
            p = c.poses[rank]
            rr = 1.0 / (RRF_K + rank + 1)
            n = len(rows)
            same = (np.hypot(xy[:n, 0] - p[0], xy[:n, 1] - p[1]) <= same_m) & (
                angle_diff_deg(yaw[:n], p[2]) <= same_deg)
            if same.any():
                fused[int(np.argmax(same))] += rr  # the first such row, as before
            else:
                rows.append((p, str(c.source[rank]), int(c.tile[rank])))
                fused.append(rr)
                xy[n], yaw[n] = p[:2], p[2]
    order = np.argsort(-np.asarray(fused), kind="stable")[:k]
    width = max(len(r[0]) for r in rows)
    poses = np.full((len(order), width), np.nan)
    for i, j in enumerate(order):
        poses[i, :len(rows[j][0])] = rows[j][0]
    return Candidates(poses, np.asarray(fused)[order], np.array([rows[j][1] for j in order], object),
                      np.array([rows[j][2] for j in order], np.int64))


def truth_rank(poses: np.ndarray, x: float, y: float, near_m: float = NEAR_M) -> int | None:
    """The 1-based rank of the first pose less than ``near_m`` from the truth (None: none is)."""
    p = np.asarray(poses, np.float64)
    if len(p) == 0 or not (np.isfinite(x) and np.isfinite(y)):
        return None
    hit = np.flatnonzero(np.hypot(p[:, 0] - x, p[:, 1] - y) < near_m)
    return int(hit[0]) + 1 if len(hit) else None


def recall_at(ranks: Sequence[int | None], ks: Sequence[int] = RECALL_AT) -> dict[str, float]:
    """``recall@K``: the share of queries whose truth is among the first K candidates."""
    r = np.array([np.inf if v is None else v for v in ranks], np.float64)
    return {f"recall@{k}": float(np.mean(r <= k)) if len(r) else float("nan") for k in ks}
