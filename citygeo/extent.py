"""The extent of city model files without building them: the area ``citygeo index`` covers by default.

:func:`sources_extent` reads the sources once, as :mod:`citygeo.tiles` will (CityGML and CityJSON streamed,
building by building; OBJ loaded; OSM and footprint files read as 2D footprints), and keeps only the
bounds of the buildings' outer rings, in the CRS the tiles will use: ``crs`` where given, else the first
source's declared CRS, else (OSM and footprints in degrees) the local metric CRS that extrusion picks.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from pyproj import CRS

from citygeo.city import SurfaceClass
from citygeo.crs import CRS_HINT
from citygeo.errors import CityGeoError, CRSError
from citygeo.extrude import choose_crs
from citygeo.load import load_city
from citygeo.sources import detect_format, is_footprint_source, read_footprint_file
from citygeo.sources.stream import SourceRecord, stream_buildings


class _BoundsSink(SourceRecord):
    """A :class:`citygeo.sources.stream.PolygonSink` that keeps the xy bounds of what it is given."""

    def __init__(self) -> None:
        super().__init__()
        self.bounds = [math.inf, math.inf, -math.inf, -math.inf]
        self.buildings = 0

    def add_building(self, source_id: str, *, measured_height: float | None = None,
                     attributes: dict[str, Any] | None = None) -> int:
        self.buildings += 1
        return self.buildings - 1

    def add_part(self, building: int) -> None:
        pass

    def add_polygon(self, building: int, exterior: np.ndarray, interiors: list[np.ndarray] | tuple = (),
                    surface: SurfaceClass | int = SurfaceClass.OTHER, key: str | None = None) -> bool:
        ring = np.asarray(exterior, np.float64)
        if ring.ndim == 2 and ring.shape[1] >= 2 and len(ring):
            xy = ring[:, :2][np.isfinite(ring[:, :2]).all(axis=1)]
            if len(xy):
                lo, hi = xy.min(axis=0), xy.max(axis=0)
                b = self.bounds
                b[0], b[1] = min(b[0], lo[0]), min(b[1], lo[1])
                b[2], b[3] = max(b[2], hi[0]), max(b[3], hi[1])
        return True

    def end_buildings(self) -> None:
        pass


def sources_extent(paths: list[Path], crs: CRS | None = None) -> tuple[tuple[float, float, float, float], CRS]:
    """The bounds (MINX, MINY, MAXX, MAXY) of the buildings of ``paths`` and the CRS they are in."""
    bounds = [math.inf, math.inf, -math.inf, -math.inf]
    target = crs
    ordered = [p for p in paths if not is_footprint_source(p)] + [p for p in paths if is_footprint_source(p)]
    for path in ordered:
        fmt = detect_format(path)
        if fmt in ("citygml", "cityjson"):
            sink = _BoundsSink()
            stream_buildings(path, sink, crs)
            b, src_crs = sink.bounds, sink.crs
        elif fmt == "obj":
            city = load_city(path, crs=crs)
            b, src_crs = list(city.extent()), city.crs
        else:
            gdf = read_footprint_file(path)
            src_crs = choose_crs(gdf, target)
            b = list(gdf.to_crs(src_crs).total_bounds)
        if target is None:
            target = src_crs
        elif src_crs is not None and not src_crs.equals(target):
            raise CRSError(f"{path}: its CRS differs from the first source's; index sources of one CRS together, "
                           "or pass --crs")
        bounds = [min(bounds[0], b[0]), min(bounds[1], b[1]), max(bounds[2], b[2]), max(bounds[3], b[3])]
    if target is None:
        raise CRSError(f"{paths[0]}: the sources declare no coordinate reference system; {CRS_HINT}")
    if not all(math.isfinite(v) for v in bounds) or bounds[0] >= bounds[2] or bounds[1] >= bounds[3]:
        raise CityGeoError(f"{', '.join(str(p) for p in paths)}: no building geometry to index")
    return (bounds[0], bounds[1], bounds[2], bounds[3]), target
