"""A trained run ready to localize queries: the network's answer and retrieval seeds, refined by a search.

**Seeds.** The trained network's answer (the *prior*), plus the poses of the ``seeds`` most similar
training-grid views by :mod:`learn.retrieval`'s ``thumb`` descriptor (20x15 thumbnails of the network
input, cosine similarity; near-duplicates, within 3 m and 15° of an earlier seed, are skipped). Seeds
start at the grid's camera height. A :class:`Localizer` holds the network, the retrieval database and a
:class:`locate.search.Refiner` (the render-and-compare search, which knows no network) that refines the
seeds.

The query camera (size and field of view) is a :class:`render.camera.Camera`: by default the run's
training dataset's (:func:`run_camera`); a query dataset's is :func:`render.store.dataset_camera`.

A :class:`Localizer` is an AOI run as a map of the one localizer (:class:`locate.engine.MapBackend`): its
candidates are the network's answer and the retrieval seeds (:meth:`Localizer.candidates`); what follows is
:func:`locate.engine.locate_query`, as over an index (:mod:`locate.api` is the front door).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from pyproj import CRS

from citygeo.bundle import Bundle, read_bundle
from citygeo.errors import CityGeoError
from learn.data import LeanViews, channel_scale, reduce_images, reduction_factor, select_views, store_size
from learn.evaluate import dataset_path, load_model
from learn.labels import LabelCodec
from learn.retrieval import Describer, normalize, search
from learn.runs import read_config
from learn.runtime import resolve_device
from locate.candidates import Candidates
from locate.confidence import Calibration
from locate.engine import LocateConfig, Query
from locate.priors import Prior, in_prior
from locate.search import REFINE, Answer, Refiner, SearchConfig, yaw_diff
from render.camera import Camera
from render.store import dataset_camera, open_dataset
from render.verify import verify_chunks

UNCALIBRATED_THRESHOLD = 0.9
"""A run has no calibration of its own: ``localized`` needs the plain score rule's confidence at this (a
render-and-compare score above about 0.86)."""


def check_same_aoi(meta: dict[str, Any], run_aoi: dict[str, Any], what: str, run_what: str) -> None:
    """The same AOI frame: CRS, origin and size (a query from another AOI cannot be localized here)."""

    def crs(m: dict[str, Any]) -> Any:
        text = m.get("crs_wkt") or m.get("crs")
        return CRS.from_user_input(text) if text else None

    a, b = crs(meta), crs(run_aoi)
    if a is not None and b is not None and not a.equals(b):
        raise CityGeoError(f"{what} is in {a.name}, {run_what} in {b.name}: not the same AOI")
    for key in ("origin", "size"):
        if not np.allclose(np.asarray(meta.get(key, [np.nan]), float), np.asarray(run_aoi.get(key, [np.nan]), float),
                           atol=1e-6):
            raise CityGeoError(f"{what} is another AOI than {run_what} ({key} {meta.get(key)} against "
                               f"{run_aoi.get(key)}); localize queries of the AOI the network was trained on")


def run_camera(cfg: dict[str, Any]) -> Camera:
    """The query camera of a run by default: its training dataset's camera.

    Parameters
    ----------
    cfg : dict
        The run's ``config.json`` (:func:`learn.runs.read_config`).

    Returns
    -------
    Camera
        The training dataset's camera; where that dataset is gone, the stored image size at the default field
        of view.
    """
    try:
        return dataset_camera(open_dataset(dataset_path(cfg, None)))
    except CityGeoError:
        stored = cfg.get("stored_wh") or [int(cfg["image_hw"][1]), int(cfg["image_hw"][0])]
        return Camera(int(stored[0]), int(stored[1]))


class Localizer:
    """A trained run, its AOI's scene and retrieval database, ready to localize queries.

    ``camera``: the query camera (default: the run's dataset's, :func:`run_camera`). ``config`` and
    ``refine`` set the search (:class:`locate.search.Refiner`, held as ``search``).
    """

    def __init__(self, run_dir: str | Path, aoi_dir: str | Path | None = None, *, camera: Camera | None = None,
                 refine: str = "local", config: SearchConfig | None = None, device: str = "cpu",
                 variant: str | None = None) -> None:
        if refine not in REFINE:
            raise CityGeoError(f"--refine {refine!r}: use none or local")
        self.run_dir = Path(run_dir)
        self.cfg = read_config(self.run_dir)
        self.device = resolve_device(device)
        self.model, ckpt = load_model(self.run_dir, None, self.device)
        self.channels = tuple(ckpt["channels"])
        self.image_hw = tuple(int(v) for v in self.cfg["image_hw"])
        self.codec = LabelCodec(ckpt["aoi"]["origin"], ckpt["aoi"]["size"], ckpt["orientation"])
        self.aoi = self.cfg["aoi"]
        aoi_dir = aoi_dir or self.cfg.get("aoi_dir")
        if not aoi_dir:
            raise CityGeoError(f"{run_dir}: the run does not name its AOI bundle; pass --aoi")
        bundle = read_bundle(aoi_dir)
        check_same_aoi(bundle.meta, self.aoi, f"--aoi {aoi_dir}", f"the run {run_dir}")
        self.search = Refiner(bundle, camera or run_camera(self.cfg), refine=refine, config=config, variant=variant)
        self._db: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.step = float(self.grid_meta.get("step", 5.0))
        self.calibration = Calibration(threshold=UNCALIBRATED_THRESHOLD)
        self._by_camera: dict[tuple[int, int, float], Refiner] = {}

    # -- the map the one localizer needs (locate.engine.MapBackend) -------------------------------------------
    @property
    def grid_meta(self) -> dict[str, Any]:
        return self.search.grid

    @property
    def locate_config(self) -> LocateConfig:
        """What follows the candidates: no verification (a few seeds, refined together)."""
        return LocateConfig(retrieve=1 + self.config.seeds, candidates=1 + self.config.seeds,
                            prior_candidates=1 + self.config.seeds, verify=False, refine=1)

    def tile_of(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.zeros(np.shape(x), np.int64)

    @property
    def area_bbox(self) -> tuple[float, float, float, float]:
        (ox, oy), (w, h) = self.bundle.origin, self.bundle.size
        return (ox, oy, ox + w, oy + h)

    def calibration_for(self, form: str) -> Calibration:
        return self.calibration

    def refiner(self, tile: int, query: Query) -> Refiner:
        """The search for a query: the run's, with the query's camera and camera unknowns."""
        cfg = replace(self.config, height=self.config.height or query.height, roll=self.config.roll or query.roll,
                      fov_range=query.fov_range or self.config.fov_range, score=query.score or self.config.score)
        ref = self.search
        cam = query.camera
        if (cam.width, cam.height, cam.fov_deg) != (self.camera.width, self.camera.height, self.camera.fov_deg):
            key = (cam.width, cam.height, float(cam.fov_deg))
            if key not in self._by_camera:
                other = Refiner(self.bundle, cam, refine=self.refine, config=cfg, variant=self.search.scorers.variant)
                other.scorers.scene = self.search.scorers.scene
                self._by_camera[key] = other
            ref = self._by_camera[key]
        return ref if cfg == ref.config else ref.with_config(cfg)

    def candidates(self, query: Query, prior: Prior | None, k: int) -> Candidates:
        """The network's answer and the retrieval seeds (inside the prior's disc where one is given)."""
        return self.candidates_many([query], [prior], k)[0]

    def candidates_many(self, queries: list[Query], priors: list[Prior | None], k: int) -> list[Candidates]:
        """:meth:`candidates` of many queries: one network pass and one retrieval search for all."""
        if not queries:
            return []
        x = np.concatenate([q.extra["network_input"] if "network_input" in q.extra else
                            self.network_input(q.images()) for q in queries])
        net = self.predict(x)
        seeds = self.config.seeds if self.refine == "local" else 0
        found = self.retrieve(x, seeds) if seeds > 0 else np.zeros((len(queries), 0, 4))
        out = []
        for i, p in enumerate(priors):
            poses = np.concatenate([net[i:i + 1], found[i]])
            src = np.array(["network"] + ["thumb"] * len(found[i]), object)
            if p is not None:
                keep = in_prior(p, poses[:, 0], poses[:, 1], poses[:, 2], self.step, 15.0)
                centre = np.array([[p.x, p.y, p.yaw_deg if p.yaw_deg is not None else net[i, 2], net[i, 3]]])
                poses, src = np.concatenate([poses[keep], centre]), np.concatenate([src[keep], ["prior"]])
            ok = np.isfinite(poses).all(axis=1)
            c = Candidates(poses[ok], -np.arange(int(ok.sum()), dtype=float), src[ok], np.zeros(int(ok.sum()), int))
            c.extra["network"] = net[i].copy()
            out.append(c)
        return out

    # -- the search it holds -------------------------------------------------------------------------------
    @property
    def bundle(self) -> Bundle:
        return self.search.bundle

    @property
    def camera(self) -> Camera:
        return self.search.camera

    @property
    def camera_height(self) -> float:
        return self.search.camera_height

    @property
    def config(self) -> SearchConfig:
        return self.search.config

    @property
    def refine(self) -> str:
        return self.search.refine

    def with_config(self, config: SearchConfig) -> Localizer:
        """The same localizer (network, retrieval database, scene) with another search schedule."""
        other = copy.copy(self)
        other.search = self.search.with_config(config)
        return other

    def localize(self, edges: np.ndarray, faces: np.ndarray, seeds: np.ndarray, *, unknown: np.ndarray | None = None,
                 sky: np.ndarray | None = None) -> Answer:
        """The search from ``seeds`` (m, 4 to 7) for one query's edges and faces (h, w), its unknown pixels and
        sky where known (:meth:`locate.search.Refiner.localize`)."""
        return self.search.localize(edges, faces, seeds, unknown=unknown, sky=sky)

    # -- the network and retrieval -------------------------------------------------------------------------
    def predict(self, images: np.ndarray) -> np.ndarray:
        """Network answers (n, 4: x, y, yaw, pitch) of network inputs (n, C, h, w) float32."""
        import torch  # heavy: loaded when a network runs

        out = []
        with torch.inference_mode():
            for s in range(0, len(images), 256):
                x = torch.from_numpy(np.ascontiguousarray(images[s:s + 256])).to(self.device)
                out.append(self.model(x).float().cpu().numpy())
        p = self.codec.decode(np.concatenate(out) if out else np.zeros((0, 6), np.float32))
        return np.stack([p["x"], p["y"], p["yaw_deg"], p["pitch_deg"]], axis=1)

    def database(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Thumbnail descriptors, their mean and the poses (x, y, yaw, pitch) of the run's training views."""
        if self._db is None:
            ds = open_dataset(dataset_path(self.cfg, None, "the retrieval seeds need it: restore it, or pass "
                                                         "--refine none (the network's answer alone)"))
            views = select_views(ds, "train")
            verify_chunks(ds, self.channels, views["view"].to_numpy())
            factor = reduction_factor(store_size(ds), (self.image_hw[1], self.image_hw[0]))
            lv = LeanViews(ds, views["view"].to_numpy(), None, self.channels, factor)
            describe = Describer("thumb", self.channels)
            raw = np.concatenate([describe(lv.images(np.arange(s, min(len(views), s + 2048))))
                                  for s in range(0, len(views), 2048)])
            mean = raw.mean(0, keepdims=True).astype(np.float32)
            poses = views[["x", "y", "yaw_deg", "pitch_deg"]].to_numpy(np.float64)
            self._db = (normalize(raw, mean), mean, poses)
        return self._db

    def retrieve(self, images: np.ndarray, k: int) -> np.ndarray:
        """(n, k', 4) poses of the most similar distinct training views (k' <= k)."""
        if k <= 0 or len(images) == 0:
            return np.zeros((len(images), 0, 4))
        db, mean, poses = self.database()
        q = normalize(Describer("thumb", self.channels)(images), mean)
        _, rows = search(q, db, min(len(db), 8 * k))
        out = np.full((len(images), k, 4), np.nan)
        for i, r in enumerate(rows):
            chosen: list[np.ndarray] = []
            for p in poses[r]:
                if all(np.hypot(*(p[:2] - c[:2])) > 3.0 or yaw_diff(p[2], c[2]) > 15.0 for c in chosen):
                    chosen.append(p)
                if len(chosen) == k:
                    break
            out[i, :len(chosen)] = chosen
        return out

    # -- one query from its images -------------------------------------------------------------------------
    def network_input(self, images: Mapping[str, np.ndarray]) -> np.ndarray:
        """The network input (1, C, h, w) float32 of one query's images at the camera's size (``images``:
        channel name -> (h, w) array, as a dataset stores them; every channel of the run)."""
        factor = reduction_factor((self.camera.width, self.camera.height), (self.image_hw[1], self.image_hw[0]))
        x = np.empty((1, len(self.channels), *self.image_hw), np.float32)
        for k, c in enumerate(self.channels):
            x[0, k] = reduce_images(images[c][None], c, factor)[0] * channel_scale(c, factor)
        return x

    def localize_view(self, images: Mapping[str, np.ndarray]) -> tuple[np.ndarray, Answer]:
        """One query from its images (``images``: channel name -> (h, w) array: the run's channels, and
        edges and faces to refine; optionally ``unknown`` and ``sky``), through the one localizer
        (:func:`locate.engine.locate_query`): the network's answer (x, y, yaw, pitch) and the final
        :class:`Answer` (the network's answer at the grid's camera height without refinement)."""
        from locate.engine import locate_query

        q = Query(images["edges"], images["faces"], self.camera, unknown=images.get("unknown"),
                  sky=images.get("sky"), depth=images.get("depth"), form="labels" if "sky" in images else "masks")
        r = locate_query(self, q)
        net = r.network if r.network is not None else np.full(4, np.nan)
        return net, Answer(r.pose, r.score, r.hypotheses, r.seconds, r.refined_from)
