"""``citygeo tiles``: split a large city model into AOI bundles on a regular grid, reading it once.

**Grid.** The tiles are ``tile`` x ``tile`` metre squares laid from the lower-left corner of the bounding
box (``bbox`` in the model CRS, or ``bbox_wgs84`` as W,S,E,N degrees, turned into the model CRS by its
densified outline's bounds); the box is rounded up to whole tiles, so the last row and column may reach
past it. Tile ``(ix, iy)`` covers ``[x0 + ix*tile, x0 + (ix+1)*tile] x [y0 + iy*tile, ...]`` and is the
folder ``tile_<ix>_<iy>``: a normal AOI bundle (:mod:`citygeo.bundle`), built like ``citygeo aoi`` with
the same preset, grid and margin, whose ``aoi.json`` has a ``tile`` entry. Each tile keeps the buildings
within ``margin`` metres of it, neighbours' included. When ``step`` divides ``tile`` the tiles' pose grids
join into one grid (``tiles.json`` says ``grid_joins``); neighbouring tiles then share their border
row / column of training positions (each bundle is complete on its own). Tiles with no building inside
them (only margin buildings, or none) are not built; ``tiles.json`` counts them.

**Streaming.** The sources are read once. CityGML streams through the CityGML reader into a builder-like
sink: when a building ends, its raw polygons are pickled to the spill file of every tile whose margin box
its bounds reach (``DIR/.spill/tile_<ix>_<iy>.pkl``, written through a bounded buffer); CityJSON streams
the same way, one CityJSONSeq feature at a time (a plain CityJSON document is parsed whole by its
loader). OBJ files are loaded whole (they are tile-sized) and split into per-tile pieces; OSM and
footprint files are read as 2D footprints for the whole file and extruded per tile. Each tile's city is
then built from its spill alone (:class:`~citygeo.city.CityBuilder`: the same validation, facets and
footprints as a whole-file load), so memory is bounded by one tile, not by the city, beyond what a
format's reader holds (2D footprints for OSM, the document for plain CityJSON).

**Resume.** ``tiles.json`` is written last and marks a finished run; the spill stays until then. A rerun
with the same inputs and settings skips the reading pass if it finished (``.spill/plan.json``) and every
tile already built with these settings. Other settings in a folder with tiles raise an error unless
``overwrite``.

Size: the spill, the router and the per-tile build are one streaming protocol over the spill files' format.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import math
import pickle
import resource
import shutil
import time
from collections import Counter, defaultdict
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from pyproj import CRS

from citygeo.aoi import GridOptions, aoi_from_city
from citygeo.bundle import AOI_JSON
from citygeo.city import City, CityBuilder, SurfaceClass
from citygeo.crs import CRS_HINT, crs_label, from_wgs84, parse_crs, swapped_note, to_wgs84, wgs84_box_in
from citygeo.errors import CityGeoError, CRSError, SourceError
from citygeo.extrude import choose_crs, extrude
from citygeo.io import MARKER, OutputKind, check_output_dir, claim_dir, read_json, sha256, write_json
from citygeo.load import load_city
from citygeo.settings import GridSpec
from citygeo.sources import detect_format, is_footprint_source, read_footprint_file
from citygeo.sources.stream import stream_buildings

TILES_JSON = "tiles.json"
SPILL_DIR = ".spill"
PLAN_JSON = "plan.json"
SPILL_BUFFER_BYTES = 32 << 20
"""Spill records are buffered in memory up to this many bytes, then appended to their tiles' files."""
ROUTE_SLACK_M = 0.01
"""Buildings are routed by their bounds to margin boxes this much larger (a superset of what the AOI keeps)."""
DEFAULT_TILE_M = 500.0


def _is_tiles_output(folder: Path) -> bool:
    """A tiles folder made before output markers: its index, or the plan of an unfinished read pass."""
    return is_tiles_dir(folder) or (folder / SPILL_DIR / PLAN_JSON).is_file()


TILES_KIND = OutputKind("tiles", "a tiles folder", (TILES_JSON, SPILL_DIR, "tile_*_*"), legacy=_is_tiles_output)
"""The output rule's kind of a ``citygeo tiles`` folder (:mod:`citygeo.io`)."""


# -- grid -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TileGrid:
    """``nx`` x ``ny`` square tiles of ``tile`` metres from ``(x0, y0)`` in the model CRS."""

    x0: float
    y0: float
    tile: float
    nx: int
    ny: int

    @staticmethod
    def cover(bbox: tuple[float, float, float, float], tile: float) -> TileGrid:
        minx, miny, maxx, maxy = bbox
        nx = max(1, math.ceil((maxx - minx) / tile - 1e-9))
        ny = max(1, math.ceil((maxy - miny) / tile - 1e-9))
        return TileGrid(float(minx), float(miny), float(tile), nx, ny)

    @staticmethod
    def name(ix: int, iy: int) -> str:
        return f"tile_{ix}_{iy}"

    def origin(self, ix: int, iy: int) -> tuple[float, float]:
        return (self.x0 + ix * self.tile, self.y0 + iy * self.tile)

    def bounds(self, ix: int, iy: int) -> tuple[float, float, float, float]:
        x, y = self.origin(ix, iy)
        return (x, y, x + self.tile, y + self.tile)

    def touching(self, bounds: tuple[float, float, float, float], margin: float) -> list[tuple[int, int]]:
        """Tiles whose box grown by ``margin`` meets the rectangle ``bounds`` (edges included)."""
        minx, miny, maxx, maxy = bounds
        t = self.tile
        out = []
        for ix in range(max(0, math.floor((minx - margin - self.x0) / t) - 1),
                        min(self.nx, math.floor((maxx + margin - self.x0) / t) + 2)):
            bx0, _, bx1, _ = self.bounds(ix, 0)
            if minx > bx1 + margin or maxx < bx0 - margin:
                continue
            for iy in range(max(0, math.floor((miny - margin - self.y0) / t) - 1),
                            min(self.ny, math.floor((maxy + margin - self.y0) / t) + 2)):
                _, by0, _, by1 = self.bounds(0, iy)
                if miny <= by1 + margin and maxy >= by0 - margin:
                    out.append((ix, iy))
        return out

    def as_dict(self) -> dict[str, Any]:
        return {"origin": [self.x0, self.y0], "tile": self.tile, "nx": self.nx, "ny": self.ny,
                "bbox": [self.x0, self.y0, self.x0 + self.nx * self.tile, self.y0 + self.ny * self.tile]}


def parse_bbox(text: str, what: str = "--bbox") -> tuple[float, float, float, float]:
    """``MINX,MINY,MAXX,MAXY`` (four numbers, min below max)."""
    try:
        vals = tuple(float(v) for v in text.split(","))
        if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
            raise ValueError
    except ValueError:
        raise CityGeoError(f"bad {what} {text!r}: use four numbers MINX,MINY,MAXX,MAXY separated by commas"
                           ) from None
    if "wgs84" in what:  # degrees: every rule named, a likely latitude-first order too
        from citygeo.areas import check_wgs84_bbox

        check_wgs84_bbox(vals, what)  # type: ignore[arg-type]
    if vals[0] >= vals[2] or vals[1] >= vals[3]:
        raise CityGeoError(f"bad {what} {text!r}: the minimum must be below the maximum in x and y")
    return vals  # type: ignore[return-value]


def _wgs84_bbox(bbox: tuple[float, float, float, float], crs: CRS) -> tuple[float, float, float, float]:
    w, s, e, n = bbox
    if not (-180 <= w < e <= 180 and -90 <= s < n <= 90):
        hint = ""
        if wgs84_box_in(crs, s, w, n, e) is not None:
            hint = f"; if you meant latitude first, give {s},{w},{n},{e}"
        raise CityGeoError(f"--bbox-wgs84 {w},{s},{e},{n} is not W,S,E,N in degrees (lon,lat,lon,lat){hint}")
    return tuple(float(v) for v in from_wgs84(crs).transform_bounds(w, s, e, n, densify_pts=21))  # type: ignore


def _swapped_bbox_note(bbox_wgs84: tuple[float, ...] | None, crs: CRS, extent: list[float] | None) -> str:
    """:func:`citygeo.crs.swapped_note` where ``--bbox-wgs84`` read latitude first would cover the data."""
    if bbox_wgs84 is None or extent is None:
        return ""
    w, s, e, n = bbox_wgs84
    box = wgs84_box_in(crs, s, w, n, e)
    if box is None or not shapely.box(*box).intersects(shapely.box(*extent)):
        return ""
    return swapped_note("--bbox-wgs84", "W,S,E,N (longitude first)", f"{s},{w},{n},{e}")


# -- spill ------------------------------------------------------------------------------------------------
class _Router:
    """Appends pickled building records to the spill file of every tile whose margin box they reach."""

    def __init__(self, spill: Path, margin: float, bbox: tuple[float, ...] | None,
                 bbox_wgs84: tuple[float, ...] | None, tile: float) -> None:
        self.spill = spill
        self.margin = margin
        self._bbox = bbox
        self._bbox_wgs84 = bbox_wgs84
        self._tile = tile
        self.grid: TileGrid | None = None
        self.crs: CRS | None = None
        self.crs_source: str | None = None
        self.tiles: dict[tuple[int, int], list[int]] = defaultdict(lambda: [0, 0])  # buildings, inside
        self.extent = [math.inf, math.inf, -math.inf, -math.inf]
        self.records = 0
        self._buffers: dict[tuple[int, int], list[bytes]] = defaultdict(list)
        self._buffered = 0

    def use_crs(self, crs: CRS | None, path: str) -> None:
        """Fix the model CRS (from the first source that has one) and lay the grid."""
        if crs is not None:
            if self.crs is None:
                self.crs, self.crs_source = crs, path
            elif not crs.equals(self.crs):
                raise CRSError(f"{path}: its CRS {crs_label(crs)} differs from {crs_label(self.crs)} of "
                               f"{self.crs_source}; tile sources of one CRS together, or pass --crs")
        if self.grid is None:
            if self._bbox is not None:
                self.grid = TileGrid.cover(self._bbox, self._tile)  # type: ignore[arg-type]
            elif self.crs is None:
                raise CRSError(f"{path}: no coordinate reference system to place --bbox-wgs84 in; {CRS_HINT}")
            else:
                self.grid = TileGrid.cover(_wgs84_bbox(self._bbox_wgs84, self.crs), self._tile)  # type: ignore

    def route(self, bounds: tuple[float, float, float, float], record: Any) -> None:
        assert self.grid is not None
        e = self.extent
        e[0], e[1] = min(e[0], bounds[0]), min(e[1], bounds[1])
        e[2], e[3] = max(e[2], bounds[2]), max(e[3], bounds[3])
        targets = self.grid.touching(bounds, self.margin + ROUTE_SLACK_M)
        if not targets:
            return
        inside = set(self.grid.touching(bounds, 0.0))
        data = pickle.dumps(record, protocol=pickle.HIGHEST_PROTOCOL)
        for t in targets:
            counts = self.tiles[t]
            counts[0] += 1
            counts[1] += t in inside
            self._buffers[t].append(data)
            self._buffered += len(data)
        self.records += 1
        if self._buffered > SPILL_BUFFER_BYTES:
            self.flush()

    def route_many(self, bounds: np.ndarray, make_record: Any) -> None:
        """Route the rows of ``bounds`` (n, 4) as one record per tile: ``make_record(row_indices)``."""
        assert self.grid is not None
        per_tile: dict[tuple[int, int], list[int]] = defaultdict(list)
        inside: Counter[tuple[int, int]] = Counter()
        for i, b in enumerate(bounds):
            if not np.isfinite(b).all():
                continue
            bt = (float(b[0]), float(b[1]), float(b[2]), float(b[3]))
            self.extent = [min(self.extent[0], bt[0]), min(self.extent[1], bt[1]),
                           max(self.extent[2], bt[2]), max(self.extent[3], bt[3])]
            for t in self.grid.touching(bt, self.margin + ROUTE_SLACK_M):
                per_tile[t].append(i)
            for t in self.grid.touching(bt, 0.0):
                inside[t] += 1
        for t, rows in per_tile.items():
            data = pickle.dumps(make_record(np.asarray(rows)), protocol=pickle.HIGHEST_PROTOCOL)
            counts = self.tiles[t]
            counts[0] += len(rows)
            counts[1] += inside[t]
            self._buffers[t].append(data)
            self._buffered += len(data)
            self.records += 1
            if self._buffered > SPILL_BUFFER_BYTES:
                self.flush()

    def flush(self) -> None:
        for (ix, iy), chunks in self._buffers.items():
            with open(self.spill / f"{TileGrid.name(ix, iy)}.pkl", "ab") as f:
                f.write(b"".join(chunks))
        self._buffers.clear()
        self._buffered = 0


@dataclass
class _Pending:
    source_id: str | None
    height: float | None
    attributes: dict[str, Any]
    parts: int = 0
    polygons: list[tuple[int, str | None, list[np.ndarray]]] = field(default_factory=list)


class _PolygonSink:
    """A :class:`citygeo.sources.stream.PolygonSink`: collects buildings and routes each one when it ends.

    ``sequential`` loaders (CityGML) finish a building before they start the next, so a building ends at the
    next :meth:`add_building`; others end their buildings with :meth:`end_buildings` (CityJSON: per feature).
    """

    def __init__(self, path: Path, fmt: str, router: _Router, source: int, sequential: bool) -> None:
        self.path = str(path)
        self.format = fmt
        self.version: str | None = None
        self.crs: CRS | None = None
        self.crs_name: str | None = None
        self.counts: Counter[str] = Counter()
        self.skipped: Counter[str] = Counter()
        self.repaired: Counter[str] = Counter()
        self.router = router
        self.source = source
        self.sequential = sequential
        self.buildings = 0
        self._pending: dict[int, _Pending] = {}

    def add_building(self, source_id: str, *, measured_height: float | None = None,
                     attributes: dict[str, Any] | None = None) -> int:
        if self.sequential:
            self.end_buildings()
        idx = self.buildings
        self.buildings += 1
        self._pending[idx] = _Pending(str(source_id), measured_height, dict(attributes or {}))
        return idx

    def add_part(self, building: int) -> None:
        self._entry(building).parts += 1

    def skip(self, reason: str, n: int = 1) -> None:
        self.skipped[reason] += n

    def add_polygon(self, building: int, exterior: np.ndarray, interiors: list[np.ndarray] | tuple = (),
                    surface: SurfaceClass | int = SurfaceClass.OTHER, key: str | None = None) -> bool:
        rings = [np.asarray(exterior, np.float64), *(np.asarray(h, np.float64) for h in interiors)]
        self._entry(building).polygons.append((int(surface), key, rings))
        return True

    def _entry(self, building: int) -> _Pending:
        entry = self._pending.get(building)
        if entry is None:  # more polygons of a building already routed: route them on their own
            entry = self._pending[building] = _Pending(None, None, {})
        return entry

    def end_buildings(self) -> None:
        """Route the buildings read so far to their tiles' spill files."""
        if not self._pending:
            return
        self.router.use_crs(self.crs, self.path)
        for idx, b in self._pending.items():
            xy = [r[:, :2] for _, _, rings in b.polygons for r in rings[:1] if r.ndim == 2 and r.shape[1] >= 2]
            pts = np.concatenate(xy) if xy else np.zeros((0, 2))
            pts = pts[np.isfinite(pts).all(axis=1)]
            if not len(pts):
                self.skip("building_without_geometry")
                continue
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            self.router.route((float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
                              ("polygons", self.source, idx, b.source_id, b.height, b.attributes, b.parts,
                               b.polygons))
        self._pending.clear()


def _spill_sources(paths: list[Path], router: _Router, crs: CRS | None) -> list[dict[str, Any]]:
    """Read every source once into the spill; returns what was read from each (for the plan)."""
    models = [p for p in paths if not is_footprint_source(p)]
    footprints = [p for p in paths if is_footprint_source(p)]
    infos: list[dict[str, Any]] = []
    for si, path in enumerate(models + footprints):
        fmt = detect_format(path)
        entry: dict[str, Any] = {"path": str(path), "name": path.name, "format": fmt, "sha256": sha256(path)}
        if fmt in ("citygml", "cityjson"):
            sink = _PolygonSink(path, fmt, router, si, sequential=fmt == "citygml")
            stream_buildings(path, sink, crs)
            router.use_crs(sink.crs, str(path))
            entry.update(version=sink.version, crs_name=sink.crs_name, buildings=sink.buildings,
                         counts=dict(sink.counts), skipped=dict(sink.skipped))
        elif fmt == "obj":
            city = load_city(path, crs=crs)
            router.use_crs(city.crs, str(path))
            bounds = np.array([b.footprint.bounds for b in city.buildings], float).reshape(-1, 4)

            def piece(rows: np.ndarray, city: City = city, si: int = si) -> tuple[str, int, City]:
                keep = np.zeros(len(city.buildings), bool)
                keep[rows] = True
                return ("city", si, city.select(keep))

            router.route_many(bounds, piece)
            info = city.sources[0]
            entry.update(version=info.version, crs_name=info.crs_name, buildings=len(city.buildings),
                         counts=info.counts, skipped=info.skipped)
        else:
            gdf = read_footprint_file(path)

            target = choose_crs(gdf, crs if crs is not None else router.crs)
            router.use_crs(target, str(path))
            data = gdf.to_crs(router.crs).reset_index(drop=True)
            bounds = data.geometry.bounds.to_numpy()

            def rows_of(rows: np.ndarray, data: Any = data, si: int = si) -> tuple[str, int, Any]:
                return ("footprints", si, data.iloc[rows])

            router.route_many(bounds, rows_of)
            entry.update(version=None, crs_name=crs_label(router.crs), buildings=len(data),
                         counts=dict(gdf.attrs.get("counts") or {}), skipped=dict(gdf.attrs.get("skipped") or {}))
        infos.append(entry)
    router.flush()
    return infos


def _records(path: Path) -> Iterator[Any]:
    with open(path, "rb") as f:
        while True:
            try:
                yield pickle.load(f)
            except EOFError:
                return


# -- one tile ---------------------------------------------------------------------------------------------
def _tile_city(spill: Path, sources: list[dict[str, Any]], crs: CRS) -> City:
    """The tile's city from its spill file, sources in the order they were read."""
    builders: dict[int, tuple[CityBuilder, dict[int, int]]] = {}
    pieces: dict[int, list[Any]] = defaultdict(list)
    for rec in _records(spill):
        kind, si = rec[0], rec[1]
        if kind != "polygons":
            pieces[si].append(rec[2])
            continue
        _, _, bidx, source_id, height, attributes, parts, polygons = rec
        if si not in builders:
            src = sources[si]
            builder = CityBuilder(src["path"], src["format"], src.get("version"))
            builder.crs, builder.crs_name = crs, src.get("crs_name")
            builders[si] = (builder, {})
        builder, index = builders[si]
        b = index.get(bidx)
        if b is None:
            b = index[bidx] = builder.add_building(source_id or f"building_{bidx}", measured_height=height,
                                                   attributes=attributes)
        for _ in range(parts):
            builder.add_part(b)
        for surface, key, rings in polygons:
            builder.add_polygon(b, rings[0], rings[1:], surface, key=key)
    cities: list[City] = []
    for si in sorted(set(builders) | set(pieces)):
        src = sources[si]
        if si in builders:
            city = builders[si][0].build()
        elif src["format"] in ("osm", "footprints"):
            import pandas as pd

            gdf = pd.concat(pieces[si]) if len(pieces[si]) > 1 else pieces[si][0]
            gdf.attrs = {"format": src["format"], "source": src["path"]}
            try:
                city = extrude(gdf, crs=crs, source_path=src["path"])
            except CityGeoError:  # nothing extrudable reaches this tile
                continue
        else:
            city = City.merge(pieces[si])
            city.sources = city.sources[:1]
        for b in city.buildings:
            b.attributes.setdefault("source_file", src["name"])
        cities.append(city)
    if not cities:
        raise CityGeoError(f"{spill}: no buildings could be built for this tile")
    return City.merge(cities)


def build_tile(job: dict[str, Any]) -> dict[str, Any]:
    """Build one tile bundle from its spill (runs in a worker process when ``jobs`` > 1)."""
    t0 = time.perf_counter()
    crs = CRS.from_wkt(job["crs_wkt"])
    city = _tile_city(Path(job["spill"]), job["sources"], crs)
    by_path = {s["path"]: s for s in job["sources"]}
    entries = [{"path": s.path, "sha256": by_path[s.path]["sha256"], "format": s.format, "version": s.version,
                "counts": s.counts, "skipped": s.skipped, "repaired": s.repaired} for s in city.sources
               if s.path in by_path]
    grid = GridSpec(**job["grid"])
    area = job.get("pose_area")
    meta = aoi_from_city(city, job["out"], origin=tuple(job["origin"]), size=(job["tile"], job["tile"]),
                         grid=grid, preset=job["preset"], margin=job["margin"], terrain=job["terrain"],
                         sources=entries, t0=t0, extra={"tile": job["tile_entry"]},
                         pose_area=tuple(area) if area else None)
    return {"name": job["tile_entry"]["name"], "counts": meta["counts"], "seconds": meta["seconds"]}


# -- the stage --------------------------------------------------------------------------------------------
def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _peak_rss_mb() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return round(max(own, children) / 1024, 1)


def make_tiles(
    sources: list[str | Path],
    out: str | Path,
    *,
    bbox: tuple[float, float, float, float] | None = None,
    bbox_wgs84: tuple[float, float, float, float] | None = None,
    tile: float = DEFAULT_TILE_M,
    options: GridOptions | None = None,
    jobs: int = 1,
    overwrite: bool = False,
    progress: bool = True,
    clip: bool = False,
) -> dict[str, Any]:
    """Split a large city model into AOI bundles on a regular grid (the sources streamed once).

    Parameters
    ----------
    sources : list of str or Path
        City model files (any format :func:`citygeo.load_city` reads).
    out : str or Path
        The folder for the tiles (``out/tile_<ix>_<iy>``) and their index ``out/tiles.json``.
    bbox : (float, float, float, float), optional
        The area to tile as (min x, min y, max x, max y) in the model CRS; give it or ``bbox_wgs84``.
    bbox_wgs84 : (float, float, float, float), optional
        The area in WGS84 degrees as (west, south, east, north).
    tile : float
        The tile side in metres.
    options : GridOptions, optional
        The grid preset and its overrides, the CRS, margin and terrain of every tile.
    jobs : int
        Tiles built at once, one process each.
    overwrite : bool
        Replace tiles built with other settings (else they are an error).
    progress : bool
        Show a progress bar (it switches itself off where stderr is not a terminal).
    clip : bool
        Poses outside the area (in tiles that reach past it) are invalid, reason ``outside_area``, so they are
        not rendered.

    Returns
    -------
    dict
        The ``tiles.json`` content: the grid (``origin``, ``tile``, ``nx``, ``ny``), ``tiles`` (one entry per
        built tile with its path and counts), ``counts``, ``bbox_wsen``, ``area``, ``seconds`` and peak memory.

    Raises
    ------
    CityGeoError
        Both or neither area given, a bad area or tile size (with a hint where W,S,E,N look swapped), an area
        with no buildings, or tiles of other settings without ``overwrite``.
    """
    t0 = time.perf_counter()
    if (bbox is None) == (bbox_wgs84 is None):
        raise CityGeoError("give the area either as --bbox MINX,MINY,MAXX,MAXY (model CRS) or as "
                           "--bbox-wgs84 W,S,E,N")
    if not (tile > 0 and math.isfinite(tile)):
        raise CityGeoError(f"bad --tile {tile}: the tile size must be a positive number of metres")
    options = (options or GridOptions()).checked()
    preset, margin, terrain, crs = options.preset, float(options.margin), options.terrain, options.crs
    if jobs < 1:
        raise CityGeoError(f"bad --jobs {jobs}: at least one")
    grid = options.grid()
    paths = [Path(p) for p in sources]
    if not paths:
        raise CityGeoError("no source files given")
    for p in paths:
        if not p.is_file():
            raise SourceError(p, "no such file")
        detect_format(p)
    target = parse_crs(crs) if crs is not None else None
    out = check_output_dir(out, TILES_KIND, paths, replace=False)
    spill = out / SPILL_DIR
    read_params = {
        "sources": [{"path": str(p.resolve()), "size": p.stat().st_size, "mtime_ns": p.stat().st_mtime_ns}
                    for p in paths],
        "bbox": list(bbox) if bbox else None, "bbox_wgs84": list(bbox_wgs84) if bbox_wgs84 else None,
        "tile": float(tile), "margin": float(margin), "crs": crs_label(target),
    }
    read_key = _digest(read_params)
    tile_params = {"read": read_key, "grid": grid.as_dict(), "preset": preset, "terrain": terrain}
    if clip:
        tile_params["clip"] = True
    tile_key = _digest(tile_params)

    index_path = out / TILES_JSON
    if index_path.is_file():
        old = read_json(index_path)
        if old.get("params", {}).get("tiles") == tile_key and all(
                _tile_done(out / t["name"], tile_key) for t in old.get("tiles", [])):
            return old
        if old.get("params", {}).get("tiles") != tile_key and not overwrite:
            raise CityGeoError(f"{out} holds tiles made from other sources or settings; write to a new folder "
                               "or pass --overwrite")
        if overwrite:  # only tile folders of our own index (a tampered name never points elsewhere)
            for t in old.get("tiles", []):
                name = str(t.get("name", "")) if isinstance(t, dict) else ""
                if fnmatch.fnmatchcase(name, "tile_*_*") and "/" not in name and ".." not in name:
                    shutil.rmtree(out / name, ignore_errors=True)
        index_path.unlink()

    plan_path = spill / PLAN_JSON
    plan = read_json(plan_path) if plan_path.is_file() else None
    if plan is None or plan.get("key") != read_key:
        shutil.rmtree(spill, ignore_errors=True)
        created = not out.exists()
        claim_dir(out, TILES_KIND, paths)
        try:
            spill.mkdir(parents=True)
        except OSError as exc:
            raise CityGeoError(f"{out}: cannot write there ({exc.strerror or exc})") from exc
        try:
            plan = _read_pass(paths, spill, read_key, target, bbox, bbox_wgs84, tile, margin)
        except BaseException:  # an unfinished read pass is redone: drop its spill
            shutil.rmtree(spill, ignore_errors=True)
            if created and {p.name for p in out.iterdir()} <= {MARKER}:  # nothing left behind
                (out / MARKER).unlink(missing_ok=True)
                out.rmdir()
            raise
    crs_obj = CRS.from_wkt(plan["crs_wkt"])
    tg = TileGrid(*plan["grid"]["origin"], plan["grid"]["tile"], plan["grid"]["nx"], plan["grid"]["ny"])
    area = plan.get("area") or (list(bbox) if bbox is not None else list(_wgs84_bbox(bbox_wgs84, crs_obj)))

    jobs_todo = []
    for t in plan["tiles"]:
        if _tile_done(out / t["name"], tile_key):
            continue
        entry = {"name": t["name"], "ix": t["ix"], "iy": t["iy"], "grid": tg.as_dict(), "index": f"../{TILES_JSON}",
                 "params": tile_key}
        jobs_todo.append({"spill": str(spill / f"{t['name']}.pkl"), "out": str(out / t["name"]),
                          "sources": plan["sources"], "crs_wkt": plan["crs_wkt"], "origin": t["origin"],
                          "tile": tg.tile, "grid": {k: v for k, v in grid.as_dict().items() if k != "n_yaw"},
                          "preset": preset, "margin": float(margin), "terrain": terrain, "tile_entry": entry,
                          "pose_area": area if clip else None})
    _run_jobs(jobs_todo, jobs, progress)

    tiles = []
    for t in plan["tiles"]:
        meta = read_json(out / t["name"] / AOI_JSON)
        c = meta["counts"]
        tiles.append({**t, "path": t["name"], "buildings": c["buildings"], "buildings_in_aoi": c["buildings_in_aoi"],
                      "triangles": c["triangles"], "train_poses_valid": c["train_poses_valid"],
                      "test_poses_valid": c["test_poses_valid"]})
    lon_lat = None
    if tiles:
        b = tg.as_dict()["bbox"]
        lon_lat = [float(v) for v in to_wgs84(crs_obj).transform_bounds(*b, densify_pts=21)]
    index = {
        "format": "citygeo-tiles",
        "version": 1,
        "crs": crs_label(crs_obj),
        "crs_wkt": plan["crs_wkt"],
        "bbox": list(bbox) if bbox else None,
        "bbox_wgs84": list(bbox_wgs84) if bbox_wgs84 else None,  # W,S,E,N; the older name of bbox_wsen
        "bbox_wsen": list(bbox_wgs84) if bbox_wgs84 else None,
        "origin": [tg.x0, tg.y0],
        "tile": tg.tile,
        "nx": tg.nx,
        "ny": tg.ny,
        "tiles_bbox": tg.as_dict()["bbox"],
        "tiles_bbox_wgs84": lon_lat,  # W,S,E,N; the older name of tiles_bbox_wsen
        "tiles_bbox_wsen": lon_lat,
        "area": area,
        "clip": bool(clip),
        "margin": float(margin),
        "preset": preset,
        "grid": grid.as_dict(),
        "grid_joins": _divides(grid.step, tile),
        "terrain": terrain,
        "sources": [{k: s[k] for k in ("path", "sha256", "format", "version", "buildings", "counts", "skipped")}
                    for s in plan["sources"]],
        "extent": plan["extent"],
        "tiles": tiles,
        "tiles_margin_only": plan["tiles_margin_only"],
        "tiles_empty": tg.nx * tg.ny - len(tiles) - plan["tiles_margin_only"],
        "counts": {k: int(sum(t[k] for t in tiles)) for k in ("buildings_in_aoi", "train_poses_valid",
                                                                "test_poses_valid")},
        "params": {"read": read_key, "tiles": tile_key},
        "seconds": round(time.perf_counter() - t0, 3),
        "read_seconds": plan["seconds"],
        "peak_rss_mb": _peak_rss_mb(),
    }
    write_json(index_path, index)
    shutil.rmtree(spill, ignore_errors=True)
    return index


def _read_pass(paths: list[Path], spill: Path, key: str, crs: CRS | None, bbox: tuple[float, ...] | None,
               bbox_wgs84: tuple[float, ...] | None, tile: float, margin: float) -> dict[str, Any]:
    """Stream the sources into the spill, keep the tiles with buildings inside them, write the plan."""
    t0 = time.perf_counter()
    router = _Router(spill, margin, bbox, bbox_wgs84, tile)
    if crs is not None:
        router.use_crs(crs, "--crs")
    infos = _spill_sources(paths, router, crs)
    if router.crs is None:
        raise CRSError(f"{paths[0]}: the sources declare no coordinate reference system; {CRS_HINT}")
    grid = router.grid
    assert grid is not None
    tiles, margin_only = [], 0
    for (ix, iy), (_, inside) in sorted(router.tiles.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        name = TileGrid.name(ix, iy)
        if inside:
            tiles.append({"name": name, "ix": ix, "iy": iy, "origin": list(grid.origin(ix, iy)),
                          "bounds": list(grid.bounds(ix, iy))})
        else:
            margin_only += 1
            (spill / f"{name}.pkl").unlink(missing_ok=True)
    extent = [float(v) for v in router.extent] if math.isfinite(router.extent[0]) else None
    if not tiles:
        b = grid.as_dict()["bbox"]
        where = (f"the data covers [{extent[0]:.0f}, {extent[1]:.0f}, {extent[2]:.0f}, {extent[3]:.0f}]"
                 if extent else "the sources hold no buildings")
        raise CityGeoError(f"no buildings inside the area [{b[0]:.0f}, {b[1]:.0f}, {b[2]:.0f}, {b[3]:.0f}] "
                           f"({crs_label(router.crs)}); {where}{_swapped_bbox_note(bbox_wgs84, router.crs, extent)}")
    area = list(bbox) if bbox is not None else list(_wgs84_bbox(bbox_wgs84, router.crs))  # type: ignore[arg-type]
    plan = {"key": key, "crs_wkt": router.crs.to_wkt(), "grid": grid.as_dict(), "sources": infos, "area": area,
            "extent": extent, "tiles": tiles, "tiles_margin_only": margin_only,
            "seconds": round(time.perf_counter() - t0, 3)}
    write_json(spill / PLAN_JSON, plan)
    return plan


def _run_jobs(jobs_todo: list[dict[str, Any]], jobs: int, progress: bool) -> None:
    bar = None
    if progress and jobs_todo:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs_todo), desc="tiles", unit="tile", disable=None)
    try:
        if jobs == 1 or len(jobs_todo) <= 1:
            for job in jobs_todo:
                build_tile(job)
                if bar is not None:
                    bar.update()
        else:
            with ProcessPoolExecutor(max_workers=min(jobs, len(jobs_todo))) as pool:
                for _ in pool.map(build_tile, jobs_todo):
                    if bar is not None:
                        bar.update()
    finally:
        if bar is not None:
            bar.close()


def _tile_done(folder: Path, key: str) -> bool:
    path = folder / AOI_JSON
    if not path.is_file():
        return False
    try:
        return json.loads(path.read_text()).get("tile", {}).get("params") == key
    except (OSError, json.JSONDecodeError):
        return False


def _divides(step: float, tile: float) -> bool:
    r = tile / step
    return abs(r - round(r)) < 1e-9


def read_tiles(path: str | Path) -> dict[str, Any]:
    """Open a finished tiles folder's index (``citygeo tiles``, :func:`make_tiles`).

    Parameters
    ----------
    path : str or Path
        The tiles folder, or its ``tiles.json``.

    Returns
    -------
    dict
        The ``tiles.json`` content, with ``root``: the tiles folder.

    Raises
    ------
    CityGeoError
        No ``tiles.json`` there (an unfinished or foreign folder), or an unreadable one.
    """
    p = Path(path)
    index = p / TILES_JSON if p.is_dir() else p
    if not index.is_file():
        raise CityGeoError(f"{p}: no {TILES_JSON} (build the tiles with `citygeo tiles`, or finish the run)")
    meta = read_json(index)
    if meta.get("format") != "citygeo-tiles":
        raise CityGeoError(f"{index}: not a citygeo tiles index")
    meta["root"] = str(index.parent)
    return meta


def is_tiles_dir(path: str | Path) -> bool:
    return (Path(path) / TILES_JSON).is_file()


__all__ = ["TILES_JSON", "TileGrid", "is_tiles_dir", "make_tiles", "parse_bbox", "read_tiles"]
