"""The front door of localization: one map (an AOI run or an index), one query form of any kind, one answer.

::

    import locate

    m = locate.open_map("berlin-index")                        # or a training run folder
    q = m.query_from_files(labels="photo_labels.png", label_set="cityscapes-train", photo="photo.jpg")
    a = m.locate(q)                                            # the photo's EXIF GPS is the prior
    a.as_json()                                                # x, y, crs, lat, lon, heading_deg, ... reason
    a.to_frame()                                               # one row, a point at the answer

:func:`open_map` tells the two maps apart by their markers (``index.json``: an index; ``config.json``: a run).
:class:`Map` holds the map's backend (:class:`locate.localizer.Localizer` or
:class:`locate.index.citywide.CityLocalizer`, both a :class:`locate.engine.MapBackend`), and everything
after the candidates is :func:`locate.engine.locate_query`, the same for both. :class:`Located` is the
single-query JSON (``citygeo locate MAP --edges/--labels/--photo ...`` prints it) and the prediction row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.angles import heading_from_yaw
from citygeo.errors import CityGeoError
from locate.engine import Query, Result, locate_many
from locate.priors import Prior
from render.camera import Camera

KINDS = ("index", "aoi")


@dataclass
class Located:
    """One query's answer: the single-query JSON's fields (see :meth:`as_json`)."""

    x: float | None
    y: float | None
    crs: str | None
    lat: float | None
    lon: float | None
    heading_deg: float | None
    yaw_deg: float | None
    pitch_deg: float | None
    fov_deg: float | None
    roll_deg: float | None
    z: float | None
    confidence: float | None
    localized: bool
    reason: str | None
    alternatives: list[dict[str, Any]]
    ms: float
    score: float | None = None
    tile: str | None = None
    network: dict[str, Any] | None = None
    prior: dict[str, Any] | None = None
    image: dict[str, Any] | None = None
    searched: dict[str, Any] = field(default_factory=dict)
    hypotheses: int = 0
    candidates: dict[str, int] = field(default_factory=dict)
    form: str = "lean"
    score_mode: str | None = None
    result: Result | None = field(default=None, repr=False)
    query: Query | None = field(default=None, repr=False)

    def as_json(self) -> dict[str, Any]:
        """The single-query JSON: ``x``, ``y`` (in ``crs``), ``lat``, ``lon``, ``heading_deg`` (clockwise
        from north), ``yaw_deg`` (counter-clockwise from east), ``pitch_deg``, ``fov_deg``, ``roll_deg``,
        ``confidence``, ``localized``, ``reason`` (why not localized, or null), ``alternatives`` (the best
        distinct other answers: x, y, lat, lon, heading_deg, score), ``ms``; then ``score``, ``tile``,
        ``network`` (an AOI network's own answer), ``prior`` (the prior used and its ``source``), ``image``
        (the query image's fit and field of view), ``pred_z`` / ``pred_roll_deg`` / ``pred_fov_deg`` where
        searched, ``hypotheses``, ``candidates`` (per channel) and ``form``."""
        out = {k: getattr(self, k) for k in ("x", "y", "crs", "lat", "lon", "heading_deg", "yaw_deg", "pitch_deg",
                                             "fov_deg", "roll_deg", "confidence", "localized", "reason",
                                             "alternatives", "ms", "score", "tile", "network", "prior")}
        if self.image is not None:
            out["image"] = self.image
        out.update(self.searched)
        out.update(hypotheses=self.hypotheses, candidates=self.candidates, form=self.form, score_mode=self.score_mode)
        return {k: _clean(v) for k, v in out.items()}

    def to_frame(self) -> Any:
        """One row, a point geometry at the answer (empty where there is none), in the map's CRS."""
        import geopandas as gpd
        import shapely

        row = {k: v for k, v in self.as_json().items() if not isinstance(v, (dict, list))}
        row["prior_source"] = (self.prior or {}).get("source")
        geom = shapely.points(self.x, self.y) if self.x is not None else None
        return gpd.GeoDataFrame([row], geometry=[geom], crs=self.crs)


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (np.floating, np.integer)):
        return _clean(v.item())
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


def map_kind(path: str | Path) -> str:
    """``index`` or ``aoi`` by the folder's marker; a folder that is neither is a :class:`CityGeoError`."""
    from citygeo.index_meta import is_index_dir

    p = Path(path)
    if is_index_dir(p):
        return "index"
    if (p / "config.json").is_file():
        return "aoi"
    if not p.exists():
        raise CityGeoError(f"{p}: no such map (give a training run folder or a localization index)")
    raise CityGeoError(f"{p}: neither a training run (config.json) nor a localization index (index.json)")


def open_map(path: str | Path, *, search: str | None = None, device: str = "cpu", camera: Camera | None = None,
             aoi: str | Path | None = None, refine: str = "local", seeds: int | None = None,
             config: Any = None, backend: Any = None) -> Map:
    """A map ready to locate queries: an AOI run folder (``citygeo train``) or an index (``citygeo index``).

    Parameters
    ----------
    path : str or Path
        The run or index folder (told apart by its marker: :func:`map_kind`).
    search : str, optional
        The refinement's schedule (:data:`locate.search.SEARCH_PRESETS`; default: the AOI's ``default``, the
        index's ``fast``).
    device : str
        An AOI network's device (``cpu``, ``cuda``, ``auto``).
    camera : render.camera.Camera, optional
        The default query camera (default: the run's training camera, the index's camera).
    aoi : str or Path, optional
        A run's AOI bundle (default its own); refused over an index.
    refine : {"local", "none"}
        A run's refinement (``none``: the network's answer alone); ``none`` is refused over an index.
    seeds : int, optional
        A run's retrieval seeds besides the network's answer; refused over an index.
    config : SearchConfig or CityConfig, optional
        The whole schedule: a run's :class:`locate.search.SearchConfig`, an index's
        :class:`locate.engine.LocateConfig`.
    backend : Localizer or CityLocalizer, optional
        One already built (the map reuses it).

    Returns
    -------
    Map
        The map, its ``kind`` (``index`` or ``aoi``), CRS, camera and extent.

    Raises
    ------
    CityGeoError
        Not a map, or an option that does not apply to its kind.
    """
    kind = map_kind(path)
    if kind == "index":
        for flag, bad in (("--aoi", aoi is not None), ("--refine none", refine != "local"),
                          ("--seeds", seeds is not None)):
            if bad:
                raise CityGeoError(f"{flag}: applies to a training run folder, not to the index {path}")
        if backend is None:
            from locate.index.citywide import CityConfig, CityLocalizer

            cfg = config if config is not None else CityConfig(**({"search": search} if search else {}))
            backend = CityLocalizer(path, camera=camera, config=cfg)
        return Map(Path(path), kind, backend)
    if backend is None:
        from locate.localizer import Localizer
        from locate.search import search_preset

        cfg = config if config is not None else search_preset(search or "default",
                                                              **({"seeds": seeds} if seeds is not None else {}))
        backend = Localizer(path, aoi, camera=camera, refine=refine, config=cfg, device=device)
    return Map(Path(path), kind, backend)


class Map:
    """A map (an AOI run or an index) and the one localizer over it (see the module doc)."""

    def __init__(self, path: Path, kind: str, backend: Any) -> None:
        from citygeo.crs import parse_crs

        self.path = path
        self.kind = kind
        self.backend = backend
        if kind == "index":
            from citygeo.index_meta import index_crs

            self.meta: dict[str, Any] = backend.meta
            self.crs = index_crs(self.meta)
            x0, y0, x1, y1 = (float(v) for v in self.meta["extent"]["bbox"])
        else:
            bm = backend.bundle.meta
            self.crs = parse_crs(bm.get("crs_wkt") or bm.get("crs"))
            (ox, oy), (w, h) = backend.bundle.origin, backend.bundle.size
            x0, y0, x1, y1 = ox, oy, ox + w, oy + h
            self.meta = {"extent": {"bbox": [x0, y0, x1, y1]}, "crs": bm.get("crs"),
                         "crs_wkt": bm.get("crs_wkt") or bm.get("crs")}
        self.extent_xy = (x0, y0, x1, y1)

    @property
    def camera(self) -> Camera:
        return self.backend.camera

    @property
    def crs_label(self) -> str | None:
        from citygeo.crs import crs_label

        return crs_label(self.crs)

    # -- geometry -------------------------------------------------------------------------------------------
    def footprints_wgs84(self) -> Any:
        """The map's building footprints in WGS84 (a GeoDataFrame; an index's tiles deduplicated)."""
        import geopandas as gpd
        import pandas as pd

        if self.kind == "index":
            t = self.backend.tiles
            frames = [t.bundle(i).buildings() for i in range(len(t.names))]
            b = gpd.GeoDataFrame(pd.concat(frames, ignore_index=True), crs=frames[0].crs)
            b = b.drop_duplicates("building_id") if "building_id" in b.columns else b
        else:
            b = self.backend.bundle.buildings()
        if b.crs is None and self.crs is not None:
            b = b.set_crs(self.crs)
        return b.to_crs("EPSG:4326") if b.crs is not None else b

    def prior_from_xy(self, x: float, y: float, radius_m: float | None = None, heading_deg: float | None = None,
                      heading_tol_deg: float | None = None, what: str = "the prior") -> Prior:
        """A prior in the map's CRS, checked to reach the map's area."""
        from locate.priors import DEFAULT_RADIUS_M, check_inside

        p = Prior.from_xy(x, y, radius_m if radius_m is not None else DEFAULT_RADIUS_M, heading_deg,
                          heading_tol_deg)
        check_inside(self.meta, p, what)
        return p

    def prior_from_latlon(self, lat: float, lon: float, radius_m: float | None = None,
                          heading_deg: float | None = None, heading_tol_deg: float | None = None,
                          what: str = "the prior") -> Prior:
        """A prior in WGS84, checked to reach the map's area."""
        from locate.priors import DEFAULT_RADIUS_M, check_inside

        p = Prior.from_latlon(self.meta, lat, lon, radius_m if radius_m is not None else DEFAULT_RADIUS_M,
                              heading_deg, heading_tol_deg)
        check_inside(self.meta, p, what)
        return p

    # -- queries --------------------------------------------------------------------------------------------
    def query_from_files(self, *, edges: Any = None, faces: Any = None, depth: Any = None, labels: Any = None,
                         label_set: str | None = None, photo: Any = None, fov: float | None = None,
                         fov_range: str | tuple[float, float] | None = None, roll: bool = False,
                         height: bool = False, fit: str = "auto", lines: bool = False, score: str | None = None,
                         use_exif_prior: bool = True) -> Query:
        """One query from image files (paths or bytes): masks or a label map of any size
        (:func:`locate.photo.query.build_query`), a photo's EXIF field of view and GPS fix (the query's prior
        unless ``use_exif_prior`` is off), and the camera unknowns to search."""
        from locate.photo.query import build_query, query_info

        with _as_paths(edges=edges, faces=faces, depth=depth, labels=labels, photo=photo) as p:
            base = self.camera
            if isinstance(fov_range, tuple):
                fov_range = f"{fov_range[0]}:{fov_range[1]}"
            fq = build_query(camera_size=(base.width, base.height), run_fov=base.fov_deg, edges=p["edges"],
                             faces=p["faces"], labels=p["labels"], label_set_name=label_set, photo=p["photo"],
                             fov=fov, fov_range=fov_range, fit=fit, lines=lines)
            d = None
            if p["depth"] is not None:
                from locate.photo.png import read_png

                d = read_png(p["depth"], "depth", (base.width, base.height))
            prior = source = None
            if p["photo"] is not None and use_exif_prior:
                prior, source = self._exif_prior(p["photo"])
        m = fq.masks
        form = "photo" if photo is not None else ("labels" if labels is not None else "masks")
        cam = replace(base, fov_deg=fq.camera_fov(base.fov_deg))
        return Query(m.edges, m.faces, cam, form=form, unknown=m.unknown, sky=m.sky, depth=d,
                     fov_range=fq.fov_range, roll=bool(roll), height=bool(height), score=score, prior=prior,
                     prior_source=source, info=query_info(fq, base.fov_deg), file=fq)

    def query_from_arrays(self, edges: np.ndarray, faces: np.ndarray, *, camera: Camera | None = None,
                          form: str = "lean", **kw: Any) -> Query:
        """One query from its lean images at ``camera``'s size (default the map's camera)."""
        return Query(np.asarray(edges), np.asarray(faces), camera or self.camera, form=form, **kw)

    def _exif_prior(self, photo: Path) -> tuple[Prior | None, str | None]:
        from locate.photo.gps import HEADING_TOL_DEG, photo_fix
        from locate.priors import check_inside

        fix = photo_fix(photo)
        if fix is None:
            return None, None
        p = Prior.from_latlon(self.meta, fix.lat, fix.lon, fix.accuracy_m, fix.heading_deg,
                              HEADING_TOL_DEG if fix.heading_deg is not None else None)
        check_inside(self.meta, p, f"--photo {photo}'s EXIF GPS fix")
        return p, "exif"

    # -- locating -------------------------------------------------------------------------------------------
    def check_query(self, query: Query) -> None:
        """Refuse, in one line, what this map cannot do with the query."""
        if self.kind == "index" and query.depth is not None:
            raise CityGeoError(f"--depth: the index {self.path} locates by edges and faces; it has no depth network")
        if self.kind == "aoi":
            ch = self.backend.channels
            if "depth" in ch and query.depth is None:
                raise CityGeoError(f"the run needs --depth (it was trained on {'+'.join(ch)})")
            if query.depth is not None and "depth" not in ch:
                raise CityGeoError(f"--depth: the run was trained on {'+'.join(ch)}, not on depth images")

    def locate(self, query: Query, prior: Prior | None = None) -> Located:
        """Locate one query (its own prior, e.g. a photo's EXIF fix, where ``prior`` is None)."""
        return self.locate_many([query], [prior])[0]

    def locate_many(self, queries: list[Query], priors: list[Prior | None] | None = None,
                    sources: list[str | None] | None = None) -> list[Located]:
        """Locate queries: the map's candidates for all of them at once, then one search each."""
        priors = list(priors) if priors is not None else [None] * len(queries)
        sources = list(sources) if sources is not None else [None] * len(queries)
        for q in queries:
            self.check_query(q)
        use = [p if p is not None else q.prior for p, q in zip(priors, queries, strict=True)]
        src = [s if s is not None else ("given" if p is not None else q.prior_source if q.prior is not None
                                        else None) for s, p, q in zip(sources, priors, queries, strict=True)]
        results = locate_many(self.backend, queries, use, src)
        return [self.located(r, q) for r, q in zip(results, queries, strict=True)]

    def located(self, r: Result, q: Query) -> Located:
        """The :class:`Located` of an engine result."""
        from citygeo.crs import to_wgs84

        tr = to_wgs84(self.crs) if self.crs is not None else None

        def ll(x: float, y: float) -> tuple[float | None, float | None]:
            if tr is None or not (np.isfinite(x) and np.isfinite(y)):
                return None, None
            lon, lat = tr.transform(float(x), float(y))
            return float(lat), float(lon)

        def where(p: np.ndarray) -> dict[str, Any]:
            lat, lon = ll(p[0], p[1])
            yaw = float(p[2]) % 360.0
            return {"x": float(p[0]), "y": float(p[1]), "lat": lat, "lon": lon,
                    "heading_deg": float(heading_from_yaw(yaw)), "yaw_deg": yaw, "pitch_deg": float(p[3])}

        pose = r.pose
        found = r.found
        pos = where(pose) if found else dict.fromkeys(("x", "y", "lat", "lon", "heading_deg", "yaw_deg",
                                                      "pitch_deg"))
        searched: dict[str, Any] = {}
        fov = roll = z = None
        if found:
            z, roll, fov = float(pose[4]), float(pose[5]), float(pose[6])
            if q.file is not None:
                fov = float(q.file.fit.source_fov(fov))  # of the image as given
            if q.height:
                searched["pred_z"] = z
            if q.roll:
                searched["pred_roll_deg"] = roll
            if q.fov_range is not None:
                searched["pred_fov_deg"] = fov
                searched["pred_fov_fitted_deg"] = float(pose[6])
        alts = []
        for a, s in r.alternatives:
            w = where(a)
            alts.append({k: w[k] for k in ("x", "y", "lat", "lon", "heading_deg")} | {"score": float(s)})
        network = where(r.network) if r.network is not None else None
        prior = None
        if r.prior is not None:
            lat, lon = ll(r.prior.x, r.prior.y)
            prior = {**r.prior.as_dict(), "lat": lat, "lon": lon, "source": r.prior_source or "given"}
        tile = None
        if self.kind == "index" and r.tile >= 0:
            tile = self.backend.tiles.names[r.tile]
        return Located(**pos, crs=self.crs_label, fov_deg=fov, roll_deg=roll, z=z,
                       confidence=float(r.confidence) if np.isfinite(r.confidence) else None,
                       localized=bool(r.localized), reason=r.reason, alternatives=alts, ms=round(1e3 * r.seconds, 1),
                       score=float(r.score) if np.isfinite(r.score) else None, tile=tile, network=network, prior=prior,
                       image=q.info or None, searched=searched, hypotheses=int(r.hypotheses),
                       candidates=r.candidates.channels(), form=q.form, result=r, query=q,
                       score_mode=q.score or ("silhouette" if q.sky is not None else "lean"))

    def refiner_of(self, located: Located) -> Any:
        """The search (scene and scorers) at an answer: its tile's, with its query's camera."""
        r, q = located.result, located.query
        if r is None or q is None:
            raise CityGeoError("this answer carries no query to render against")
        return self.backend.refiner(max(r.tile, 0), q)

    def render(self, located: Located) -> dict[str, np.ndarray]:
        """The edges and faces (h, w) uint8 rendered at the answer, with its query's camera."""
        from render.camera import CameraPoses

        r = located.result
        if r is None or not r.found:
            raise CityGeoError(f"no answer to render ({located.reason})")
        ref = self.refiner_of(located)
        views = CameraPoses.from_array(r.pose[None], ref.bundle.origin, ref.ground(r.pose[:1], r.pose[1:2]))
        e, f = ref.scorer(1).render(views)
        return {"edges": np.asarray(e[0], np.uint8), "faces": np.asarray(f[0], np.uint8)}


class _as_paths:
    """Inputs given as bytes written to temporary files (a web upload), paths passed through."""

    def __init__(self, **items: Any) -> None:
        self.items = items
        self.tmp: Any = None

    def __enter__(self) -> dict[str, Path | None]:
        import tempfile

        out: dict[str, Path | None] = {}
        for k, v in self.items.items():
            if v is None or isinstance(v, (str, Path)):
                out[k] = None if v is None else Path(v)
                continue
            if self.tmp is None:
                self.tmp = tempfile.TemporaryDirectory(prefix="citygeo-query-")
            data = v if isinstance(v, (bytes, bytearray)) else v.read()
            path = Path(self.tmp.name) / f"{k}{_suffix(bytes(data))}"
            path.write_bytes(data)
            out[k] = path
        return out

    def __exit__(self, *exc: Any) -> None:
        if self.tmp is not None:
            self.tmp.cleanup()


def _suffix(data: bytes) -> str:
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return ".png"
    if data[:3] == b"\xff\xd8\xff":
        return ".jpg"
    return ".img"


def localize_images(run_dir: str | Path, images: dict[str, np.ndarray], *, aoi_dir: str | Path | None = None,
                    camera: Camera | None = None, refine: str = "local", config: Any = None, device: str = "cpu",
                    localizer: Any = None) -> dict[str, Any]:
    """Where one query view was taken in a run's AOI, from its lean images: the single-query JSON.

    Parameters
    ----------
    run_dir : str or Path
        A training run folder (``citygeo train``); ignored when ``localizer`` is given.
    images : dict of str to numpy.ndarray
        Channel name -> (h, w) image at the camera's size: ``edges`` and ``faces`` 0/1, ``depth`` where the run
        needs it; optionally ``unknown`` (pixels left out of the score) and ``sky``.
    aoi_dir : str or Path, optional
        The AOI bundle (default: the run's own).
    camera : render.camera.Camera, optional
        The query camera (default: the run's training camera).
    refine : {"local", "none"}
        ``none``: the network's answer alone.
    config : locate.search.SearchConfig, optional
        The search schedule.
    device : str
        The network's device.
    localizer : locate.localizer.Localizer, optional
        One already built (reused across queries).

    Returns
    -------
    dict
        :meth:`Located.as_json`: x, y, crs, lat, lon, heading_deg, yaw_deg, pitch_deg, fov_deg, roll_deg,
        confidence, localized, reason, alternatives, ms, and the network's own answer under ``network``.

    Raises
    ------
    CityGeoError
        The run or the AOI is missing or does not match, or an image has the wrong size or a channel is missing.
    """
    m = open_map(run_dir, backend=localizer, aoi=aoi_dir, camera=camera, refine=refine, config=config, device=device)
    loc = m.backend
    need = set(loc.channels) | ({"edges", "faces"} if loc.refine == "local" else set())
    missing = sorted(need - set(images))
    if missing:
        raise CityGeoError(f"localize_images: the run needs the {' and '.join(missing)} image(s)")
    size = (loc.camera.height, loc.camera.width)
    for name, img in images.items():
        if np.shape(img) != size:
            raise CityGeoError(f"localize_images: the {name} image is {np.shape(img)}; the camera's is {size} (h, w)")
    q = Query(np.asarray(images.get("edges", np.zeros(size, np.uint8))), np.asarray(images.get("faces",
              np.zeros(size, np.uint8))), loc.camera, form="masks", unknown=images.get("unknown"),
              sky=images.get("sky"), depth=images.get("depth"))
    return m.locate(q).as_json()
