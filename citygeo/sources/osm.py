"""OpenStreetMap building outlines and ``building:part`` polygons, read with pyosmium.

:func:`read_osm_buildings` reads ``.osm``, ``.osm.bz2``, ``.osm.gz`` and ``.osm.pbf`` files (anything
libosmium reads) and returns one row per building outline and per ``building:part``, from closed ways and
``type=multipolygon`` relations, in EPSG:4326.

Geometry comes from libosmium's area assembler (``FileProcessor.with_areas()``), so multipolygon relations
with holes and several outer rings are assembled the way every OSM tool does it, and
``osmium.geom.WKBFactory`` turns the areas into WKB. What cannot be used is skipped and counted in
``gdf.attrs['skipped']`` (reason -> count):

``incomplete_way``
    a building way with nodes missing from the extract (extracts cut at a bounding box do this).
``incomplete_relation``
    a building relation with member ways missing from the extract, or members with missing nodes.
``unclosed_way``
    a building way that is not a closed ring.
``relation_not_multipolygon``
    a relation tagged ``building`` that is not ``type=multipolygon`` (e.g. a ``type=building`` group).
``degenerate_polygon``
    fewer than 3 distinct points or zero area, also after repair.
``not_a_building``
    ``building=no`` without a ``building:part``.

Rings that the assembler rejects or that come out invalid (self-intersections, touching rings) are
rebuilt from the nodes and repaired with :func:`shapely.make_valid`; they are counted in
``gdf.attrs['repaired']``. ``gdf.attrs['counts']`` holds what was seen: building ``ways`` and
``relations`` (outlines and parts), ``parts`` (``building:part`` ways and relations) and ``rows``.

A row is a ``building:part`` when it has a ``building:part`` tag other than ``no`` (also when it carries a
``building`` tag as well, as some Simple 3D Buildings parts do); otherwise a building outline.
"""

from __future__ import annotations

import contextlib
from collections import Counter
from pathlib import Path
from typing import Any

import geopandas as gpd
import osmium
import shapely
from shapely.geometry import MultiPolygon, Polygon

from citygeo.errors import SourceError

#: Tags kept as columns (``None`` where a row lacks the tag).
TAG_KEYS = (
    "building",
    "building:part",
    "height",
    "building:height",
    "min_height",
    "building:levels",
    "building:min_level",
    "roof:levels",
    "roof:shape",
    "roof:height",
    "name",
)

COLUMNS = ("osm_type", "osm_id", "kind", *TAG_KEYS)

_BUILDING_KEYS = ("building", "building:part")


def is_part(tags: dict[str, str]) -> bool:
    v = tags.get("building:part")
    return v is not None and v != "no"


def is_building(tags: dict[str, str]) -> bool:
    """An outline or a part (``building=no`` alone is neither)."""
    b = tags.get("building")
    return is_part(tags) or (b is not None and b != "no")


class _RelationCollector:
    """First-pass handler: remembers building relations and their member ways (lets everything pass)."""

    def __init__(self) -> None:
        self.relations: dict[int, dict[str, Any]] = {}
        self.member_ways: set[int] = set()

    def relation(self, r: osmium.osm.Relation) -> None:
        tags = dict(r.tags)
        if not is_building(tags):
            return
        ways = [(m.ref, m.role) for m in r.members if m.type == "w"]
        self.relations[r.id] = {"tags": tags, "ways": ways}
        self.member_ways.update(ref for ref, _ in ways)


def _way_coords(w: osmium.osm.Way) -> list[tuple[float, float]] | None:
    """Node coordinates of a way, or None when a node is missing from the extract."""
    out = []
    for n in w.nodes:
        loc = n.location
        if not loc.valid():
            return None
        out.append((loc.lon, loc.lat))
    return out


def polygonal(g: shapely.Geometry) -> Polygon | MultiPolygon | None:
    """The polygonal part of a geometry (``make_valid`` may add lines or points), None if empty."""
    if isinstance(g, Polygon):
        return g if g.area > 0 else None
    polys = [p for p in shapely.get_parts(g) if isinstance(p, Polygon) and p.area > 0]
    polys += [q for p in shapely.get_parts(g) if isinstance(p, MultiPolygon) for q in p.geoms if q.area > 0]
    if not polys:
        # GeometryCollections from make_valid nest their polygons one level down.
        polys = [p for p in shapely.get_parts(shapely.get_parts(g)) if isinstance(p, Polygon) and p.area > 0]
    if not polys:
        return None
    return polys[0] if len(polys) == 1 else MultiPolygon(polys)


def repair(g: shapely.Geometry | None) -> tuple[Polygon | MultiPolygon | None, bool]:
    """(valid polygonal geometry or None, whether it had to be repaired)."""
    if g is None or g.is_empty:
        return None, False
    if g.is_valid:
        p = polygonal(g)
        if isinstance(p, MultiPolygon) and len(p.geoms) == 1:
            p = p.geoms[0]
        return p, False
    fixed = polygonal(shapely.make_valid(g))
    return fixed, fixed is not None


def _ring_polygon(coords: list[tuple[float, float]]) -> shapely.Geometry | None:
    pts = list(dict.fromkeys(coords))  # distinct points, order kept
    if len(pts) < 3:
        return None
    return Polygon(coords)


def _assemble_relation(ways: list[tuple[int, str]], lines: dict[int, list[tuple[float, float]]]
                       ) -> shapely.Geometry | None:
    """Fallback multipolygon assembly where libosmium gave up (self-crossing rings): node the member
    ways (a union of lines splits them where they cross), polygonize, outer minus inner."""

    def area(role_inner: bool) -> shapely.Geometry:
        ls = [shapely.LineString(lines[ref]) for ref, role in ways
              if (role == "inner") == role_inner and len(lines[ref]) > 1]
        if not ls:
            return shapely.Polygon()
        noded = shapely.union_all(ls)
        return shapely.union_all(list(shapely.get_parts(shapely.polygonize(list(shapely.get_parts(noded))))))

    outer = area(False)
    if outer.is_empty:
        return None
    inner = area(True)
    return outer if inner.is_empty else outer.difference(inner)


def read_osm_buildings(path: str | Path) -> gpd.GeoDataFrame:
    """Building outlines and parts of an OSM file, one row each, in EPSG:4326 (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise SourceError(path, "no such file")
    skipped: Counter[str] = Counter()
    repaired: Counter[str] = Counter()
    counts: Counter[str] = Counter()
    collector = _RelationCollector()
    wkb = osmium.geom.WKBFactory()
    ways: dict[int, dict[str, Any]] = {}
    member_lines: dict[int, list[tuple[float, float]] | None] = {}
    areas: dict[tuple[str, int], str] = {}
    entities = osmium.osm.WAY | osmium.osm.RELATION | osmium.osm.AREA
    processor = (osmium.FileProcessor(str(path))
                 .with_areas(osmium.filter.KeyFilter(*_BUILDING_KEYS), collector)
                 .with_filter(osmium.filter.EntityFilter(entities)))
    try:
        for obj in processor:
            if obj.is_area():
                tags = obj.tags
                if "building" in tags or "building:part" in tags:
                    key = ("way" if obj.from_way() else "relation", obj.orig_id())
                    with contextlib.suppress(RuntimeError):  # left to the fallback below
                        areas[key] = wkb.create_multipolygon(obj)
            elif obj.is_way():
                if "building" in obj.tags or "building:part" in obj.tags:
                    tags = dict(obj.tags)
                    ways[obj.id] = {"tags": tags, "coords": _way_coords(obj), "closed": obj.is_closed()}
                if obj.id in collector.member_ways:
                    member_lines[obj.id] = _way_coords(obj)
    except (RuntimeError, ValueError, osmium.InvalidLocationError) as exc:  # bad XML, a bad id, a bad lat/lon
        raise SourceError(path, f"cannot read OSM data: {exc}") from exc

    rows: list[dict[str, Any]] = []
    geoms: list[Polygon | MultiPolygon] = []

    def emit(osm_type: str, osm_id: int, tags: dict[str, str], geom: shapely.Geometry | None,
             was_repaired: bool) -> None:
        g, fixed = repair(geom)
        if g is None:
            skipped["degenerate_polygon"] += 1
            return
        if fixed or was_repaired:
            repaired[f"{osm_type}_geometry_repaired"] += 1
        row: dict[str, Any] = {"osm_type": osm_type, "osm_id": osm_id,
                               "kind": "building:part" if is_part(tags) else "building"}
        row.update({k: tags.get(k) for k in TAG_KEYS})
        rows.append(row)
        geoms.append(g)

    for wid in sorted(ways):
        w = ways[wid]
        tags = w["tags"]
        counts["ways"] += 1
        counts["parts"] += is_part(tags)
        if not is_building(tags):
            skipped["not_a_building"] += 1
        elif w["coords"] is None:
            skipped["incomplete_way"] += 1
        elif not w["closed"]:
            skipped["unclosed_way"] += 1
        elif ("way", wid) in areas:
            emit("way", wid, tags, shapely.from_wkb(areas[("way", wid)]), False)
        else:  # the assembler rejected the ring (self-intersection, too few nodes): rebuild and repair
            emit("way", wid, tags, _ring_polygon(w["coords"]), True)

    for rid in sorted(collector.relations):
        rel = collector.relations[rid]
        tags = rel["tags"]
        counts["relations"] += 1
        counts["parts"] += is_part(tags)
        if tags.get("type") != "multipolygon":
            skipped["relation_not_multipolygon"] += 1
        elif ("relation", rid) in areas:
            emit("relation", rid, tags, shapely.from_wkb(areas[("relation", rid)]), False)
        elif not rel["ways"] or any(member_lines.get(ref) is None for ref, _ in rel["ways"]):
            skipped["incomplete_relation"] += 1
        else:
            lines = {ref: member_lines[ref] for ref, _ in rel["ways"]}
            emit("relation", rid, tags, _assemble_relation(rel["ways"], lines), True)  # type: ignore[arg-type]

    counts["rows"] = len(rows)
    gdf = gpd.GeoDataFrame(rows, columns=list(COLUMNS), geometry=geoms, crs="EPSG:4326")
    gdf["osm_id"] = gdf["osm_id"].astype("int64")
    gdf.attrs["source"] = str(path)
    gdf.attrs["format"] = "osm"
    gdf.attrs["version"] = "0.6"  # the OSM data model libosmium reads (XML and PBF alike)
    gdf.attrs["skipped"] = dict(skipped)
    gdf.attrs["repaired"] = dict(repaired)
    gdf.attrs["counts"] = dict(counts)
    return gdf
