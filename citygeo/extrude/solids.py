"""The solids of the extrusion: footprints to closed LoD1 meshes, handed to the :class:`~citygeo.city.CityBuilder`.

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

Size: the Simple 3D Buildings assignment and the cell union are one algorithm over the same pieces; the
docstring above is a fifth of it.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

import geopandas as gpd
import manifold3d
import numpy as np
import shapely
from pyproj import CRS
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from shapely.geometry import MultiPolygon, Polygon

from citygeo.city import City, CityBuilder, SurfaceClass, skipped_note
from citygeo.cityjson_write import cross_rows, facet_surfaces, planar_pieces
from citygeo.crs import CRS_HINT, check_metric, crs_label, parse_crs, utm_crs
from citygeo.errors import CityGeoError, CRSError
from citygeo.extrude.heights import HeightRules, RowHeight, building_type, row_height, row_tags
from citygeo.facets import ANGLE_TOL_DEG, MIN_AREA, WELD
from citygeo.sources.osm import polygonal, repair

MIN_FOOTPRINT_AREA = 0.01  # m²: smaller footprints (after make_valid) are degenerate
PLANAR_TOL = 1e-3  # m: a merged polygon handed to the builder must be this flat
WALL_NZ = 1e-3  # |normal z| below this: a wall (extruded walls are exactly vertical)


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
def cross_section(contours: list[np.ndarray]) -> manifold3d.CrossSection:
    """Oriented rings (exteriors counter-clockwise, holes clockwise) to a cross-section, positive fill rule.

    manifold3d 3.x takes the fill rule as an argument; 4.0 removed ``FillRule`` and always fills by the
    positive rule, which is the one wanted here, so both give the same cross-section.
    """
    fill_rule = getattr(manifold3d, "FillRule", None)
    if fill_rule is None:
        return manifold3d.CrossSection(contours)
    return manifold3d.CrossSection(contours, fill_rule.Positive)


def extrude_solid(geom: Polygon | MultiPolygon, base: float, top: float, origin: np.ndarray, simplify: bool = False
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
    cs = cross_section(contours)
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
            prisms.append(extrude_solid(cell, b, t, origin))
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
    heights: list[RowHeight] = [row_height(row_tags(r), rules) for r in records]
    for p in parts:
        o = int(owner[p])
        if o < 0:
            continue
        h = heights[p]
        oh = heights[o]
        if h.source in ("type_default", "fallback_default"):
            tags = row_tags(records[p])
            if rules.inherit_from_outline and oh.source not in ("type_default", "fallback_default") \
                    and oh.height > h.min_height:
                heights[p] = RowHeight(h.min_height, oh.height, "inherited", h.min_source, h.unparsable,
                                        h.type)
            elif building_type(tags) is None:
                heights[p] = row_height(tags, rules, outline_type=oh.type)
    for h in heights:
        for key in h.unparsable:
            builder.counts[f"unparsable:{key}"] += 1

    def source_id(i: int) -> str:
        r = records[i]
        return f"{r.get('osm_type') or 'feature'}/{r.get('osm_id')}"

    def attributes(i: int, rule: str) -> dict[str, Any]:
        tags = {k: _jsonable(v) for k, v in row_tags(records[i]).items() if v is not None}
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
            solid = extrude_solid(pieces[0].geom, pieces[0].base, pieces[0].top, origin, simplify=True)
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


