"""The spill of ``citygeo tiles``: every source streamed once into per-tile spill files
(``DIR/.spill/tile_<ix>_<iy>.pkl``, pickled building records through a bounded buffer), and a tile's city built
back from its spill alone (:mod:`citygeo.tiles` has the whole story)."""

from __future__ import annotations

import math
import pickle
from collections import Counter, defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pyproj import CRS

from citygeo.city import City, CityBuilder, SurfaceClass
from citygeo.crs import CRS_HINT, crs_label
from citygeo.errors import CityGeoError, CRSError
from citygeo.extrude import choose_crs, extrude
from citygeo.io import sha256
from citygeo.load import load_city
from citygeo.sources import detect_format, is_footprint_source, read_footprint_file
from citygeo.sources.stream import SourceRecord, stream_buildings
from citygeo.tile_plan import TileGrid, bbox_from_degrees

SPILL_BUFFER_BYTES = 32 << 20
"""Spill records are buffered in memory up to this many bytes, then appended to their tiles' files."""
ROUTE_SLACK_M = 0.01
"""Buildings are routed by their bounds to margin boxes this much larger (a superset of what the AOI keeps)."""


class SpillRouter:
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
                self.grid = TileGrid.cover(bbox_from_degrees(self._bbox_wgs84, self.crs), self._tile)  # type: ignore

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


class _PolygonSink(SourceRecord):
    """A :class:`citygeo.sources.stream.PolygonSink`: collects buildings and routes each one when it ends.

    ``sequential`` loaders (CityGML) finish a building before they start the next, so a building ends at the
    next :meth:`add_building`; others end their buildings with :meth:`end_buildings` (CityJSON: per feature).
    """

    def __init__(self, path: Path, fmt: str, router: SpillRouter, source: int, sequential: bool) -> None:
        super().__init__()
        self.path = str(path)
        self.format = fmt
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


def spill_sources(paths: list[Path], router: SpillRouter, crs: CRS | None) -> list[dict[str, Any]]:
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


def spill_records(path: Path) -> Iterator[Any]:
    with open(path, "rb") as f:
        while True:
            try:
                yield pickle.load(f)
            except EOFError:
                return


def tile_city(spill: Path, sources: list[dict[str, Any]], crs: CRS) -> City:
    """The tile's city from its spill file, sources in the order they were read."""
    builders: dict[int, tuple[CityBuilder, dict[int, int]]] = {}
    pieces: dict[int, list[Any]] = defaultdict(list)
    for rec in spill_records(spill):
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


__all__ = ["SpillRouter", "spill_records", "spill_sources", "tile_city"]
