"""The one city model every loader produces: buildings, facets and a triangle mesh with a facet per triangle.

Loaders do not build meshes themselves. They stream their source and hand each building's polygons to a
:class:`CityBuilder`, which validates and repairs them, triangulates them, merges coplanar edge-sharing
polygons into facets and derives footprints and heights. That way every format gets the same facet rule
(see :mod:`citygeo.facets`) and the same skip-and-count policy.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from pyproj import CRS
from shapely.geometry import MultiPolygon, Polygon

from citygeo import facets as _facets
from citygeo.crs import crs_label


class SurfaceClass(IntEnum):
    """Semantic class of a facet, as far as the source tells it."""

    OTHER = 0
    WALL = 1
    ROOF = 2
    GROUND = 3


SURFACE_NAMES = {c: c.name.lower() for c in SurfaceClass}
MAX_COORDINATE = 1e8
"""Largest coordinate magnitude taken (metres, or degrees before projection): 100,000 km, far beyond any
real CRS's range. A polygon with a larger (or infinite) coordinate is skipped (``absurd_coordinate``): it
would give infinite extents and overflow the float32 mesh. A NaN coordinate makes the polygon degenerate."""


def surface_class_from_name(name: str | None) -> SurfaceClass:
    """Map CityGML / CityJSON / material names (``WallSurface``, ``RoofSurface``, ``BuildingWall`` ...);
    anything that is not a string (a number in a damaged file) is ``OTHER``."""
    if not name or not isinstance(name, str):
        return SurfaceClass.OTHER
    n = name.lower()
    if "outerfloor" in n:  # an upward-facing outdoor floor (balcony, terrace): seen like a roof
        return SurfaceClass.ROOF
    if "closure" in n or "outerceiling" in n:  # virtual closures and overhang undersides
        return SurfaceClass.OTHER
    if "wall" in n or "facade" in n:
        return SurfaceClass.WALL
    if "roof" in n:
        return SurfaceClass.ROOF
    if "ground" in n or "floor" in n:
        return SurfaceClass.GROUND
    return SurfaceClass.OTHER


@dataclass
class Building:
    """One building (its BuildingParts merged in), in the model CRS."""

    id: int
    source_id: str
    footprint: Polygon | MultiPolygon
    height: float
    ground_z: float
    parts: int = 0
    attributes: dict[str, Any] = field(default_factory=dict)


@dataclass
class SourceInfo:
    """What a loader read: format, version, counts and what it skipped (reason -> count)."""

    path: str
    format: str
    version: str | None
    counts: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    repaired: dict[str, int] = field(default_factory=dict)
    crs_name: str | None = None


@dataclass
class City:
    """Buildings, facets and a welded triangle mesh with per-triangle facet ids, in one CRS.

    ``vertices`` (N, 3) float64 in the model CRS; ``triangles`` (M, 3) int64 into ``vertices``;
    ``tri_facet`` (M,) facet id; ``facet_building`` (F,) building index; ``facet_class`` (F,)
    :class:`SurfaceClass` values; ``facet_polygons`` (F,) number of source polygons merged in each facet.
    """

    crs: CRS | None
    buildings: list[Building]
    vertices: np.ndarray
    triangles: np.ndarray
    tri_facet: np.ndarray
    facet_building: np.ndarray
    facet_class: np.ndarray
    facet_polygons: np.ndarray
    sources: list[SourceInfo] = field(default_factory=list)

    @property
    def n_facets(self) -> int:
        return len(self.facet_building)

    @property
    def tri_building(self) -> np.ndarray:
        return self.facet_building[self.tri_facet]

    def extent(self) -> tuple[float, float, float, float]:
        """(minx, miny, maxx, maxy) of the footprints in the model CRS."""
        if not self.buildings:
            return (np.nan,) * 4  # type: ignore[return-value]
        return tuple(shapely.total_bounds([b.footprint for b in self.buildings]).tolist())  # type: ignore[return-value]

    def select(self, keep: np.ndarray) -> City:
        """A city with only the buildings where ``keep`` (bool per building) is true, renumbered."""
        keep = np.asarray(keep, bool)
        new_id = np.full(len(self.buildings), -1, np.int64)
        new_id[keep] = np.arange(int(keep.sum()))
        fkeep = keep[self.facet_building] if self.n_facets else np.zeros(0, bool)
        new_fid = np.full(self.n_facets, -1, np.int64)
        new_fid[fkeep] = np.arange(int(fkeep.sum()))
        tkeep = fkeep[self.tri_facet] if len(self.tri_facet) else np.zeros(0, bool)
        tris = self.triangles[tkeep]
        used, inverse = np.unique(tris.ravel(), return_inverse=True)
        buildings = []
        for b in (b for b, k in zip(self.buildings, keep, strict=True) if k):
            buildings.append(Building(int(new_id[b.id]), b.source_id, b.footprint, b.height, b.ground_z,
                                      b.parts, b.attributes))
        return City(
            crs=self.crs,
            buildings=buildings,
            vertices=self.vertices[used],
            triangles=inverse.reshape(-1, 3).astype(np.int64),
            tri_facet=new_fid[self.tri_facet[tkeep]].astype(np.int32),
            facet_building=new_id[self.facet_building[fkeep]].astype(np.int32),
            facet_class=self.facet_class[fkeep],
            facet_polygons=self.facet_polygons[fkeep],
            sources=self.sources,
        )

    @staticmethod
    def merge(cities: list[City]) -> City:
        """One city from several loaded in the same CRS (e.g. neighbouring tiles)."""
        if len(cities) == 1:
            return cities[0]
        buildings: list[Building] = []
        parts: dict[str, list[np.ndarray]] = {k: [] for k in ("v", "t", "tf", "fb", "fc", "fp")}
        nv = nf = 0
        for c in cities:
            nb = len(buildings)
            for b in c.buildings:
                buildings.append(Building(b.id + nb, b.source_id, b.footprint, b.height, b.ground_z, b.parts,
                                          b.attributes))
            parts["v"].append(c.vertices)
            parts["t"].append(c.triangles + nv)
            parts["tf"].append(c.tri_facet + nf)
            parts["fb"].append(c.facet_building + nb)
            parts["fc"].append(c.facet_class)
            parts["fp"].append(c.facet_polygons)
            nv += len(c.vertices)
            nf += c.n_facets
        return City(
            crs=cities[0].crs,
            buildings=buildings,
            vertices=np.concatenate(parts["v"]),
            triangles=np.concatenate(parts["t"]),
            tri_facet=np.concatenate(parts["tf"]).astype(np.int32),
            facet_building=np.concatenate(parts["fb"]).astype(np.int32),
            facet_class=np.concatenate(parts["fc"]),
            facet_polygons=np.concatenate(parts["fp"]),
            sources=[s for c in cities for s in c.sources],
        )

    def summary(self) -> dict[str, Any]:
        return {
            "crs": crs_label(self.crs),
            "buildings": len(self.buildings),
            "facets": self.n_facets,
            "triangles": len(self.triangles),
        }


def skipped_note(skipped: dict[str, int] | Counter[str]) -> str:
    """`` (skipped: reason n, ...)`` for error messages; empty when nothing was skipped."""
    items = [f"{k} {v}" for k, v in sorted(skipped.items()) if v]
    return f" (skipped: {', '.join(items)})" if items else ""


class CityBuilder:
    """Collects a loader's buildings and polygons and turns them into a :class:`City`.

    Loaders call :meth:`add_building`, :meth:`add_part`, :meth:`add_polygon` and :meth:`skip`, set
    :attr:`crs` and :attr:`version`, then :meth:`build`. Polygons are validated here: closing points and
    repeated points are dropped, fewer than 3 distinct points or zero area is skipped
    (``degenerate_polygon``), polygons further than ``planarity_tol`` from their plane are skipped
    (``non_planar_polygon``), self-intersecting rings are repaired with ``make_valid`` in their plane
    (counted in ``repaired``). A polygon ``key`` (a gml:id) is added only once, so ``xlink:href``
    references are not double-counted.
    """

    def __init__(self, path: str | Path, fmt: str, version: str | None = None,
                 planarity_tol: float = 0.1) -> None:
        self.path = str(path)
        self.format = fmt
        self.version = version
        self.crs: CRS | None = None
        self.crs_name: str | None = None
        self.planarity_tol = planarity_tol
        self.skipped: Counter[str] = Counter()
        self.repaired: Counter[str] = Counter()
        self.counts: Counter[str] = Counter()
        self._source_ids: list[str] = []
        self._attrs: list[dict[str, Any]] = []
        self._heights: list[float | None] = []
        self._parts: list[int] = []
        self._seen_keys: set[str] = set()
        self._rings: list[list[np.ndarray]] = []  # per polygon: exterior, *interiors (3D, open)
        self._poly_building: list[int] = []
        self._poly_class: list[int] = []

    # -- loader API ---------------------------------------------------------------------------------
    def add_building(self, source_id: str, *, measured_height: float | None = None,
                     attributes: dict[str, Any] | None = None) -> int:
        self._source_ids.append(str(source_id))
        self._attrs.append(dict(attributes or {}))
        self._heights.append(measured_height)
        self._parts.append(0)
        return len(self._source_ids) - 1

    def add_part(self, building: int) -> None:
        """Count a BuildingPart whose polygons are added to ``building``."""
        self._parts[building] += 1

    def skip(self, reason: str, n: int = 1) -> None:
        self.skipped[reason] += n

    def add_polygon(self, building: int, exterior: np.ndarray, interiors: list[np.ndarray] | tuple = (),
                    surface: SurfaceClass | int = SurfaceClass.OTHER, key: str | None = None) -> bool:
        """Add one planar polygon (3D rings); returns whether it was kept."""
        if key is not None:
            if key in self._seen_keys:
                return False
            self._seen_keys.add(key)
        self.counts["polygons"] += 1
        if not all(_plausible(r) for r in (exterior, *interiors)):
            self.skip("absurd_coordinate")
            return False
        rings = []
        ext = _clean_ring(exterior)
        if ext is None:
            self.skip("degenerate_polygon")
            return False
        rings.append(ext)
        for hole in interiors:
            h = _clean_ring(hole)
            if h is None:
                self.repaired["degenerate_interior_ring_dropped"] += 1
                continue
            rings.append(h)
        self._rings.append(rings)
        self._poly_building.append(building)
        self._poly_class.append(int(surface))
        return True

    # -- build --------------------------------------------------------------------------------------
    def build(self) -> City:
        tri_result = _facets.triangulate_polygons(self._rings, self.planarity_tol)
        for reason, n in tri_result.skipped.items():
            self.skip(reason, n)
        for reason, n in tri_result.repaired.items():
            self.repaired[reason] += n
        poly_building = np.asarray(self._poly_building, np.int64)[tri_result.kept]
        poly_class = np.asarray(self._poly_class, np.int64)[tri_result.kept]
        merged = _facets.merge_facets(tri_result, poly_building, poly_class)

        nb = len(self._source_ids)
        buildings: list[Building] = []
        footprints = _facets.footprints(tri_result, poly_building, poly_class, nb)
        zmin = np.full(nb, np.inf)
        zmax = np.full(nb, -np.inf)
        tri_b = poly_building[tri_result.tri_polygon] if len(tri_result.tri_polygon) else np.zeros(0, int)
        if len(tri_b):
            tz = tri_result.vertices[tri_result.triangles][:, :, 2]
            np.minimum.at(zmin, tri_b, tz.min(axis=1))
            np.maximum.at(zmax, tri_b, tz.max(axis=1))
        keep = np.zeros(nb, bool)
        for i in range(nb):
            fp = footprints[i]
            if fp is None or fp.is_empty or not np.isfinite(zmin[i]):
                self.skip("building_without_geometry")
                continue
            h = self._heights[i]
            height = float(h) if h is not None and np.isfinite(h) and h > 0 else float(zmax[i] - zmin[i])
            keep[i] = True
            buildings.append(Building(i, self._source_ids[i], fp, height, float(zmin[i]), self._parts[i],
                                      self._attrs[i]))
        self.counts["buildings"] = int(keep.sum())
        self.counts["building_parts"] = int(sum(self._parts))
        self.counts["facets"] = merged.n_facets
        self.counts["triangles"] = len(tri_result.triangles)
        self.counts["coplanar_pairs_merged"] = int(merged.merged_pairs)
        info = SourceInfo(self.path, self.format, self.version, dict(self.counts), dict(self.skipped),
                          dict(self.repaired), self.crs_name)
        city = City(
            crs=self.crs,
            buildings=buildings,
            vertices=tri_result.vertices,
            triangles=tri_result.triangles,
            tri_facet=merged.poly_facet[tri_result.tri_polygon].astype(np.int32),
            facet_building=merged.facet_building.astype(np.int32),
            facet_class=merged.facet_class.astype(np.uint8),
            facet_polygons=merged.facet_polygons.astype(np.int32),
            sources=[info],
        )
        # Renumber buildings densely (buildings without geometry dropped).
        if not keep.all():
            city = _renumber(city, keep)
        return city


def _renumber(city: City, keep: np.ndarray) -> City:
    """Drop building slots that got no geometry (their facets are empty by construction)."""
    new_id = np.cumsum(keep) - 1
    city.facet_building = new_id[city.facet_building].astype(np.int32)
    for b in city.buildings:
        b.id = int(new_id[b.id])
    return city


def _plausible(ring: np.ndarray) -> bool:
    """No coordinate beyond :data:`MAX_COORDINATE` (infinities included). NaN, which loaders use for an
    unreadable vertex, and rings that are not numeric pass: the ring checks after this one count them."""
    try:
        r = np.asarray(ring, dtype=np.float64)
    except (TypeError, ValueError):
        return True
    with np.errstate(invalid="ignore"):
        return not bool(np.any(np.abs(r) > MAX_COORDINATE))  # NaN (a loader's "unreadable") is not absurd


def _clean_ring(ring: np.ndarray) -> np.ndarray | None:
    """Drop the closing point and consecutive duplicates; None if fewer than 3 distinct points."""
    r = np.asarray(ring, dtype=np.float64)
    if r.ndim != 2 or r.shape[0] < 3 or r.shape[1] < 3 or not np.isfinite(r).all():
        return None
    r = r[:, :3]
    d = np.linalg.norm(np.diff(r, axis=0, append=r[:1]), axis=1)
    r = r[d > 1e-6]
    if len(r) < 3:
        return None
    return r
