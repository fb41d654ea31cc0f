"""LoD1 city from building footprints: OSM outlines and parts (or any footprint file) extruded to blocks.

Height rules
------------
Every footprint row (outline or ``building:part``) gets a base (``min_height``) and a top (``height``),
in metres above the ground (the ground is z = 0: OSM has no terrain). The first rule that applies wins;
the rule's name is kept as ``source`` and counted in the summary.

Top (``height``):

``height``
    the ``height`` tag (Simple 3D Buildings: ground to the top of the roof).
``building:height``
    the older ``building:height`` tag, where ``height`` is missing.
``levels``
    ``building:levels`` x ``level_height``, plus the roof: ``roof:height`` if tagged, else
    ``roof:levels`` x ``roof_level_height``. ``building:levels`` counts every level above ground,
    including those a part skips with ``building:min_level`` (Simple 3D Buildings).
``roof_only``
    no ``height`` and no levels, but ``min_height`` and ``roof:height`` are tagged: a part that is only a
    roof (domes, spires on a base): top = ``min_height`` + ``roof:height``.
``inherited``
    a ``building:part`` with none of the above takes its outline's top when the outline has one from a
    tag (OSM2World does the same: parts inherit the tags they lack from their building).
``type_default``
    nothing tagged: :data:`DEFAULT_LEVELS` levels for the building type (``building:part`` value, else
    the ``building`` value, else the outline's ``building`` value) x ``level_height``, plus a tagged roof.
``fallback_default``
    nothing tagged and a type not in :data:`DEFAULT_LEVELS`: ``fallback_levels`` x ``level_height``.

A defaulted top is at least one level above the base.

Base (``min_height``), reported as ``min_source``:

``min_height``
    the ``min_height`` tag.
``min_level``
    ``building:min_level`` x ``level_height``.
``ground``
    0.

Lengths are parsed as OSM writes them: ``12``, ``12.5``, ``12 m``, ``12,5`` (decimal comma), feet
``40'``, ``40 ft``, ``12'6"``. Values that cannot be parsed (or are negative) are ignored, the next
rule is used and the key is counted in ``unparsable:<key>``. A row whose top is not above its base
(e.g. ``min_height=10`` with ``height=8``) is skipped (``height_not_above_min_height``).

Defaults and where they come from
---------------------------------
* ``level_height = 3.0`` m: OSM Buildings (osmbuildings.org) counts 3 m per level; OSM2World uses 2.5 m
  and OpenMapTiles' ``render_height`` 3.66 m, so 3 m is the middle of common OSM-3D practice.
* ``roof_level_height``: the same as ``level_height`` unless set.
* ``fallback_levels = 3``: OSM2World's default for a building type it does not know.
* :data:`DEFAULT_LEVELS` by ``building`` type: one level for the small single-storey types
  (garage, garages, carport, shed, hut, cabin, greenhouse, roof: OSM2World's one-level types; kiosk,
  toilets, service, guardhouse, pavilion, bungalow, static_caravan, container, bunker, shelter: small
  single-storey structures as the OSM wiki's Key:building describes them); two for single-family
  houses (house, detached, semidetached_house, terrace, farm); ``apartments`` 5 (the median of tagged
  ``building:levels`` of apartment buildings is 6 in the Berlin-Mitte extract (84 tagged) and 5 in the
  Helsinki extract (24 tagged)).
  Everything else falls back to 3 levels.

Simple 3D Buildings
-------------------
``building:part`` polygons replace the outline they lie in: a part belongs to the outline it overlaps
most, if at least ``part_min_overlap`` (50 %) of the part's area lies in it (found with an STRtree).
The outline itself is then only extruded where its parts leave a substantial remainder: outline minus
the union of its parts, opened by ``sliver_width`` (0.5 m, which removes the slivers that digitising
differences leave along shared walls), keeping the pieces of at least ``remainder_min_area`` (10 m²)
and, all together, at least ``remainder_min_fraction`` (10 %) of the outline's area. Parts that lie in
no outline become buildings of their own.

Under parts that start above the outline's base (``building:min_level`` / ``min_height`` parts) and
that no other part fills, the outline stands in from its base up to the part (``fill_under_parts``,
on by default; counted in ``outlines_filled_under_parts``). Strict Simple 3D Buildings would leave
that space empty, but OSM mappers often map only the upper floors as parts and mean the outline as the
lower ones (in the Helsinki extract e.g. way 17430812: outline 4 levels, its only part levels 4-6 on
the same footprint; without the fill it floats 12 m above the ground). The price is that real
passages and overhangs under parts are filled, which a LoD1 block model does anyway.

All solids of one building (parts, remainder, fill) are united into one closed mesh without inner
walls: their footprints are noded on the millimetre grid and polygonized into cells, each cell gets the
union of the height intervals over it, and manifold3d unites the cells' prisms (which share their walls
exactly, so nearly coincident walls of overlapping parts leave no slivers). Where two solids touch only
along an edge the mesh is closed but not 2-manifold there (an edge of four triangles).

Geometry
--------
Footprints are projected to a metric CRS: ``crs=`` if given (any projected CRS in metres), else the
input's own CRS when it is projected, else the local UTM zone of the centre of the data's bounds (WGS84
input). Invalid rings are repaired with :func:`shapely.make_valid` (counted); footprints are then put
on the millimetre grid (:func:`shapely.set_precision`, which keeps them valid) and those under
``MIN_FOOTPRINT_AREA`` are skipped (``degenerate_polygon``). Each prism is ``manifold3d.CrossSection``
(oriented rings) -> ``extrude`` -> translated to its base. The triangles of the building's manifold are
welded and snapped to the millimetre grid (the builder's weld and CityJSON's resolution, so a written
city reads back with the same facets), classed by their normal (vertical: WALL, up: ROOF, down:
GROUND), and the edge-connected coplanar triangles of one class (the builder's facet rule) are handed
to the :class:`~citygeo.city.CityBuilder` as one polygon each, split into flat pieces where the angle
rule chains a gently curved wall; the builder merges them into facets (one per wall plane, one per
flat roof). Handing it triangles one by one gives the same facets, four times slower.
"""

from __future__ import annotations

import math
import re
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import geopandas as gpd
import manifold3d
import numpy as np
import pandas as pd
import shapely
from pyproj import CRS
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from shapely.geometry import MultiPolygon, Polygon

from citygeo.city import City, CityBuilder, SurfaceClass, skipped_note
from citygeo.cityjson_write import cross_rows, facet_surfaces, planar_pieces, write_cityjson, write_glb
from citygeo.crs import CRS_HINT, check_metric, crs_label, parse_crs, utm_crs
from citygeo.errors import CityGeoError, CRSError, SourceError
from citygeo.facets import ANGLE_TOL_DEG, MIN_AREA, WELD
from citygeo.sources.osm import TAG_KEYS, polygonal, repair

#: Levels by ``building`` / ``building:part`` type when nothing is tagged (see the module docstring).
DEFAULT_LEVELS: dict[str, float] = {
    # single storey (OSM2World one-level types, then OSM wiki Key:building small structures)
    "garage": 1, "garages": 1, "carport": 1, "shed": 1, "hut": 1, "cabin": 1, "greenhouse": 1, "roof": 1,
    "kiosk": 1, "toilets": 1, "service": 1, "guardhouse": 1, "pavilion": 1, "bungalow": 1,
    "static_caravan": 1, "container": 1, "bunker": 1, "shelter": 1,
    # single-family houses
    "house": 2, "detached": 2, "semidetached_house": 2, "terrace": 2, "farm": 2,
    # apartment blocks (median of the tagged ones in the shipped Berlin-Mitte and Helsinki extracts)
    "apartments": 5,
}

MIN_FOOTPRINT_AREA = 0.01  # m²: smaller footprints (after make_valid) are degenerate
PLANAR_TOL = 1e-3  # m: a merged polygon handed to the builder must be this flat
WALL_NZ = 1e-3  # |normal z| below this: a wall (extruded walls are exactly vertical)

OSM_SUFFIXES = (".osm", ".pbf", ".o5m", ".opl", ".osc")
MODEL_SUFFIXES = (".gml", ".xml", ".citygml", ".obj", ".city.json", ".cityjson", ".jsonl")  # not extruded


@dataclass
class HeightRules:
    """Height rules and Simple 3D Buildings thresholds (module docstring: meaning and sources)."""

    level_height: float = 3.0
    roof_level_height: float | None = None  # None: level_height
    default_levels: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_LEVELS))
    fallback_levels: float = 3.0
    inherit_from_outline: bool = True
    fill_under_parts: bool = True
    part_min_overlap: float = 0.5
    remainder_min_fraction: float = 0.1
    remainder_min_area: float = 10.0
    sliver_width: float = 0.5

    def __post_init__(self) -> None:
        checks = {"level_height": (self.level_height > 0, "> 0 m"),
                  "fallback_levels": (self.fallback_levels > 0, "> 0"),
                  "roof_level_height": (self.roof_level >= 0, ">= 0 m"),
                  "remainder_min_area": (self.remainder_min_area >= 0, ">= 0 m²"),
                  "sliver_width": (self.sliver_width >= 0, ">= 0 m"),
                  "part_min_overlap": (0 <= self.part_min_overlap <= 1, "within 0..1"),
                  "remainder_min_fraction": (0 <= self.remainder_min_fraction <= 1, "within 0..1")}
        for name, (ok, rule) in checks.items():
            value = getattr(self, name)
            if not ok or not math.isfinite(value if value is not None else 0.0):
                raise CityGeoError(f"bad {name.replace('_', ' ')} {value!r}: must be {rule}")

    @property
    def roof_level(self) -> float:
        return self.level_height if self.roof_level_height is None else self.roof_level_height


# -- parsing -------------------------------------------------------------------------------------------
_METRIC = re.compile(r"^([+-]?\d+(?:[.,]\d+)?|[+-]?[.,]\d+)\s*(m|meters?|metres?)?$", re.IGNORECASE)
_FEET = re.compile(
    r"^(\d+(?:\.\d+)?)\s*(?:'|ft|feet|foot)\s*(?:(\d+(?:\.\d+)?)\s*(?:\"|''|in|inch|inches))?$", re.IGNORECASE)
_INCHES = re.compile(r"^(\d+(?:\.\d+)?)\s*(?:\"|in|inch|inches)$", re.IGNORECASE)


def _missing(value: Any) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value)) or (
        isinstance(value, str) and not value.strip())


def parse_length(value: Any) -> float | None:
    """Metres from an OSM length (``12``, ``12.5 m``, ``12,5``, ``40'``, ``12'6"``); None if missing.

    Raises ``ValueError`` for values that are present but not a non-negative length.
    """
    if _missing(value):
        return None
    if isinstance(value, int | float | np.integer | np.floating):
        out = float(value)
    else:
        text = str(value).strip()
        if m := _METRIC.match(text):
            out = float(m.group(1).replace(",", "."))
        elif m := _FEET.match(text):
            out = float(m.group(1)) * 0.3048 + (float(m.group(2)) * 0.0254 if m.group(2) else 0.0)
        elif m := _INCHES.match(text):
            out = float(m.group(1)) * 0.0254
        else:
            raise ValueError(f"not a length: {value!r}")
    if not math.isfinite(out) or out < 0:
        raise ValueError(f"not a length: {value!r}")
    return out


def parse_levels(value: Any) -> float | None:
    """A level count (``5``, ``2.5``); None if missing; ``ValueError`` if not a non-negative number."""
    if _missing(value):
        return None
    try:
        out = float(str(value).strip().replace(",", ".")) if isinstance(value, str) else float(value)
    except ValueError:
        raise ValueError(f"not a level count: {value!r}") from None
    if not math.isfinite(out) or out < 0:
        raise ValueError(f"not a level count: {value!r}")
    return out


@dataclass
class _RowHeight:
    min_height: float
    height: float
    source: str
    min_source: str
    unparsable: tuple[str, ...]
    type: str | None


def _building_type(tags: dict[str, Any], outline_type: str | None = None) -> str | None:
    part = tags.get("building:part")
    if isinstance(part, str) and part not in ("yes", "no"):
        return part
    b = tags.get("building")
    if isinstance(b, str) and b not in ("yes", "no"):
        return b
    return outline_type or (b if isinstance(b, str) else None)


def _row_height(tags: dict[str, Any], rules: HeightRules, outline_type: str | None = None) -> _RowHeight:
    bad: list[str] = []

    def get(key: str, parser: Any) -> float | None:
        try:
            return parser(tags.get(key))
        except ValueError:
            bad.append(key)
            return None

    lh = rules.level_height
    top = get("height", parse_length)
    source = "height"
    if top is None:
        top = get("building:height", parse_length)
        source = "building:height"
    tagged_min = get("min_height", parse_length)
    min_level = get("building:min_level", parse_levels)
    if tagged_min is not None:
        base, min_source = tagged_min, "min_height"
    elif min_level is not None:
        base, min_source = min_level * lh, "min_level"
    else:
        base, min_source = 0.0, "ground"
    roof_h = get("roof:height", parse_length)
    roof_levels = get("roof:levels", parse_levels)
    roof_from_levels = roof_levels * rules.roof_level if roof_levels is not None else 0.0
    roof = roof_h if roof_h is not None else roof_from_levels
    btype = _building_type(tags, outline_type)
    if top is None:
        levels = get("building:levels", parse_levels)
        if levels is not None:
            top, source = levels * lh + roof, "levels"
        elif tagged_min is not None and roof_h is not None:
            top, source = tagged_min + roof_h, "roof_only"
        else:
            if btype in rules.default_levels:
                n, source = rules.default_levels[btype], "type_default"  # type: ignore[index]
            else:
                n, source = rules.fallback_levels, "fallback_default"
            top = max(n * lh + roof, base + lh)
    return _RowHeight(float(base), float(top), source, min_source, tuple(bad), btype)


def _tags(row: Any) -> dict[str, Any]:
    return {k: (None if _missing(row.get(k)) else row.get(k)) for k in TAG_KEYS}


def building_heights(gdf: pd.DataFrame, rules: HeightRules | None = None) -> pd.DataFrame:
    """Per row: ``min_height``, ``height`` (metres above ground), ``source`` (the rule for the top),
    ``min_source`` (the rule for the base), ``unparsable`` (keys whose value could not be parsed).

    Rows are judged on their own tags (no inheritance from outlines; :func:`extrude` adds that).
    """
    rules = rules or HeightRules()
    out = []
    for _, row in gdf.iterrows():
        h = _row_height(_tags(row), rules)
        out.append((h.min_height, h.height, h.source, h.min_source, ",".join(h.unparsable)))
    return pd.DataFrame(out, index=gdf.index, columns=["min_height", "height", "source", "min_source",
                                                       "unparsable"])


# -- CRS -----------------------------------------------------------------------------------------------
def choose_crs(gdf: gpd.GeoDataFrame, crs: str | CRS | None = None, what: str = "") -> CRS:
    """The metric CRS to extrude in: ``crs`` if given, the data's own if projected, else local UTM.

    ``what`` (the source) prefixes error messages.
    """
    if gdf.crs is None:
        raise CRSError(f"{what or 'the footprints'}: no coordinate reference system; {CRS_HINT}")
    if crs is not None:
        target = parse_crs(crs)
    elif gdf.crs.is_projected:
        target = gdf.crs
    else:
        minx, miny, maxx, maxy = gdf.to_crs("EPSG:4326").total_bounds
        if not np.isfinite([minx, miny, maxx, maxy]).all():
            raise CityGeoError(f"{what or 'the footprints'}: no geometry to choose a UTM zone from")
        target = utm_crs((minx + maxx) / 2, (miny + maxy) / 2)
    check_metric(target, what)
    return target  # type: ignore[return-value]


# -- geometry ------------------------------------------------------------------------------------------
def _cross_section(contours: list[np.ndarray]) -> manifold3d.CrossSection:
    """Oriented rings (exteriors counter-clockwise, holes clockwise) to a cross-section, positive fill rule.

    manifold3d 3.x takes the fill rule as an argument; 4.0 removed ``FillRule`` and always fills by the
    positive rule, which is the one wanted here, so both give the same cross-section.
    """
    fill_rule = getattr(manifold3d, "FillRule", None)
    if fill_rule is None:
        return manifold3d.CrossSection(contours)
    return manifold3d.CrossSection(contours, fill_rule.Positive)


def _solid(geom: Polygon | MultiPolygon, base: float, top: float, origin: np.ndarray, simplify: bool = False
           ) -> manifold3d.Manifold:
    """Extrude a footprint (valid, metric) from ``base`` to ``top``, relative to ``origin`` (x, y).

    ``simplify`` drops ring vertices within ``WELD`` of the line through their neighbours before
    extruding, so the top and the bottom of the prism lose the same ones (manifold3d 4's 3D
    ``Manifold.simplify`` may collapse such a vertex at one end only, which leaves the wall with a
    T-junction once the builder welds). Not for the cells of one arrangement: they share their walls.
    """
    contours = []
    for poly in getattr(geom, "geoms", [geom]):
        poly = shapely.orient_polygons(poly)  # exterior counter-clockwise, holes clockwise
        contours.append(np.asarray(poly.exterior.coords)[:-1, :2] - origin)
        contours.extend(np.asarray(r.coords)[:-1, :2] - origin for r in poly.interiors)
    cs = _cross_section(contours)
    if simplify:
        cs = cs.simplify(WELD)
    if cs.is_empty():
        return manifold3d.Manifold()
    return cs.extrude(top - base).translate((0.0, 0.0, base))


def _open(geom: shapely.Geometry, width: float) -> shapely.Geometry:
    """Morphological opening: removes parts narrower than ``width``."""
    if width <= 0:
        return geom
    inner = shapely.buffer(geom, -width / 2, join_style="mitre")
    return shapely.intersection(shapely.buffer(inner, width / 2, join_style="mitre"), geom, grid_size=WELD)


def _remainder(outline: shapely.Geometry, parts: list[shapely.Geometry], rules: HeightRules
               ) -> Polygon | MultiPolygon | None:
    """The substantial part of ``outline`` its ``parts`` leave uncovered, or None (module docstring).

    The substance test uses the opened remainder; what is extruded is the raw remainder within
    ``sliver_width`` of the substantial pieces, so no thin gap opens between the remainder and the parts.
    """
    raw = shapely.difference(outline, shapely.union_all(parts, grid_size=WELD), grid_size=WELD)
    if raw.is_empty:
        return None
    big = [q for q in _polygons(_open(raw, rules.sliver_width)) if q.area >= rules.remainder_min_area]
    if not big or sum(q.area for q in big) < rules.remainder_min_fraction * outline.area:
        return None
    near = shapely.buffer(MultiPolygon(big), rules.sliver_width, join_style="mitre")
    kept = [q for q in _polygons(shapely.intersection(raw, near, grid_size=WELD))
            if q.area >= MIN_FOOTPRINT_AREA]
    if not kept:
        return None
    return kept[0] if len(kept) == 1 else MultiPolygon(kept)


def _cells_solid(pieces: list[_Piece], fill: _Piece | None, origin: np.ndarray
                 ) -> tuple[manifold3d.Manifold, bool]:
    """One solid from several prisms (a building's parts and remainder), built on their arrangement.

    The footprints' boundaries are noded on the millimetre grid and polygonized into cells; each cell
    gets the union of the height intervals of the pieces covering it, plus, with ``fill`` (the outline),
    the outline's interval up to the lowest part above the cell where that part starts above the
    outline's base. The cells' prisms share their walls exactly, so manifold unites them without the
    sub-millimetre slivers that nearly coincident walls of overlapping parts would leave. Returns the
    solid and whether the fill added anything.
    """
    geoms = [pc.geom for pc in pieces] + ([fill.geom] if fill is not None else [])
    lines = shapely.union_all([shapely.boundary(g) for g in geoms], grid_size=WELD)
    cells = [c for c in shapely.get_parts(shapely.polygonize(shapely.get_parts(lines)))
             if isinstance(c, Polygon) and c.area > MIN_AREA]
    if not cells:
        return manifold3d.Manifold(), False
    points = shapely.point_on_surface(np.asarray(cells, dtype=object))
    inside = np.array([shapely.contains(pc.geom, points) for pc in pieces])  # (pieces, cells)
    in_outline = shapely.contains(fill.geom, points) if fill is not None else np.zeros(len(cells), bool)
    prisms = []
    filled = False
    for k, cell in enumerate(cells):
        spans = [(pc.base, pc.top) for pc, hit in zip(pieces, inside[:, k], strict=True) if hit]
        if fill is not None and in_outline[k] and spans:
            lowest = min(b for b, _ in spans)
            if lowest > fill.base + 1e-6:
                spans.append((fill.base, min(fill.top, lowest)))
                filled = True
        for b, t in _merge_spans(spans):
            prisms.append(_solid(cell, b, t, origin))
    prisms = [p for p in prisms if not p.is_empty()]
    if not prisms:
        return manifold3d.Manifold(), False
    if len(prisms) == 1:
        return prisms[0], filled
    return manifold3d.Manifold.batch_boolean(prisms, manifold3d.OpType.Add), filled


def _merge_spans(spans: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out: list[list[float]] = []
    for b, t in sorted(spans):
        if t <= b:
            continue
        if out and b <= out[-1][1] + 1e-6:
            out[-1][1] = max(out[-1][1], t)
        else:
            out.append([b, t])
    return [(b, t) for b, t in out]


def _polygons(g: shapely.Geometry) -> list[Polygon]:
    return [p for p in shapely.get_parts(g) if isinstance(p, Polygon) and not p.is_empty]


@dataclass
class _Piece:
    geom: Polygon | MultiPolygon
    base: float
    top: float


def planar_groups(verts: np.ndarray, tris: np.ndarray, cls: np.ndarray,
                  angle_tol_deg: float = ANGLE_TOL_DEG) -> np.ndarray:
    """Group id per triangle of a closed mesh: edge-connected triangles of one class and one plane.

    The same rule as the builder's facets. Degenerate (near zero-area) triangles, whose normal means
    nothing, join the neighbour across their longest edge.
    """
    nt = len(tris)
    p = verts[tris]
    cr = cross_rows(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    area2 = np.linalg.norm(cr, axis=1)
    deg = area2 < 1e-8
    nrm = cr / np.where(deg, 1.0, area2)[:, None]
    a = tris.ravel()
    b = tris[:, [1, 2, 0]].ravel()
    owner = np.repeat(np.arange(nt), 3)
    key = np.minimum(a, b) * (int(tris.max()) + 1) + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    k = key[order]
    same = np.flatnonzero(k[1:] == k[:-1])
    t1, t2 = owner[order[same]], owner[order[same + 1]]
    ok = (t1 != t2) & ~deg[t1] & ~deg[t2] & (cls[t1] == cls[t2])
    ok &= np.einsum("ij,ij->i", nrm[t1], nrm[t2]) > np.cos(np.radians(angle_tol_deg))
    pairs = [np.column_stack([t1[ok], t2[ok]])]
    if deg.any():
        elen = np.linalg.norm(verts[a] - verts[b], axis=1)
        partner = {}
        for e1, e2 in zip(order[same], order[same + 1], strict=True):
            partner[e1] = owner[e2]
            partner[e2] = owner[e1]
        for t in np.flatnonzero(deg):
            edges = [3 * t + j for j in np.argsort(-elen[3 * t:3 * t + 3])]
            nb = next((partner[e] for e in edges if e in partner and not deg[partner[e]]), None)
            if nb is None:
                nb = next((partner[e] for e in edges if e in partner), None)
            if nb is not None:
                pairs.append(np.array([[t, nb]]))
                cls[t] = cls[nb]
    pr = np.concatenate(pairs)
    graph = coo_matrix((np.ones(len(pr)), (pr[:, 0], pr[:, 1])), shape=(nt, nt))
    return connected_components(graph, directed=False)[1]


def _mesh_to_builder(builder: CityBuilder, b: int, solid: manifold3d.Manifold, origin: np.ndarray) -> int:
    """Add a manifold's surfaces to building ``b``: one polygon per plane group, class from the normal.

    Handing the builder the united coplanar triangles (rather than each triangle) gives the same facets
    and keeps it fast; the polygons' rings are the groups' boundary edges, so they share vertices.
    """
    mesh = solid.to_mesh64()
    verts = np.asarray(mesh.vert_properties, np.float64)[:, :3].copy()
    tris = np.asarray(mesh.tri_verts, np.int64)
    verts[:, :2] += origin
    # Weld as the builder will (manifold may keep vertices a hair apart) and drop the zero-width
    # triangles that welding collapses, so they do not turn up as degenerate polygons.
    _, first, inverse = np.unique(np.round(verts / WELD).astype(np.int64), axis=0, return_index=True,
                                  return_inverse=True)
    verts = np.round(verts[first] / WELD) * WELD  # on the millimetre grid CityJSON writes
    tris = inverse.ravel()[tris]
    tris = tris[(tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])]
    if not len(tris):
        return 0
    p = verts[tris]
    n = cross_rows(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    nz = n[:, 2] / np.maximum(np.linalg.norm(n, axis=1), 1e-300)
    cls = np.where(np.abs(nz) < WALL_NZ, SurfaceClass.WALL,
                   np.where(nz > 0, SurfaceClass.ROOF, SurfaceClass.GROUND)).astype(np.int64)
    groups = planar_groups(verts, tris, cls)
    order = np.argsort(groups, kind="stable")
    cuts = np.flatnonzero(np.diff(groups[order])) + 1
    kept = 0
    for sel in np.split(order, cuts):
        c = int(np.bincount(cls[sel]).argmax())
        # A gently curved wall is one group by the angle rule but not one plane: split it into flat
        # pieces (the builder merges them back into one facet by the same rule).
        for piece in planar_pieces(verts, tris[sel], PLANAR_TOL):
            for rings in facet_surfaces(verts, tris[sel[piece]]):
                kept += builder.add_polygon(b, verts[rings[0]], [verts[h] for h in rings[1:]], surface=c)
    return kept


def extrude(gdf: gpd.GeoDataFrame, crs: str | CRS | None = None, rules: HeightRules | None = None,
            source_path: str = "") -> City:
    """A LoD1 :class:`City` from footprints / OSM buildings (rules: module docstring)."""
    rules = rules or HeightRules()
    attrs = dict(gdf.attrs)
    source_path = source_path or str(attrs.get("source", ""))
    if not len(gdf) or gdf.geometry.is_empty.all():
        raise CityGeoError(f"no buildings in {source_path or 'the input'}{skipped_note(attrs.get('skipped') or {})}")
    target = choose_crs(gdf, crs, source_path)
    builder = CityBuilder(source_path, str(attrs.get("format", "footprints")), attrs.get("version"))
    builder.crs = target
    builder.crs_name = crs_label(target)
    for reason, n in (attrs.get("skipped") or {}).items():
        builder.skip(reason, n)
    for reason, n in (attrs.get("repaired") or {}).items():
        builder.repaired[reason] += n
    for key, n in (attrs.get("counts") or {}).items():
        builder.counts[f"read_{key}"] += n

    data = gdf.to_crs(target).reset_index(drop=True)
    if "kind" not in data.columns:
        part_col = data["building:part"] if "building:part" in data.columns else [None] * len(data)
        data["kind"] = ["building:part" if isinstance(v, str) and v != "no" else "building" for v in part_col]

    # Clean geometries, drop non-buildings.
    rows: list[int] = []
    geoms: list[Polygon | MultiPolygon] = []
    btags = data["building"] if "building" in data.columns else [None] * len(data)
    for i, (g, kind, btag) in enumerate(zip(data.geometry.values, data["kind"], btags, strict=True)):
        if kind != "building:part" and btag == "no":
            builder.skip("not_a_building")
            continue
        if g is None or g.is_empty or g.geom_type not in ("Polygon", "MultiPolygon"):
            builder.skip("not_polygonal" if g is not None and not g.is_empty else "no_geometry")
            continue
        fixed, was_repaired = repair(g)
        if fixed is not None:
            # On the millimetre grid (GEOS snap-rounding keeps it valid), so parts, remainders and the
            # meshes built from them meet exactly.
            fixed = polygonal(shapely.set_precision(fixed, WELD))
        if fixed is not None:
            fixed = MultiPolygon([p for p in _polygons(fixed) if p.area >= MIN_FOOTPRINT_AREA]) \
                if isinstance(fixed, MultiPolygon) else fixed
            if fixed.is_empty or fixed.area < MIN_FOOTPRINT_AREA:
                fixed = None
        if fixed is None:
            builder.skip("degenerate_polygon")
            continue
        if was_repaired:
            builder.repaired["footprint_repaired_after_projection"] += 1
        if isinstance(fixed, MultiPolygon) and len(fixed.geoms) == 1:
            fixed = fixed.geoms[0]
        rows.append(i)
        geoms.append(fixed)
    sub = data.iloc[rows].reset_index(drop=True)
    geo = np.asarray(geoms, dtype=object)
    kinds = sub["kind"].to_numpy()
    is_part = kinds == "building:part"
    outlines = np.flatnonzero(~is_part)
    parts = np.flatnonzero(is_part)
    builder.counts["outlines"] = len(outlines)
    builder.counts["parts"] = len(parts)

    # Parts to outlines: the outline holding the largest share of the part (at least part_min_overlap).
    owner = np.full(len(sub), -1, np.int64)
    if len(outlines) and len(parts):
        tree = shapely.STRtree(geo[outlines])
        pi, oi = tree.query(geo[parts], predicate="intersects")
        if len(pi):
            share = shapely.area(shapely.intersection(geo[parts][pi], geo[outlines][oi])) / shapely.area(
                geo[parts][pi])
            best: dict[int, tuple[float, float, int]] = {}
            for p, o, s in zip(pi, oi, share, strict=True):
                key = (s, -shapely.area(geo[outlines][o]))
                if s >= rules.part_min_overlap and (p not in best or key > best[p][:2]):
                    best[p] = (key[0], key[1], o)
            for p, (_, _, o) in best.items():
                owner[parts[p]] = outlines[o]
    children: dict[int, list[int]] = {int(o): [] for o in outlines}
    for p in parts:
        if owner[p] >= 0:
            children[int(owner[p])].append(int(p))
    builder.counts["parts_in_outlines"] = int((owner[parts] >= 0).sum()) if len(parts) else 0
    builder.counts["parts_standalone"] = int((owner[parts] < 0).sum()) if len(parts) else 0

    # Heights: own tags first, then inheritance for untagged parts.
    records = sub.to_dict("records")
    heights: list[_RowHeight] = [_row_height(_tags(r), rules) for r in records]
    for p in parts:
        o = int(owner[p])
        if o < 0:
            continue
        h = heights[p]
        oh = heights[o]
        if h.source in ("type_default", "fallback_default"):
            tags = _tags(records[p])
            if rules.inherit_from_outline and oh.source not in ("type_default", "fallback_default") \
                    and oh.height > h.min_height:
                heights[p] = _RowHeight(h.min_height, oh.height, "inherited", h.min_source, h.unparsable,
                                        h.type)
            elif _building_type(tags) is None:
                heights[p] = _row_height(tags, rules, outline_type=oh.type)
    for h in heights:
        for key in h.unparsable:
            builder.counts[f"unparsable:{key}"] += 1

    def source_id(i: int) -> str:
        r = records[i]
        return f"{r.get('osm_type') or 'feature'}/{r.get('osm_id')}"

    def attributes(i: int, rule: str) -> dict[str, Any]:
        tags = {k: _jsonable(v) for k, v in _tags(records[i]).items() if v is not None}
        h = heights[i]
        return {**tags, "kind": str(kinds[i]), "height_source": rule, "min_height_source": h.min_source}

    rule_counts: Counter[str] = Counter()
    order = sorted(list(outlines) + [int(p) for p in parts if owner[p] < 0])
    for i in order:
        h = heights[i]
        pieces: list[_Piece] = []
        used: list[int] = []
        kids = children.get(i, [])
        for p in kids:
            hp = heights[p]
            if hp.height <= hp.min_height:
                builder.skip("height_not_above_min_height")
                continue
            pieces.append(_Piece(geo[p], hp.min_height, hp.height))
            used.append(p)
        if kids:
            rem = _remainder(geo[i], [geo[p] for p in kids], rules)
            if rem is not None:
                if h.height > h.min_height:
                    pieces.append(_Piece(rem, h.min_height, h.height))
                    used.append(i)
                    builder.counts["outline_remainders_extruded"] += 1
            else:
                builder.counts["outlines_replaced_by_parts"] += 1
        elif h.height > h.min_height:
            pieces.append(_Piece(geo[i], h.min_height, h.height))
            used.append(i)
        else:
            builder.skip("height_not_above_min_height")
        if not pieces:
            continue
        minx, miny, maxx, maxy = shapely.total_bounds([pc.geom for pc in pieces])
        origin = np.round([(minx + maxx) / 2, (miny + maxy) / 2])
        part_pieces = [pc for pc, u in zip(pieces, used, strict=True) if u != i]
        fill = None
        if rules.fill_under_parts and part_pieces and h.height > h.min_height and any(
                pc.base > h.min_height + 1e-6 for pc in part_pieces):
            fill = _Piece(geo[i], h.min_height, h.height)
        filled = False
        if len(pieces) == 1 and fill is None:
            solid = _solid(pieces[0].geom, pieces[0].base, pieces[0].top, origin, simplify=True)
        else:
            solid, filled = _cells_solid(pieces, fill, origin)
        if solid.is_empty():
            builder.skip("degenerate_polygon")
            continue
        if filled:
            builder.counts["outlines_filled_under_parts"] += 1
        # Collapse what is thinner than the weld, keeping the mesh manifold, before the builder welds.
        # A single prism was simplified in 2D already: manifold3d 4's 3D simplify may collapse a short
        # edge at its top only, which leaves the wall with a T-junction once the builder welds.
        if len(pieces) != 1 or fill is not None:
            solid = solid.simplify(WELD)
        if solid.status() != manifold3d.Error.NoError or solid.is_empty():
            builder.skip("extrusion_failed")
            continue
        if filled and i not in used:
            used.append(i)
        rule = h.source if i in used else "parts"
        attrs_i = attributes(i, rule)
        if kids:
            attrs_i["part_ids"] = [source_id(p) for p in used if p != i]
        top = max(pc.top for pc in pieces)
        b = builder.add_building(source_id(i), measured_height=top, attributes=attrs_i)
        for p in used:
            if p != i:
                builder.add_part(b)
        for u in used:
            rule_counts[heights[u].source] += 1
        _mesh_to_builder(builder, b, solid, origin)

    for rule, n in rule_counts.items():
        builder.counts[f"height_rule:{rule}"] = n
    city = builder.build()
    if not city.buildings:
        raise CityGeoError(f"no buildings in {source_path or 'the input'}{skipped_note(city.sources[0].skipped)}")
    return city


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    return v


def watertight(city: City) -> np.ndarray:
    """Per building: every mesh edge is used exactly once in each direction (a closed 2-manifold)."""
    nb = len(city.buildings)
    ok = np.ones(nb, bool)
    if not len(city.triangles):
        return ok
    t = city.triangles.astype(np.int64)
    nv = int(t.max()) + 1
    a = t.ravel()
    b = t[:, [1, 2, 0]].ravel()
    bld = np.repeat(city.tri_building.astype(np.int64), 3)
    fwd = (bld * nv + a) * nv + b
    rev = (bld * nv + b) * nv + a
    uf, counts = np.unique(fwd, return_counts=True)
    ok[np.unique(bld[np.isin(fwd, uf[counts > 1])])] = False
    ok[np.unique(bld[~np.isin(rev, uf)])] = False
    return ok


# -- command -------------------------------------------------------------------------------------------
def is_osm_file(path: Path) -> bool:
    """Whether libosmium reads the file (``.osm``, ``.osm.pbf``, ``.osm.bz2`` ...)."""
    name = path.name.lower()
    return any(name.endswith(s + comp) for s in OSM_SUFFIXES for comp in ("", ".bz2", ".gz"))


def read_buildings(path: Path, crs: str | None = None) -> gpd.GeoDataFrame:
    """OSM buildings or footprints, by file name (3D city models are refused: they need no extrusion)."""
    if is_osm_file(Path(path)):
        from citygeo.sources.osm import read_osm_buildings

        return read_osm_buildings(path)
    if Path(path).name.lower().removesuffix(".gz").endswith(MODEL_SUFFIXES):
        raise SourceError(path, "a 3D city model, not footprints: citygeo extrude reads OSM and footprint "
                                "files (.osm, .osm.pbf, .geojson, .gpkg, .parquet); give this file to citygeo aoi "
                                "directly")
    from citygeo.sources.footprints import read_footprints

    return read_footprints(path, crs=crs)


def _combine(frames: list[gpd.GeoDataFrame], crs: str | None) -> gpd.GeoDataFrame:
    if len(frames) == 1:
        return frames[0]
    target = parse_crs(crs) if crs else None
    if target is None:
        crss = {f.crs.to_wkt() if f.crs is not None else None for f in frames}
        if len(crss) == 1 and frames[0].crs is not None and frames[0].crs.is_projected:
            target = frames[0].crs
        else:
            target = choose_crs(pd.concat([f.to_crs("EPSG:4326") for f in frames], ignore_index=True))  # type: ignore[arg-type]
    out = gpd.GeoDataFrame(pd.concat([f.to_crs(target) for f in frames], ignore_index=True), crs=target)
    osm = out["osm_type"].isin(["way", "relation"]) if "osm_type" in out.columns else None
    dup = np.zeros(len(out), bool)
    if osm is not None:
        dup = (out.duplicated(subset=["osm_type", "osm_id"]) & osm).to_numpy()
        out = out.loc[~dup].reset_index(drop=True)
    merged: dict[str, Counter] = {"skipped": Counter(), "repaired": Counter(), "counts": Counter()}
    for f in frames:
        for k in merged:
            merged[k].update(f.attrs.get(k) or {})
    if dup.any():
        merged["skipped"]["duplicate_across_sources"] += int(dup.sum())
    out.attrs.update({k: dict(v) for k, v in merged.items()})
    out.attrs["format"] = "+".join(sorted({str(f.attrs.get("format", "footprints")) for f in frames}))
    return out


def main(sources: list[Path], output: Path, crs: str | None = None, glb: Path | None = None,
         rules: HeightRules | None = None, lod: str = "1") -> dict[str, Any]:
    """``citygeo extrude``: read OSM / footprint files, extrude, write CityJSON 2.0 (and GLB).

    Returns a summary: sources, output paths, CRS, counts, what was skipped or repaired, how many
    heights each rule gave and how many buildings are watertight.
    """
    t0 = time.perf_counter()
    sources = [Path(s) for s in sources]
    if not sources:
        raise CityGeoError("no input files")
    frames = [read_buildings(s, crs) for s in sources]
    gdf = _combine(frames, crs)
    city = extrude(gdf, crs, rules, ";".join(str(s) for s in sources))
    write_cityjson(city, Path(output), lod=lod)
    if glb is not None:
        write_glb(city, Path(glb))
    info = city.sources[0]
    tight = watertight(city)
    return {
        "sources": [str(s) for s in sources],
        "output": str(output),
        "glb": str(glb) if glb is not None else None,
        "crs": crs_label(city.crs),
        "buildings": len(city.buildings),
        "building_parts": int(sum(b.parts for b in city.buildings)),
        "facets": city.n_facets,
        "triangles": int(len(city.triangles)),
        "counts": {k: v for k, v in info.counts.items() if not k.startswith("height_rule:")},
        "skipped": dict(info.skipped),
        "repaired": dict(info.repaired),
        "height_rules": {k.split(":", 1)[1]: v for k, v in info.counts.items()
                         if k.startswith("height_rule:")},
        "watertight": {"yes": int(tight.sum()), "no": int((~tight).sum())},
        "seconds": round(time.perf_counter() - t0, 2),
    }
