"""``index.json`` checked by type and range before anything reads it: every missing or wrong field named.

:func:`index_problems` walks the fields the readers use (the query camera, the extent, the CRS, the tiles,
the grid, the counts, the retrieval settings, the calibrated confidence, the parts list) and returns one
short line per problem (``camera.width: missing``, ``confidence.threshold: nan, must be a finite number in
[0, 1]``); :func:`check_index_meta` raises them as one :class:`CityGeoError` naming the file. Fields it does
not know are left alone (a newer stage may add them).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from citygeo.errors import CityGeoError

RETRIEVAL_BACKENDS = ("auto", "numpy", "faiss-flat", "faiss-ivf", "faiss-ivfpq")
"""The retrieval backends (those of :data:`learn.place_index.BACKENDS`, a layer above; a test keeps them equal)."""
SHOWN = 6
"""Problems named in the error line (the count says how many more)."""


class _Problems:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def add(self, where: str, text: str) -> None:
        self.lines.append(f"{where}: {text}")

    def get(self, doc: Any, key: str, where: str, kind: type | tuple[type, ...], what: str) -> Any:
        """``doc[key]`` when it is of ``kind`` (a problem and None otherwise)."""
        if not isinstance(doc, dict):
            return None
        if key not in doc:
            self.add(where, "missing")
            return None
        v = doc[key]
        if not isinstance(v, kind) or (isinstance(v, bool) and bool not in (kind if isinstance(kind, tuple)
                                                                             else (kind,))):
            self.add(where, f"{_show(v)}, must be {what}")
            return None
        return v

    def number(self, doc: Any, key: str, where: str, lo: float = -math.inf, hi: float = math.inf, *,
               lo_open: bool = False, hi_open: bool = False, whole: bool = False, optional: bool = False) -> Any:
        if optional and (not isinstance(doc, dict) or doc.get(key) is None):
            return None
        rng = _range(lo, hi, lo_open, hi_open)
        what = f"a {'whole' if whole else 'finite'} number{rng}"
        v = self.get(doc, key, where, int if whole else (int, float), what)
        if v is None:
            return None
        try:
            f = float(v)
        except OverflowError:
            f = math.inf
        ok = math.isfinite(f) and (f > lo if lo_open else f >= lo) and (f < hi if hi_open else f <= hi)
        if not ok:
            self.add(where, f"{_show(v)}, must be {what}")
            return None
        return v

    def numbers(self, doc: Any, key: str, where: str, n: int | None, **rng: Any) -> list[float] | None:
        v = self.get(doc, key, where, list, f"a list of {n or 'some'} numbers")
        if v is None:
            return None
        if n is not None and len(v) != n:
            self.add(where, f"{len(v)} values, must be {n} numbers")
            return None
        out = [self.number({"v": x}, "v", f"{where}[{i}]", **rng) for i, x in enumerate(v)]
        return None if any(x is None for x in out) else out  # type: ignore[return-value]


def _range(lo: float, hi: float, lo_open: bool, hi_open: bool) -> str:
    if lo == -math.inf and hi == math.inf:
        return ""
    if hi == math.inf:
        return f" {'above' if lo_open else 'at least'} {lo:g}"
    if lo == -math.inf:
        return f" {'below' if hi_open else 'at most'} {hi:g}"
    return f" in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"


def _show(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _box(p: _Problems, doc: Any, key: str, where: str) -> None:
    b = p.numbers(doc, key, where, 4)
    if b is not None and not (b[0] < b[2] and b[1] < b[3]):
        p.add(where, f"{b}, its minimum must be below its maximum in x and y")


def index_problems(meta: Any, *, complete: bool = True) -> list[str]:
    """The problems of an ``index.json`` document, one line each (empty when sound). ``complete``: a finished
    index (its confidence is checked too)."""
    p = _Problems()
    if not isinstance(meta, dict):
        return ["not a JSON object"]
    p.get(meta, "id", "id", str, "a text")
    p.number(meta, "version", "version", 1, whole=True)
    crs = p.get(meta, "crs", "crs", str, "a CRS name (EPSG:...)")
    wkt = meta.get("crs_wkt")
    if wkt is not None and not isinstance(wkt, str):
        p.add("crs_wkt", f"{_show(wkt)}, must be a CRS in WKT")
    elif crs is not None or wkt:
        from pyproj import CRS
        from pyproj.exceptions import CRSError

        try:
            CRS.from_user_input(wkt or crs)
        except CRSError:
            p.add("crs_wkt" if wkt else "crs", f"{_show(wkt or crs)}, not a CRS pyproj knows")
    ext = p.get(meta, "extent", "extent", dict, "an object")
    if ext is not None:
        _box(p, ext, "bbox", "extent.bbox")
        wgs = p.numbers(ext, "bbox_wgs84", "extent.bbox_wgs84", 4)
        if wgs is not None and not (-180 <= wgs[0] < wgs[2] <= 180 and -90 <= wgs[1] < wgs[3] <= 90):
            p.add("extent.bbox_wgs84", f"{wgs}, must be W,S,E,N degrees (longitude in ±180, latitude in ±90)")
    tiles = p.get(meta, "tiles", "tiles", list, "a list of tiles")
    if tiles is not None:
        if not tiles:
            p.add("tiles", "empty, an index has at least one tile")
        for i, t in enumerate(tiles):
            w = f"tiles[{i}]"
            if not isinstance(t, dict):
                p.add(w, f"{_show(t)}, must be an object")
                continue
            p.get(t, "name", f"{w}.name", str, "a text")
            path = p.get(t, "path", f"{w}.path", str, "a path inside the index")
            if path is not None and (Path(path).is_absolute() or ".." in Path(path).parts or "\0" in path):
                p.add(f"{w}.path", f"{_show(path)}, must be a path inside the index")
            _box(p, t, "bounds", f"{w}.bounds")
    cam = p.get(meta, "camera", "camera", dict, "an object (width, height, fov_deg)")
    if cam is not None:
        p.number(cam, "width", "camera.width", 2, 65536, whole=True)
        p.number(cam, "height", "camera.height", 2, 65536, whole=True)
        p.number(cam, "fov_deg", "camera.fov_deg", 0, 180, lo_open=True, hi_open=True)
    views = p.get(meta, "views", "views", dict, "an object (width, height)")
    if views is not None:
        p.number(views, "width", "views.width", 2, 65536, whole=True)
        p.number(views, "height", "views.height", 2, 65536, whole=True)
    grid = p.get(meta, "grid", "grid", dict, "an object (step, yaw_step, pitch, camera_height)")
    if grid is not None:
        p.number(grid, "step", "grid.step", 0, 1e5, lo_open=True)
        p.number(grid, "yaw_step", "grid.yaw_step", 0, 360, lo_open=True)
        p.number(grid, "camera_height", "grid.camera_height", 0, 1000, lo_open=True, optional=True)
        p.numbers(grid, "pitch", "grid.pitch", None, lo=-90, hi=90, lo_open=True, hi_open=True)
    counts = p.get(meta, "counts", "counts", dict, "an object")
    if counts is not None:
        got = {k: p.number(counts, k, f"counts.{k}", 0, whole=True)
               for k in ("tiles", "views", "valid_views", "descriptors")}
        if tiles and got["tiles"] is not None and got["tiles"] != len(tiles):
            p.add("counts.tiles", f"{got['tiles']}, but index.json lists {len(tiles)} tiles")
        if got["descriptors"] == 0:
            p.add("counts.descriptors", "0, an index needs at least one view")
        if None not in (got["descriptors"], got["valid_views"]) and got["descriptors"] > got["valid_views"]:
            p.add("counts.descriptors", f"{got['descriptors']}, more than the {got['valid_views']} valid views")
    desc = p.get(meta, "descriptor", "descriptor", dict, "an object (the descriptor's dim, ...)")
    if desc is not None:
        p.number(desc, "dim", "descriptor.dim", 1, 1 << 16, whole=True)
    ret = meta.get("retrieval")
    if ret is not None:
        if not isinstance(ret, dict):
            p.add("retrieval", f"{_show(ret)}, must be an object")
        else:
            backend = p.get(ret, "backend", "retrieval.backend", str, "a text")
            if backend is not None and backend not in RETRIEVAL_BACKENDS:
                p.add("retrieval.backend", f"{_show(backend)}, must be one of {', '.join(RETRIEVAL_BACKENDS)}")
            p.number(ret, "nlist", "retrieval.nlist", 1, whole=True, optional=True)
            p.number(ret, "nprobe", "retrieval.nprobe", 1, whole=True, optional=True)
    if complete:
        _confidence(p, meta)
    version = meta.get("version")
    if isinstance(version, int) and version >= 2 and not isinstance(meta.get("parts"), list):
        p.add("parts", "missing" if "parts" not in meta else f"{_show(meta['parts'])}, must be a list of parts")
    return p.lines


def _confidence(p: _Problems, meta: dict[str, Any]) -> None:
    conf = p.get(meta, "confidence", "confidence", dict, "an object (the calibrated model and threshold)")
    if conf is None:
        return
    fitted = p.get(conf, "fitted", "confidence.fitted", bool, "true or false")
    if "threshold" in conf or fitted:
        p.number(conf, "threshold", "confidence.threshold", 0, 1)
    if fitted:
        features = conf.get("features")
        n = len(features) if isinstance(features, list) else None
        p.numbers(conf, "weights", "confidence.weights", None if n is None else n + 1)
        p.numbers(conf, "mean", "confidence.mean", n)
        p.numbers(conf, "scale", "confidence.scale", n, lo=0, lo_open=True)


def check_index_meta(meta: Any, path: str | Path, *, complete: bool = True) -> None:
    """Raise one :class:`CityGeoError` naming ``path`` and its bad fields (see :func:`index_problems`)."""
    problems = index_problems(meta, complete=complete)
    if problems:
        more = f" and {len(problems) - SHOWN} more" if len(problems) > SHOWN else ""
        raise CityGeoError(f"{path}: a damaged index.json: {'; '.join(problems[:SHOWN])}{more}; rebuild the index")


__all__ = ["check_index_meta", "index_problems"]
