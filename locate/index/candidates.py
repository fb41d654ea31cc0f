"""An index's candidates (:class:`locate.candidates.Candidates`): its retrieval channels, fused by rank.

A channel is a callable ``(query, prior, k) -> Candidates`` (best first), or, for speed, an object with
``many(queries, priors, k) -> list[Candidates]`` too. :class:`IndexCandidates` holds the index's channels
(:class:`DescriptorChannel`, and where the index has them :class:`PhotoChannel` and :class:`SkylineChannel`)
and fuses their lists by reciprocal rank (:func:`locate.candidates.fuse`); another channel is added with
:meth:`IndexCandidates.add`, or by name in :data:`CHANNELS`.

:class:`DescriptorChannel`: the learned descriptor (:mod:`learn.descriptor`) of the query reduced to the
index's view size. Without a prior: the most similar index views over the whole index
(:class:`learn.place_index.PlaceIndex`, faiss). With a prior: the most similar among the views inside the
disc (and heading window), an exact search over those rows alone (:mod:`locate.priors`); a disc with no
view gives no candidates and a note saying so.

:class:`PhotoChannel`: the same search with the photo descriptor (``photo/``: silhouette inputs, trained with
camera randomization and segmenter damage), which reads a label map's building and unknown pixels.

:class:`SkylineChannel`: the training-free skyline (:mod:`learn.skyline`): the query's building/sky boundary
matched against every position's panorama (``skyline/``) over all yaws, for the query's camera unknowns (its
field of view range, roll, the grid's pitch range); a position's candidate carries the matched yaw and pitch.
With a prior, only the positions inside the disc are matched.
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


class PhotoChannel(DescriptorChannel):
    """The photo descriptor's retrieval over an index's views (see the module doc)."""

    name = "photo"

    def __init__(self, loc: Any) -> None:
        from learn.descriptor import load_descriptor
        from learn.place_index import PlaceIndex, load_descriptors

        super().__init__(loc)
        self.model, _ = load_descriptor(loc.root / PHOTO_DIR / "model.pt")
        self.hw = tuple(self.model.spec.hw)
        self.search = PlaceIndex(load_descriptors(loc.root / PHOTO_DIR / "descriptors.npy"), "numpy")

    def many(self, queries: list[Any], priors: list[Prior | None], k: int) -> list[Candidates]:
        from learn.descriptor import silhouette_input

        if not queries:
            return []
        faces = np.stack([q.faces for q in queries])
        unknown = np.stack([np.zeros_like(q.faces) if q.unknown is None else q.unknown for q in queries])
        desc = describe(self.model, silhouette_input(faces, unknown, self.hw))
        out: list[Candidates] = [Candidates.empty()] * len(queries)
        free = [i for i, p in enumerate(priors) if p is None]
        if free:
            sims, rows = self.search.search(desc[free], k)
            for j, i in enumerate(free):
                ok = rows[j] >= 0
                out[i] = self._of(rows[j][ok], sims[j][ok])
        db = self.loc.db
        slack_m, slack_deg = self.loc.step / np.sqrt(2.0), self.loc.yaw_step / 2.0
        for i, p in enumerate(priors):
            if p is None:
                continue
            near = self._near(p, slack_m)
            near = near[in_prior(p, db.xy[near, 0], db.xy[near, 1], db.yaw[near], slack_m, slack_deg)]
            s, r = self.search.search_rows(desc[i], near, k)
            out[i] = self._of(np.asarray(r, np.int64), np.asarray(s))
            if len(out[i]) == 0:
                out[i].note = NO_VIEW_IN_PRIOR
        return out


SKYLINE_PITCH_STEP = 2.5
SKYLINE_FOVS = 4
SKYLINE_ROLLS = (-4.0, 0.0, 4.0)
SKYLINE_PRE_KEEP = 400
"""With many camera hypotheses (an unknown field of view or roll), the roll-free ones at two fields of view
rank every position first, and only the best this many are read under all of them."""


class SkylineChannel:
    """Skyline retrieval over an index's position panoramas (see the module doc)."""

    name = "skyline"

    def __init__(self, loc: Any) -> None:
        from learn.skyline import SKYLINE_DIR, load_skyline

        self.loc = loc
        self.index, self.positions = load_skyline(loc.root / SKYLINE_DIR)
        pitch = [float(p) for p in loc.meta["grid"]["pitch"]]
        self.pitches = np.arange(min(pitch), max(pitch) + 1e-9, SKYLINE_PITCH_STEP)
        self.tiles = loc.tile_of(self.index.xy[:, 0], self.index.xy[:, 1])
        self._tree: Any = None

    def hypotheses(self, query: Any) -> list[Any]:
        """The camera hypotheses a query's skyline is read under: its field of view (or range), the grid's
        pitches, and a few rolls where the roll is unknown."""
        from learn.skyline import hypotheses

        fovs = [float(query.camera.fov_deg)] if query.fov_range is None else list(
            np.linspace(query.fov_range[0], query.fov_range[1], SKYLINE_FOVS))
        return hypotheses(fovs, self.pitches, SKYLINE_ROLLS if query.roll else (0.0,))

    def __call__(self, query: Any, prior: Prior | None, k: int) -> Candidates:
        from learn.skyline import query_skyline, view_tops

        unknown = query.unknown
        rb, ru = view_tops(query.faces[None], unknown=None if unknown is None else unknown[None])
        hyps = self.hypotheses(query)
        cands = None
        if prior is not None:
            cands = self._near(prior)
            if len(cands) == 0:
                return Candidates.empty(NO_VIEW_IN_PRIOR)
        read = [query_skyline(rb[0], ru[0], query.faces.shape[0], h) for h in hyps]
        n_pos = len(self.index) if cands is None else len(cands)
        if len(hyps) > 2 * len(self.pitches) and n_pos > SKYLINE_PRE_KEEP:
            fovs = sorted({h.fov_deg for h in hyps})
            mid = set(fovs[len(fovs) // 4: len(fovs) - len(fovs) // 4] or fovs)
            pre = [q for q, h in zip(read, hyps, strict=True) if h.roll_deg == 0 and h.fov_deg in mid]
            cands = self.index.match(pre or read, k=SKYLINE_PRE_KEEP, candidates=cands).order
        m = self.index.match(read, k=k, candidates=cands)
        if len(m.order) == 0:
            return Candidates.empty("no skyline in the query (no building/sky boundary seen)")
        pitch = np.array([hyps[h].pitch_deg for h in m.hypothesis])
        poses = np.column_stack([self.index.xy[m.order], m.yaw_deg, pitch])
        return Candidates(poses, -m.cost, np.full(len(poses), self.name, object), self.tiles[m.order])

    def _near(self, p: Prior) -> np.ndarray:
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.index.xy)
        slack = self.loc.step / np.sqrt(2.0)
        return np.sort(np.asarray(self._tree.query_ball_point([p.x, p.y], p.radius_m + slack), np.int64))


PHOTO_DIR = "photo"
CHANNELS: dict[str, Callable[[Any], Any]] = {"descriptor": DescriptorChannel, "photo": PhotoChannel,
                                             "skyline": SkylineChannel}
"""The index's candidate channels by name, each built from the :class:`locate.index.citywide.CityLocalizer`."""


def index_channels(root: Any) -> tuple[str, ...]:
    """The channels an index has: the descriptor always, the photo descriptor and the skyline where built."""
    from pathlib import Path

    from learn.skyline import SKYLINE_DIR, SKYLINE_JSON

    r = Path(root)
    names = ["descriptor"]
    if (r / PHOTO_DIR / "descriptors.npy").is_file():
        names.append("photo")
    if (r / SKYLINE_DIR / SKYLINE_JSON).is_file():
        names.append("skyline")
    return tuple(names)


class IndexCandidates:
    """An index's channels, their lists fused by reciprocal rank (see the module doc); ``names`` default: every
    channel the index has (:func:`index_channels`)."""

    def __init__(self, loc: Any, names: tuple[str, ...] | None = None) -> None:
        names = index_channels(loc.root) if names is None else names
        self.names = tuple(names)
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
