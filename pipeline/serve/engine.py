"""The service's one adapter over the localizer's front door (:func:`locate.api.open_map`).

Every call into ``locate`` the service makes is here: opening the map, describing it (``GET /map``),
turning a request's fields and uploads into a query and a prior exactly as ``citygeo locate MAP --labels ...``
does (:func:`locate.priors.flag_prior`, :meth:`locate.api.Map.query_from_files`), locating it and rendering
the answer. Bad input is a :class:`citygeo.errors.CityGeoError` with one line; :class:`Engine` never writes
to the map.
"""

from __future__ import annotations

import base64
import io
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.errors import CityGeoError

FILE_FIELDS = ("labels", "edges", "faces", "depth", "photo")
"""Upload fields: a label map, or edges + faces masks (+ depth), and the photo (its EXIF)."""
NUMBER_FIELDS = ("fov", "lat", "lon", "x", "y", "radius_m", "heading_deg", "heading_tol_deg")
FLAG_FIELDS = ("roll", "height", "render", "no_prior")
TEXT_FIELDS = ("label_set", "fov_range")
FIELDS = (*FILE_FIELDS, *NUMBER_FIELDS, *FLAG_FIELDS, *TEXT_FIELDS)
TRUE, FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off", "")
FLAG_NAMES = (("--prior-xy X,Y", "x, y"), ("--prior LAT,LON", "lat, lon"), ("--prior-xy", "x, y"),
              ("--prior-heading DEG", "heading_deg"), ("--prior-heading", "heading_deg"),
              ("--heading-tol", "heading_tol_deg"), ("--radius", "radius_m"), ("--no-prior", "no_prior"),
              ("--prior ", "lat, lon "))
_TMP = re.compile(r"\S*citygeo-query-[^/\s]+/(\w+)\.\w+")


class Engine:
    """One map, opened once (the network, the index's database, the scenes), answering queries.

    ``search``: the refinement's schedule (default the map's own: ``citygeo locate``'s); ``device``: an AOI
    network's device."""

    def __init__(self, path: str | Path, *, search: str | None = None, device: str = "cpu") -> None:
        from locate.api import map_kind, open_map
        from locate.search import search_preset

        self.path = Path(path)
        self.search = search
        config = search_preset(search or "default") if map_kind(self.path) == "aoi" else None
        self.map = open_map(self.path, search=search, device=device, config=config)  # as citygeo locate opens it
        self.warm()

    def warm(self) -> None:
        """Load what the first query would (the scenes of the AOI, or of an index's first
        :data:`locate.index.citywide.MAX_SCENES` tiles, and their scorers), so it is paid at start-up."""
        b = self.map.backend
        if self.map.kind == "aoi":
            refiners = [b.search]
        else:
            from locate.index.citywide import MAX_SCENES

            refiners = [b.refiner(t) for t in range(min(len(b.tiles.names), MAX_SCENES))]
        for ref in refiners:
            for factor in (1, 2):
                ref.scorer(factor)

    # -- GET /map -------------------------------------------------------------------------------------------
    def describe(self) -> dict[str, Any]:
        """The map's kind, extent (model CRS and WGS84), CRS, camera and footprints (GeoJSON, WGS84)."""
        import json

        from citygeo.crs import to_wgs84

        m = self.map
        x0, y0, x1, y1 = m.extent_xy
        lons, lats = to_wgs84(m.crs).transform([x0, x1, x0, x1], [y0, y0, y1, y1])
        cam = m.camera
        foot = m.footprints_wgs84()
        keep = [c for c in ("building_id", "height", "height_m") if c in foot.columns]
        return {"kind": m.kind, "path": self.path.name, "crs": m.crs_label, "crs_wkt": m.crs.to_wkt(),
                "extent": [x0, y0, x1, y1],
                "extent_wsen": [min(lons), min(lats), max(lons), max(lats)],
                "camera": {"width": cam.width, "height": cam.height, "fov_deg": float(cam.fov_deg)},
                "search": self.search, "footprints": json.loads(foot[[*keep, "geometry"]].to_json())}

    # -- POST /locate ---------------------------------------------------------------------------------------
    def locate(self, fields: dict[str, str], files: dict[str, bytes]) -> dict[str, Any]:
        """The single-query JSON of ``citygeo locate MAP ...`` for one request's ``fields`` and uploaded
        ``files`` (see :data:`FIELDS`); with ``render``, also ``query_png`` and ``render_png`` (base64 PNGs:
        edges over faces of the query as the search sees it, and at the answer with the query camera);
        ``warnings``: what the command line would have warned about (e.g. no field of view given), if
        anything."""
        from locate.priors import flag_prior

        unknown = sorted((set(fields) | set(files)) - set(FIELDS))
        if unknown:
            raise CityGeoError(f"unknown field {unknown[0]!r}; the fields are {', '.join(FIELDS)}")
        misplaced = sorted(set(fields) & set(FILE_FIELDS)) + sorted(set(files) - set(FILE_FIELDS))
        if misplaced:
            raise CityGeoError(f"field {misplaced[0]!r}: give "
                               + ("it as a file upload" if misplaced[0] in FILE_FIELDS else "it as a form value"))
        num = {k: _number(k, fields[k]) for k in NUMBER_FIELDS if k in fields}
        flag = {k: _flag(k, fields[k]) for k in FLAG_FIELDS if k in fields}
        label_set = fields.get("label_set") or None
        if label_set is not None:
            _check_label_set(label_set)
        for a, b in (("lat", "lon"), ("x", "y")):
            if (a in num) != (b in num):
                raise CityGeoError(f"a prior needs both {a} and {b}")
        if "lat" in num and "x" in num:
            raise CityGeoError("give the prior either as lat, lon or as x, y, not both")
        m = self.map
        try:
            prior = flag_prior(m.meta, prior_xy=f"{num['x']!r},{num['y']!r}" if "x" in num else None,
                               prior_latlon=f"{num['lat']!r},{num['lon']!r}" if "lat" in num else None,
                               radius=num.get("radius_m"), heading=num.get("heading_deg"),
                               heading_tol=num.get("heading_tol_deg"), no_prior=flag.get("no_prior", False))
        except CityGeoError as exc:  # the command line's flags named as the request's fields
            text = str(exc)
            for flag_name, field_name in FLAG_NAMES:
                text = text.replace(flag_name, field_name)
            raise CityGeoError(text) from None
        if not files:
            raise CityGeoError("nothing to locate: upload labels (with label_set), or edges and faces, or a photo "
                               "with its labels")
        try:
            with _Warnings() as said:
                q = m.query_from_files(**{k: files.get(k) for k in FILE_FIELDS}, label_set=label_set,
                                       fov=num.get("fov"), fov_range=fields.get("fov_range") or None,
                                       roll=flag.get("roll", False), height=flag.get("height", False),
                                       use_exif_prior=not flag.get("no_prior", False))
                a = m.locate(q, prior)
        except CityGeoError as exc:
            raise CityGeoError(_TMP.sub(r"\1", str(exc))) from None  # the upload's field, not a temporary path
        out = a.as_json()
        if said.messages:  # what the command line would warn about, in the answer instead of the server's log
            out["warnings"] = said.messages
        if flag.get("render"):
            out["query_png"] = _overlay_png({"edges": q.edges, "faces": q.faces})  # as the search sees the query
            if a.result is not None and a.result.found:
                out["render_png"] = _overlay_png(m.render(a))
        return out


class _Warnings:
    """The ``citygeo`` logger's warnings of this thread during a block, kept (``messages``) instead of logged."""

    def __enter__(self) -> _Warnings:
        import logging
        import threading

        self.messages: list[str] = []
        self.thread = threading.get_ident()
        self.logger = logging.getLogger("citygeo")
        self.logger.addFilter(self.keep)
        return self

    def keep(self, record: Any) -> bool:
        import logging

        if record.thread == self.thread and record.levelno == logging.WARNING:
            self.messages.append(_TMP.sub(r"\1", record.getMessage()))
            return False
        return True

    def __exit__(self, *exc: Any) -> None:
        self.logger.removeFilter(self.keep)


def _number(name: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise CityGeoError(f"field {name} = {text[:40]!r}: not a number") from None
    if not math.isfinite(v):
        raise CityGeoError(f"field {name} = {text[:40]!r}: not a finite number")
    return v


def _flag(name: str, text: str) -> bool:
    t = text.strip().lower()
    if t in TRUE:
        return True
    if t in FALSE:
        return False
    raise CityGeoError(f"field {name} = {text[:40]!r}: give true or false")


def _check_label_set(name: str) -> None:
    """Only the built-in label sets over HTTP: a MAP.toml path would read the server's files."""
    from render.label_sets import BUILTIN

    if name not in BUILTIN:
        raise CityGeoError(f"label_set {name[:40]!r}: use one of {', '.join(sorted(BUILTIN))}")


def _overlay_png(images: dict[str, np.ndarray]) -> str:
    """Edges (dark) over faces (blue) on white, as a base64 PNG."""
    from PIL import Image

    e, f = images["edges"] > 0, images["faces"] > 0
    img = np.full((*e.shape, 3), 255, np.uint8)
    img[f] = (158, 189, 230)
    img[e] = (13, 13, 26)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode("ascii")
