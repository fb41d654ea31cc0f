"""An index's candidates (:class:`locate.candidates.Candidates`): its retrieval channels, fused by rank.

A channel is a callable ``(query, prior, k) -> Candidates`` (best first), or, for speed, an object with
``many(queries, priors, k) -> list[Candidates]`` too. :class:`IndexCandidates` holds the index's channels
(today one: :class:`DescriptorChannel`) and fuses their lists by reciprocal rank
(:func:`locate.candidates.fuse`); another channel (the skyline, a photo-trained descriptor) is added with
:meth:`IndexCandidates.add`, or by name in :data:`CHANNELS`.

:class:`DescriptorChannel`: the learned descriptor (:mod:`learn.descriptor`) of the query reduced to the
index's view size. Without a prior: the most similar index views over the whole index
(:class:`learn.place_index.PlaceIndex`, faiss). With a prior: the most similar among the views inside the
disc (and heading window), an exact search over those rows alone (:mod:`locate.priors`); a disc with no
view gives no candidates and a note saying so.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from learn.descriptor import describe, descriptor_input
from locate.candidates import Candidates, fuse
from locate.priors import Prior, in_prior

NO_VIEW_IN_PRIOR = "no index view inside the prior's disc (nothing seen from free space there)"


class DescriptorChannel:
    """Descriptor retrieval over an index's database (see the module doc)."""

    name = "descriptor"

    def __init__(self, loc: Any) -> None:
        self.loc = loc
        self._tree: Any = None

    def __call__(self, query: Any, prior: Prior | None, k: int) -> Candidates:
        return self.many([query], [prior], k)[0]

    def many(self, queries: list[Any], priors: list[Prior | None], k: int) -> list[Candidates]:
        if not queries:
            return []
        loc = self.loc
        x = descriptor_input(np.stack([q.edges for q in queries]), np.stack([q.faces for q in queries]), loc.hw)
        desc = describe(loc.model, x)
        db = loc.db
        out: list[Candidates] = [Candidates.empty()] * len(queries)
        free = [i for i, p in enumerate(priors) if p is None]
        if free:
            sims, rows = db.search.search(desc[free], k)
            for j, i in enumerate(free):
                ok = rows[j] >= 0
                out[i] = self._of(rows[j][ok], sims[j][ok])
        slack_m, slack_deg = loc.step / np.sqrt(2.0), loc.yaw_step / 2.0
        for i, p in enumerate(priors):
            if p is None:
                continue
            near = self._near(p, slack_m)
            near = near[in_prior(p, db.xy[near, 0], db.xy[near, 1], db.yaw[near], slack_m, slack_deg)]
            if len(near) == 0:
                out[i] = Candidates.empty(NO_VIEW_IN_PRIOR)
                continue
            s, r = db.search.search_rows(desc[i], near, k)
            out[i] = self._of(np.asarray(r, np.int64), np.asarray(s))
            if len(out[i]) == 0:
                out[i].note = NO_VIEW_IN_PRIOR
        return out

    def _of(self, rows: np.ndarray, sims: np.ndarray) -> Candidates:
        db = self.loc.db
        return Candidates(db.poses(rows), sims, np.full(len(rows), self.name, object), db.tile[rows])

    def _near(self, p: Prior, slack: float) -> np.ndarray:
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.loc.db.xy)
        return np.asarray(self._tree.query_ball_point([p.x, p.y], p.radius_m + slack), np.int64)


CHANNELS: dict[str, Callable[[Any], Any]] = {"descriptor": DescriptorChannel}
"""The index's candidate channels by name, each built from the :class:`locate.index.citywide.CityLocalizer`."""


class IndexCandidates:
    """An index's channels, their lists fused by reciprocal rank (see the module doc)."""

    def __init__(self, loc: Any, names: tuple[str, ...] = ("descriptor",)) -> None:
        self.channels: list[Any] = [CHANNELS[n](loc) for n in names]

    def add(self, channel: Any) -> None:
        """Add a channel (a callable ``(query, prior, k) -> Candidates``, optionally with ``many``)."""
        self.channels.append(channel)

    def many(self, queries: list[Any], priors: list[Prior | None], k: int) -> list[Candidates]:
        per: list[list[Candidates]] = []
        for ch in self.channels:
            if hasattr(ch, "many"):
                per.append(ch.many(queries, priors, k))
            else:
                per.append([ch(q, p, k) for q, p in zip(queries, priors, strict=True)])
        out = []
        for i in range(len(queries)):
            lists = [p[i] for p in per]
            fused = fuse(lists, k)
            if len(fused) == 0:
                fused.note = next((c.note for c in lists if c.note), None)
            out.append(fused)
        return out
