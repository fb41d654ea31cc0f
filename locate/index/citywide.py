"""Localizing views anywhere in a city index, with or without a GPS prior (``citygeo locate INDEX``).

Per query (edges and faces at the index camera's size), in stages that run for a whole query set at once:

1. **Retrieval.** The learned descriptor (:mod:`learn.descriptor`) of the query, reduced to the index's
   view size. Without a prior: the ``retrieve`` most similar index views over the whole index
   (:class:`learn.place_index.PlaceIndex`, faiss). With a prior: the most similar among the views inside
   the disc (and heading window), an exact search over those rows alone (:mod:`locate.priors`).
2. **Verification** by render and compare at ``1 / verify_factor`` of the query's size, each hypothesis
   scored in the scene of the tile that holds it (:class:`render.compare.HypothesisScorer`, one per tile):
   the first ``candidates`` retrieved views, each at its yaw and ``verify_yaw`` either side; then the
   ``shortlist`` best distinct places (more than ``distinct_m`` apart, or a turn of more than 45°) on a local
   grid (``local_xy`` metres, ``local_yaw`` and ``local_pitch`` degrees either side).
3. **Refinement** of the ``refine`` best distinct places of the shortlist with :class:`locate.search.Refiner`
   (the ``search`` schedule of :data:`locate.search.SEARCH_PRESETS`) in each place's tile. The answer is
   the best refined pose.
4. **Confidence** (:mod:`locate.confidence`): features of the answer (its score, its margin over the best
   distinct place, the agreement of the retrieved views with it) into a logistic model calibrated on the
   index's own held-out renders; ``localized`` when the confidence reaches the index's threshold.

Hypotheses are grouped by tile before scoring (:meth:`CityLocalizer.score`), so that all of a tile's
hypotheses, of every query, can go to one scorer call once :class:`render.compare.HypothesisScorer` takes
several queries per launch.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from citygeo.errors import CityGeoError
from citygeo.index_meta import IndexTiles, read_index
from citygeo.settings import camera_height_of
from learn.descriptor import describe, descriptor_input, load_descriptor
from learn.place_index import PlaceIndex
from locate.confidence import FEATURES, Calibration
from locate.priors import Prior, in_prior, yaw_gap
from locate.search import Answer, Refiner, search_preset
from render.camera import Camera, index_camera
from render.compare import PreparedQuery, camera_inputs, downsample_query

DATABASE = "database"
DESCRIPTORS_NPY = "descriptors.npy"
VIEWS_PARQUET = "views.parquet"
FAISS_INDEX = "faiss.index"
DESCRIPTOR_PT = "descriptor/model.pt"
MAX_SCENES = 12
"""Tile scenes kept in memory at once (least recently used ones are dropped)."""


@dataclass
class CityConfig:
    """The search over an index (see the module doc)."""

    retrieve: int = 128
    candidates: int = 48
    prior_candidates: int = 32
    verify_factor: int = 2
    verify_yaw: float = 15.0
    shortlist: int = 6
    local_xy: float = 2.5
    local_yaw: float = 10.0
    local_pitch: float = 3.0
    refine: int = 2
    distinct_m: float = 5.0
    agree_top: int = 10
    search: str = "fast"

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class CityAnswer:
    """One query's answer over the index."""

    pose: np.ndarray  # x, y, yaw, pitch, z
    score: float
    tile: str
    features: dict[str, float]
    confidence: float = float("nan")
    localized: bool = False
    hypotheses: int = 0
    seconds: float = 0.0
    candidates: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))  # retrieved views' poses + sim
    places: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))  # verified places: x, y, yaw, pitch, score
    prior: Prior | None = None


class Database:
    """The index's view descriptors, their poses and tiles, and the search over them."""

    def __init__(self, root: Path, meta: dict[str, Any]) -> None:
        folder = root / DATABASE
        if not (folder / DESCRIPTORS_NPY).is_file():
            raise CityGeoError(f"{root}: the index has no descriptor database ({folder / DESCRIPTORS_NPY}); rebuild it")
        self.desc = np.load(folder / DESCRIPTORS_NPY).astype(np.float32)
        self.views = pd.read_parquet(folder / VIEWS_PARQUET)
        self.xy = self.views[["x", "y"]].to_numpy(np.float64)
        self.yaw = self.views["yaw_deg"].to_numpy(np.float64)
        self.pitch = self.views["pitch_deg"].to_numpy(np.float64)
        self.tile = self.views["tile_index"].to_numpy(np.int64)
        r = meta.get("retrieval", {})
        self.search = PlaceIndex.load(self.desc, r.get("backend", "auto"), folder / FAISS_INDEX, r.get("nlist"),
                                      int(r.get("nprobe", 16)))

    def poses(self, rows: np.ndarray) -> np.ndarray:
        """(n, 4) x, y, yaw, pitch of database rows."""
        return np.column_stack([self.xy[rows], self.yaw[rows], self.pitch[rows]])


class CityLocalizer:
    """An index ready to localize queries (see the module doc). ``camera``: the query camera (default the
    index's); ``confidence``: a :class:`locate.confidence.Calibration` (default the index's own)."""

    def __init__(self, index_dir: str | Path, *, camera: Camera | None = None, config: CityConfig | None = None,
                 confidence: Any = None, variant: str | None = None, calibrating: bool = False) -> None:
        self.meta = read_index(index_dir, calibrating=calibrating)
        self.root = Path(index_dir)
        self.tiles = IndexTiles(self.meta)
        self.config = config or CityConfig()
        self.camera = camera or index_camera(self.meta)
        self.model, ckpt = load_descriptor(self.root / DESCRIPTOR_PT)
        self.hw = tuple(self.model.spec.hw)
        self.db = Database(self.root, self.meta)
        grid = self.meta["grid"]
        self.step, self.yaw_step = float(grid["step"]), float(grid["yaw_step"])
        self.camera_height = camera_height_of(grid)
        self.calibration = confidence if confidence is not None else Calibration.from_meta(self.meta.get("confidence"))
        self.variant = variant
        self._refiners: OrderedDict[int, Refiner] = OrderedDict()
        self.schedule = search_preset(self.config.search, seeds=0)

    # -- scenes ----------------------------------------------------------------------------------------
    def refiner(self, tile: int) -> Refiner:
        """The render-and-compare search in tile ``tile``'s scene (built on first use, least recently used
        ones dropped beyond :data:`MAX_SCENES`)."""
        if tile in self._refiners:
            self._refiners.move_to_end(tile)
            return self._refiners[tile]
        ref = Refiner(self.tiles.bundle(tile), self.camera, config=self.schedule, variant=self.variant)
        self._refiners[tile] = ref
        while len(self._refiners) > MAX_SCENES:
            self._refiners.popitem(last=False)
        return ref

    def tile_of(self, hyp: np.ndarray, fallback: np.ndarray) -> np.ndarray:
        """The tile of each hypothesis (n, 5); ``fallback`` where it left every tile."""
        t = self.tiles.tile_of(hyp[:, 0], hyp[:, 1])
        return np.where(t >= 0, t, fallback)

    def prepare(self, edges: np.ndarray, faces: np.ndarray, factor: int) -> PreparedQuery:
        """A query prepared for the scorers at ``1 / factor`` of its size (any tile's scorer prepares it: a
        prepared query depends on the camera only)."""
        any_tile = next(iter(self._refiners), 0)
        scorer = self.refiner(any_tile).scorer(factor)
        f = self.camera.width // scorer.camera.width
        e, fc = downsample_query(edges, faces, f) if f > 1 else (edges, faces)
        return scorer.prepare(e, fc)

    def score(self, factor: int, query: PreparedQuery, hyp: np.ndarray, tiles: np.ndarray) -> np.ndarray:
        """Scores of hypotheses (n, 5), each in its tile's scene (one scorer call per tile)."""
        out = np.zeros(len(hyp), np.float32)
        for t in np.unique(tiles):
            sel = np.flatnonzero(tiles == t)
            ref = self.refiner(int(t))
            o, r = camera_inputs(hyp[sel], ref.bundle.origin, 0.0)
            out[sel] = ref.scorer(factor).score(query, o, r).score
        return out

    # -- the stages ------------------------------------------------------------------------------------
    def describe(self, edges: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """Descriptors (n, d) of queries (n, h, w)."""
        return describe(self.model, descriptor_input(edges, faces, self.hw))

    def retrieve(self, desc: np.ndarray, priors: list[Prior | None]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per query: the retrieved database rows and their similarities, best first (see the module doc)."""
        c = self.config
        out: list[tuple[np.ndarray, np.ndarray]] = [(np.zeros(0, np.int64), np.zeros(0, np.float32))] * len(desc)
        free = [i for i, p in enumerate(priors) if p is None]
        if free:
            sims, rows = self.db.search.search(desc[free], c.retrieve)
            for j, i in enumerate(free):
                ok = rows[j] >= 0
                out[i] = (rows[j][ok], sims[j][ok])
        slack_m, slack_deg = self.step / np.sqrt(2.0), self.yaw_step / 2.0
        for i, p in enumerate(priors):
            if p is None:
                continue
            near = self._rows_near(p, slack_m)
            near = near[in_prior(p, self.db.xy[near, 0], self.db.xy[near, 1], self.db.yaw[near], slack_m, slack_deg)]
            s, r = self.db.search.search_rows(desc[i], near, c.retrieve)
            out[i] = (r, s)
        return out

    def _rows_near(self, p: Prior, slack: float) -> np.ndarray:
        if not hasattr(self, "_tree"):
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.db.xy)
        return np.asarray(self._tree.query_ball_point([p.x, p.y], p.radius_m + slack), np.int64)

    def localize(self, edges: np.ndarray, faces: np.ndarray, priors: list[Prior | None] | None = None,
                 progress: Any = None) -> list[CityAnswer]:
        """Answers for queries (n, h, w) edges and faces, with an optional prior each."""
        n = len(edges)
        priors = list(priors) if priors is not None else [None] * n
        if len(priors) != n:
            raise ValueError("one prior (or None) per query")
        t0 = time.perf_counter()
        desc = self.describe(edges, faces)
        found = self.retrieve(desc, priors)
        shared = (time.perf_counter() - t0) / max(1, n)
        answers = []
        for i in range(n):
            a = self._one(edges[i], faces[i], found[i], priors[i])
            a.seconds += shared
            answers.append(a)
            if progress is not None:
                progress.update()
        return answers

    def _one(self, edges: np.ndarray, faces: np.ndarray, found: tuple[np.ndarray, np.ndarray],
             prior: Prior | None) -> CityAnswer:
        t0 = time.perf_counter()
        c = self.config
        rows, sims = found
        cand_table = np.column_stack([self.db.poses(rows), sims]) if len(rows) else np.zeros((0, 5))
        if len(rows) == 0:
            return CityAnswer(np.full(5, np.nan), float("nan"), "", self._features(None, None, cand_table, None),
                              seconds=time.perf_counter() - t0, candidates=cand_table, prior=prior)
        k = c.prior_candidates if prior is not None else c.candidates
        rows, sims = rows[:k], sims[:k]
        fv = c.verify_factor
        qv = self.prepare(edges, faces, fv)
        n_hyp = 0
        # verification 1: each candidate at its yaw and a turn either side
        base = np.column_stack([self.db.poses(rows), np.full(len(rows), self.camera_height)])
        turns = np.array([0.0, -c.verify_yaw, c.verify_yaw])
        hyp = np.repeat(base, len(turns), axis=0)
        hyp[:, 2] += np.tile(turns, len(rows))
        tiles = np.repeat(self.db.tile[rows], len(turns))
        s = self.score(fv, qv, hyp, tiles).reshape(len(rows), len(turns))
        n_hyp += len(hyp)
        best_turn = s.argmax(axis=1)
        v1 = s.max(axis=1)
        places = base.copy()
        places[:, 2] += turns[best_turn]
        short = _distinct(places, v1, c.shortlist, c.distinct_m)
        # verification 2: a local grid around the shortlist
        off = _local_grid(c)
        hyp = (places[short][:, None, :] + off[None]).reshape(-1, 5)
        tiles = np.repeat(self.db.tile[rows[short]], len(off))
        tiles = self.tile_of(hyp, tiles)
        s2 = self.score(fv, qv, hyp, tiles).reshape(len(short), len(off))
        n_hyp += len(hyp)
        j = s2.argmax(axis=1)
        v2 = s2[np.arange(len(short)), j]
        seeds = hyp.reshape(len(short), len(off), 5)[np.arange(len(short)), j]
        order = np.argsort(-v2, kind="stable")
        seeds, v2, short = seeds[order], v2[order], short[order]
        pick = _distinct(seeds, v2, c.refine, c.distinct_m)
        # refinement of the best distinct places, each in its tile
        refined: list[tuple[Answer, int]] = []
        for p in pick:
            t = int(self.tile_of(seeds[p:p + 1], self.db.tile[rows[short[p]:short[p] + 1]])[0])
            ans = self.refiner(t).localize(edges, faces, seeds[p:p + 1])
            n_hyp += ans.hypotheses
            refined.append((ans, t))
        best = int(np.argmax([a.score for a, _ in refined]))
        answer, tile = refined[best]
        others = [a.score for i, (a, _) in enumerate(refined) if i != best
                  and np.hypot(*(a.pose[:2] - answer.pose[:2])) > c.distinct_m]
        places_out = np.column_stack([seeds[:, :4], v2])
        feats = self._features(answer, others, cand_table, places_out, int(pick[best]))
        out = CityAnswer(answer.pose, float(answer.score), self.tiles.names[tile], feats, hypotheses=n_hyp,
                         seconds=time.perf_counter() - t0, candidates=cand_table, places=places_out, prior=prior)
        out.confidence = float(self.calibration.confidence(feats))
        out.localized = bool(self.calibration.localized(out.confidence))
        return out

    def _features(self, answer: Answer | None, others: list[float] | None, cands: np.ndarray,
                  places: np.ndarray | None, own: int = 0) -> dict[str, float]:
        """The confidence features of an answer refined from ``places[own]`` (see :mod:`locate.confidence`)."""
        if answer is None or places is None:
            return {k: 0.0 for k in FEATURES}
        c = self.config
        seed = places[own]
        far = np.hypot(places[:, 0] - seed[0], places[:, 1] - seed[1]) > c.distinct_m
        verify_margin = float(seed[4] - (places[far, 4].max() if far.any() else 0.0))
        p = answer.pose
        top = cands[:c.agree_top]
        reach = max(c.distinct_m, self.step)
        agree = float(np.mean(np.hypot(top[:, 0] - p[0], top[:, 1] - p[1]) <= reach)) if len(top) else 0.0
        margin = float(answer.score - max(others)) if others else verify_margin
        return {"score": float(answer.score), "margin": margin, "verify_margin": verify_margin, "agreement": agree}

    def with_config(self, config: CityConfig) -> CityLocalizer:
        """The same index with another search (sharing the model, database and scenes)."""
        other = _copy(self)
        other.config = config
        other.schedule = search_preset(config.search, seeds=0)
        other._refiners = OrderedDict((k, v.with_config(other.schedule)) for k, v in self._refiners.items())
        return other


def _copy(obj: Any) -> Any:
    import copy

    return copy.copy(obj)


def _local_grid(c: CityConfig) -> np.ndarray:
    """Offsets (n, 5) of the second verification around a place."""
    xy = np.array([-c.local_xy, 0.0, c.local_xy])
    yaw = np.array([-c.local_yaw, 0.0, c.local_yaw])
    pitch = np.array([-c.local_pitch, 0.0, c.local_pitch])
    g = np.meshgrid(xy, xy, yaw, pitch, [0.0], indexing="ij")
    return np.stack([a.ravel() for a in g], axis=1)


def _distinct(poses: np.ndarray, scores: np.ndarray, k: int, dist: float) -> np.ndarray:
    """Rows of the ``k`` best poses that are more than ``dist`` metres or 45° apart, best first."""
    chosen: list[int] = []
    for i in np.argsort(-scores, kind="stable"):
        if all(np.hypot(*(poses[i, :2] - poses[j, :2])) > dist or yaw_gap(poses[i, 2], poses[j, 2]) > 45.0
               for j in chosen):
            chosen.append(int(i))
        if len(chosen) == k:
            break
    return np.asarray(chosen, np.int64)


def config_with(config: CityConfig | None, **changes: Any) -> CityConfig:
    return replace(config or CityConfig(), **changes)
