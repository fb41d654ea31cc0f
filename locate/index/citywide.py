"""An index ready to localize queries (``citygeo locate INDEX``): the map side of the one localizer.

:class:`CityLocalizer` is an index as a :class:`locate.engine.MapBackend`: its candidates
(:mod:`locate.index.candidates`: descriptor retrieval over the whole index, or inside the prior's disc), the
render-and-compare search in the scene of each tile (:meth:`CityLocalizer.refiner`, at most
:data:`MAX_SCENES` scenes kept) and its calibration. What follows the candidates (verification,
refinement, confidence) is :func:`locate.engine.locate_query`, the same code as for an AOI run.
:meth:`CityLocalizer.localize` locates lean views (edges and faces) in one call (the index build's
calibration uses it).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from citygeo.errors import CityGeoError
from citygeo.index_meta import IndexTiles, read_index
from citygeo.settings import camera_height_of
from learn.descriptor import load_descriptor
from learn.place_index import PlaceIndex, load_descriptors
from locate.candidates import Candidates
from locate.confidence import Calibration
from locate.engine import LocateConfig, Query, Result, locate_many, search_config
from locate.index.candidates import IndexCandidates
from locate.priors import Prior
from locate.search import Refiner, search_preset
from render.camera import Camera, index_camera

DATABASE = "database"
DESCRIPTORS_NPY = "descriptors.npy"
VIEWS_PARQUET = "views.parquet"
FAISS_INDEX = "faiss.index"
DESCRIPTOR_PT = "descriptor/model.pt"
BATCH = 16
"""Queries located together by :meth:`CityLocalizer.localize` (their verification in shared launches)."""
MAX_SCENES = 12
"""Tile scenes kept in memory at once (least recently used ones are dropped)."""


CityConfig = LocateConfig
"""The search over an index (:class:`locate.engine.LocateConfig`)."""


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
    result: Result | None = None


class Database:
    """The index's view descriptors, their poses and tiles, and the search over them."""

    def __init__(self, root: Path, meta: dict[str, Any]) -> None:
        folder = root / DATABASE
        if not (folder / DESCRIPTORS_NPY).is_file():
            raise CityGeoError(f"{root}: the index has no descriptor database ({folder / DESCRIPTORS_NPY}); rebuild it")
        self.desc = load_descriptors(folder / DESCRIPTORS_NPY)  # float16 on disk (an older index: float32)
        self.views = pd.read_parquet(folder / VIEWS_PARQUET)
        self.xy = self.views[["x", "y"]].to_numpy(np.float64)
        self.yaw = self.views["yaw_deg"].to_numpy(np.float64)
        self.pitch = self.views["pitch_deg"].to_numpy(np.float64)
        self.tile = self.views["tile_index"].to_numpy(np.int64)
        self.search = PlaceIndex.from_meta(self.desc, meta.get("retrieval", {}), folder / FAISS_INDEX)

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
        self._refiners: OrderedDict[tuple[int, int, int, float], Refiner] = OrderedDict()
        self._form_cal: dict[str, Calibration] = {}
        self.schedule = search_preset(self.config.search, seeds=0)
        self.channels = IndexCandidates(self)

    # -- the map the one localizer needs (locate.engine.MapBackend) -------------------------------------------
    @property
    def locate_config(self) -> LocateConfig:
        return self.config

    def tile_of(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.tiles.tile_of(np.asarray(x, float), np.asarray(y, float))

    @property
    def area_bbox(self) -> tuple[float, float, float, float]:
        x0, y0, x1, y1 = (float(v) for v in self.meta["extent"]["bbox"])
        return (x0, y0, x1, y1)

    def calibration_for(self, form: str) -> Calibration:
        """The calibration of a query form (``index.json``'s ``confidence.forms[form]`` where the index has
        one, else its one calibration)."""
        forms = (self.meta.get("confidence") or {}).get("forms") or {}
        if form in forms:
            if form not in self._form_cal:
                self._form_cal[form] = Calibration.from_meta(forms[form])
            return self._form_cal[form]
        return self.calibration

    def candidates(self, query: Query, prior: Prior | None, k: int) -> Candidates:
        return self.channels.many([query], [prior], k)[0]

    def candidates_many(self, queries: list[Query], priors: list[Prior | None], k: int) -> list[Candidates]:
        return self.channels.many(queries, priors, k)

    def refiner(self, tile: int, query: Query | None = None) -> Refiner:
        """The render-and-compare search in tile ``tile``'s scene with the query's camera and unknowns (scenes
        built on first use, least recently used ones dropped beyond :data:`MAX_SCENES`)."""
        tile = max(int(tile), 0)
        cam = self.camera if query is None else query.camera
        cfg = self.schedule if query is None else search_config(self.config.search, query, seeds=0)
        key = (tile, cam.width, cam.height, float(cam.fov_deg))
        if key in self._refiners:
            self._refiners.move_to_end(key)
            ref = self._refiners[key]
        else:
            ref = Refiner(self.tiles.bundle(tile), cam, config=cfg, variant=self.variant)
            same = next((r for (t, *_), r in self._refiners.items() if t == tile and r.scorers.scene is not None), None)
            if same is not None:
                ref.scorers.scene = same.scorers.scene
            self._refiners[key] = ref
            while len(self._refiners) > MAX_SCENES:
                self._refiners.popitem(last=False)
        return ref if ref.config == cfg else ref.with_config(cfg)

    def lean_query(self, edges: np.ndarray, faces: np.ndarray, form: str = "lean") -> Query:
        """A query of lean images at the index camera's size."""
        return Query(edges, faces, self.camera, form=form)

    def localize(self, edges: np.ndarray, faces: np.ndarray, priors: list[Prior | None] | None = None,
                 progress: Any = None, form: str = "lean") -> list[CityAnswer]:
        """Answers for queries (n, h, w) edges and faces, with an optional prior each."""
        n = len(edges)
        priors = list(priors) if priors is not None else [None] * n
        if len(priors) != n:
            raise ValueError("one prior (or None) per query")
        queries = [self.lean_query(edges[i], faces[i], form) for i in range(n)]
        answers = []
        for s in range(0, n, BATCH):  # verification scored for a batch of queries at once
            for r in locate_many(self, queries[s:s + BATCH], priors[s:s + BATCH]):
                answers.append(self.answer_of(r))
                if progress is not None:
                    progress.update()
        return answers

    def answer_of(self, r: Result) -> CityAnswer:
        """The :class:`CityAnswer` of an engine result."""
        c = r.candidates
        table = np.column_stack([c.poses[:, :4], c.scores]) if len(c) else np.zeros((0, 5))
        return CityAnswer(r.pose[:5].copy(), r.score, self.tiles.names[r.tile] if r.tile >= 0 else "", r.features,
                          r.confidence, r.localized, r.hypotheses, r.seconds, table, r.places, r.prior, r)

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


def config_with(config: CityConfig | None, **changes: Any) -> CityConfig:
    return replace(config or CityConfig(), **changes)
