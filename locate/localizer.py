"""A trained run ready to localize queries: the network's answer and retrieval seeds, refined by a search.

**Seeds.** The trained network's answer (the *prior*), plus the poses of the ``seeds`` most similar
training-grid views by :mod:`learn.retrieval`'s ``thumb`` descriptor (20x15 thumbnails of the network
input, cosine similarity; near-duplicates, within 3 m and 15° of an earlier seed, are skipped). Seeds
start at the grid's camera height. A :class:`Localizer` holds the network, the retrieval database and a
:class:`locate.search.Refiner` (the render-and-compare search, which knows no network) that refines the
seeds.

The query camera (size and field of view) is a :class:`render.camera.Camera`: by default the run's
training dataset's (:func:`run_camera`); a query dataset's is :func:`render.store.dataset_camera`.

:func:`localize_images`: one query view from its lean images (numpy arrays: a photo's segmentation, say), the
answer with its position in the model CRS and in WGS84 (what ``citygeo locate RUN --edges E.png --faces F.png``
prints).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from pyproj import CRS

from citygeo.angles import heading_from_yaw
from citygeo.bundle import Bundle, read_bundle
from citygeo.crs import crs_label, parse_crs, to_wgs84
from citygeo.errors import CityGeoError
from learn.data import LeanViews, channel_scale, reduce_images, reduction_factor, select_views, store_size
from learn.evaluate import dataset_path, load_model
from learn.labels import LabelCodec
from learn.retrieval import Describer, normalize, search
from learn.runs import read_config
from learn.runtime import resolve_device
from locate.search import REFINE, Answer, Refiner, SearchConfig, full_poses, yaw_diff
from render.camera import Camera
from render.store import dataset_camera, open_dataset
from render.verify import verify_chunks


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
        edges and faces to refine; optionally ``unknown`` and ``sky``): the network's answer (x, y, yaw,
        pitch) and the final :class:`Answer` (the network's answer at the grid's camera height without
        refinement)."""
        x = self.network_input(images)
        prior = self.predict(x)
        if self.refine != "local":
            return prior[0], Answer(full_poses(prior[0], self.camera_height, self.camera.fov_deg)[0], float("nan"),
                                    0, 0.0, prior)
        seeds = np.concatenate([prior, self.retrieve(x, self.config.seeds)[0]])
        return prior[0], self.localize(images["edges"], images["faces"], seeds, unknown=images.get("unknown"),
                                       sky=images.get("sky"))


def localize_images(run_dir: str | Path, images: Mapping[str, np.ndarray], *, aoi_dir: str | Path | None = None,
                    camera: Camera | None = None, refine: str = "local", config: SearchConfig | None = None,
                    device: str = "cpu", localizer: Localizer | None = None) -> dict[str, Any]:
    """Where one query view was taken, from its lean images: the network's answer refined by render and compare.

    Parameters
    ----------
    run_dir : str or Path
        A training run folder (``citygeo train``); ignored when ``localizer`` is given.
    images : mapping of str to numpy.ndarray
        Channel name -> (h, w) image at the query camera's size: ``edges`` and ``faces`` 0/1 (both needed to
        refine), ``depth`` uint16 in the store's encoding; every channel the run was trained on; optionally
        ``unknown`` (pixels the segmentation could not tell) and ``sky`` 0/1 masks.
    aoi_dir : str or Path, optional
        The AOI bundle to search in (default: the run's own).
    camera : render.camera.Camera, optional
        The query camera (default: the run's training camera, :func:`run_camera`).
    refine : {"local", "none"}
        ``local``: render-and-compare search around the seeds; ``none``: the network's answer alone.
    config : locate.search.SearchConfig, optional
        The search schedule (default :class:`locate.search.SearchConfig`; see :func:`locate.search_preset`).
    device : str
        The network's device (``cpu``, ``cuda``, ``auto``).
    localizer : Localizer, optional
        A localizer already built (reused across queries: the network and the retrieval database load once).

    Returns
    -------
    dict
        ``x``, ``y`` (model CRS, named by ``crs``, e.g. ``EPSG:25833``), ``lat``, ``lon`` (WGS84),
        ``heading_deg`` (clockwise from north), ``yaw_deg`` (counter-clockwise from east), ``pitch_deg``,
        ``score`` (the render-and-compare score, None without refinement) and ``prior``: the same position keys
        for the network's answer.

    Raises
    ------
    CityGeoError
        The run or the AOI is missing or does not match, or an image has the wrong size or a channel is missing.
    """
    loc = localizer or Localizer(run_dir, aoi_dir, camera=camera, refine=refine, config=config, device=device)
    need = set(loc.channels) | ({"edges", "faces"} if loc.refine == "local" else set())
    missing = sorted(need - set(images))
    if missing:
        raise CityGeoError(f"localize_images: the run needs the {' and '.join(missing)} image(s)")
    size = (loc.camera.height, loc.camera.width)
    for name, img in images.items():
        if np.shape(img) != size:
            raise CityGeoError(f"localize_images: the {name} image is {np.shape(img)}; the camera's is {size} (h, w)")
    prior, ans = loc.localize_view(images)
    return answer_position(loc, prior, ans)


def answer_position(loc: Localizer, prior: np.ndarray, answer: Answer) -> dict[str, Any]:
    """A localization's answer as a JSON-ready dict (:func:`localize_images`' keys): x, y in the AOI's CRS
    (named by ``crs``), lat, lon, heading, yaw, pitch, score, and the same position keys under ``prior``."""
    crs = parse_crs(loc.bundle.meta.get("crs_wkt") or loc.bundle.meta.get("crs"))
    to_ll = to_wgs84(crs) if crs is not None else None

    def where(p: np.ndarray) -> dict[str, Any]:
        lon, lat = to_ll.transform(float(p[0]), float(p[1])) if to_ll is not None else (None, None)
        yaw = float(p[2]) % 360.0
        return {"x": float(p[0]), "y": float(p[1]), "lat": None if lat is None else float(lat),
                "lon": None if lon is None else float(lon), "heading_deg": float(heading_from_yaw(yaw)), "yaw_deg": yaw,
                "pitch_deg": float(p[3])}
    return {**where(answer.pose), "crs": crs_label(crs),
            "score": float(answer.score) if np.isfinite(answer.score) else None, "prior": where(prior)}
