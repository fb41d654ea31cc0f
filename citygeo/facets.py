"""Polygons to triangles and facets.

**Facet** (the unit the renderer draws edges between): a maximal group of source polygons of one building
and one surface class that are coplanar and share an edge. Two polygons share an edge when both have a
ring edge between the same two vertices (vertices are welded at ``WELD`` = 1 mm); they are coplanar when
their normals differ by less than ``ANGLE_TOL_DEG``. Edges that meet only along part of their length
(T-junctions) are not merged. Triangles never form facets on their own: every triangle inherits the facet
of the polygon it came from, so triangulation diagonals are never facet boundaries.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import manifold3d
import numpy as np
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from shapely.geometry import MultiPolygon, Polygon

WELD = 1e-3
ANGLE_TOL_DEG = 1.0
MIN_AREA = 1e-6


@dataclass
class Triangulation:
    """Triangulated, welded polygons. Polygon indices here count only the kept ones."""

    vertices: np.ndarray  # (N, 3) float64
    triangles: np.ndarray  # (M, 3) int64
    tri_polygon: np.ndarray  # (M,) kept-polygon index
    kept: np.ndarray  # (P_in,) bool over the input polygons
    normals: np.ndarray  # (P, 3) unit normals of the kept polygons
    edges: np.ndarray  # (E, 3) int64: kept polygon, vertex a, vertex b (ring edges)
    rings: list[list[np.ndarray]]  # per kept polygon: welded vertex ids of exterior and holes
    skipped: Counter = field(default_factory=Counter)
    repaired: Counter = field(default_factory=Counter)


@dataclass
class Facets:
    poly_facet: np.ndarray
    facet_building: np.ndarray
    facet_class: np.ndarray
    facet_polygons: np.ndarray
    merged_pairs: int

    @property
    def n_facets(self) -> int:
        return len(self.facet_building)


def newell_normal(ring: np.ndarray) -> np.ndarray:
    """Newell's normal of a closed 3D ring (not normalized; its length is twice the area)."""
    nxt = np.roll(ring, -1, axis=0)
    return np.array([
        np.sum((ring[:, 1] - nxt[:, 1]) * (ring[:, 2] + nxt[:, 2])),
        np.sum((ring[:, 2] - nxt[:, 2]) * (ring[:, 0] + nxt[:, 0])),
        np.sum((ring[:, 0] - nxt[:, 0]) * (ring[:, 1] + nxt[:, 1])),
    ])


def plane_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane with unit normal ``n`` (right-handed with it)."""
    a = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(a, n)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    return u, v


def _fitted_normal(ring: np.ndarray) -> np.ndarray | None:
    """Unit normal of the least-squares plane of a ring's points; None when they are (nearly) collinear."""
    if len(ring) < 3:
        return None
    _, sv, vt = np.linalg.svd(ring - ring.mean(axis=0), full_matrices=False)
    if len(sv) < 3 or sv[1] / np.sqrt(len(ring)) < WELD:
        return None
    return vt[2] / np.linalg.norm(vt[2])


def triangulate_polygons(polygons: list[list[np.ndarray]], planarity_tol: float = 0.1) -> Triangulation:
    """Validate, repair and triangulate planar 3D polygons (each: exterior ring, then holes)."""
    skipped: Counter = Counter()
    repaired: Counter = Counter()
    kept = np.zeros(len(polygons), bool)
    pts_all: list[np.ndarray] = []
    tris_all: list[np.ndarray] = []
    tri_poly: list[np.ndarray] = []
    ring_local: list[list[np.ndarray]] = []  # local point ids per ring (into this polygon's points)
    poly_offsets: list[int] = []
    normals: list[np.ndarray] = []
    offset = 0
    k = 0
    for i, rings in enumerate(polygons):
        ext = rings[0]
        nvec = newell_normal(ext)
        nlen = np.linalg.norm(nvec)
        if nlen >= 2 * MIN_AREA:
            n = nvec / nlen
        else:
            # No net area: collinear points, or a ring that crosses itself symmetrically (a bow tie from
            # swapped vertices). The latter still spans a plane: take the least-squares one and repair below.
            n = _fitted_normal(ext)
            if n is None:
                skipped["degenerate_polygon"] += 1
                continue
        centre = ext.mean(axis=0)
        pts = np.concatenate(rings)
        if np.abs((pts - centre) @ n).max() > planarity_tol:
            skipped["non_planar_polygon"] += 1
            continue
        u, v = plane_basis(n)
        local2 = [np.column_stack([(r - centre) @ u, (r - centre) @ v]) for r in rings]
        poly2 = Polygon(local2[0], local2[1:])
        if poly2.is_valid and poly2.area > MIN_AREA:
            # Exterior counter-clockwise in (u, v) by construction of the basis; holes clockwise.
            ring_ids = []
            start = 0
            loops = []
            for j, r in enumerate(local2):
                ccw = shapely.LinearRing(r).is_ccw
                idx = np.arange(start, start + len(r))
                if (j == 0) != ccw:
                    idx = idx[::-1]
                loops.append(r[idx - start])
                ring_ids.append(idx)
                start += len(r)
            tri = manifold3d.triangulate(loops)
            order = np.concatenate(ring_ids)
            tri = order[np.asarray(tri, np.int64)]
            pts3 = pts
        else:
            fixed = shapely.make_valid(poly2)
            parts = [g for g in getattr(fixed, "geoms", [fixed]) if isinstance(g, Polygon | MultiPolygon)]
            polys = [p for g in parts for p in getattr(g, "geoms", [g]) if p.area > MIN_AREA]
            if not polys:
                skipped["degenerate_polygon"] += 1
                continue
            repaired["self_intersecting_polygon"] += 1
            pts3_list, tri_list, ring_ids = [], [], []
            start = 0
            for p in polys:
                p = shapely.orient_polygons(p)
                loops = [np.asarray(p.exterior.coords)[:-1]] + [np.asarray(h.coords)[:-1] for h in p.interiors]
                t = np.asarray(manifold3d.triangulate(loops), np.int64) + start
                for lp in loops:
                    ring_ids.append(np.arange(start, start + len(lp)))
                    pts3_list.append(centre + lp[:, :1] * u + lp[:, 1:2] * v)
                    start += len(lp)
                tri_list.append(t)
            pts3 = np.concatenate(pts3_list)
            tri = np.concatenate(tri_list)
        if len(tri) == 0:
            skipped["degenerate_polygon"] += 1
            continue
        kept[i] = True
        pts_all.append(pts3)
        tris_all.append(tri + offset)
        tri_poly.append(np.full(len(tri), k, np.int64))
        ring_local.append(ring_ids)
        poly_offsets.append(offset)
        normals.append(n)
        offset += len(pts3)
        k += 1

    if k == 0:
        return Triangulation(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64), kept,
                             np.zeros((0, 3)), np.zeros((0, 3), np.int64), [], skipped, repaired)
    pts = np.concatenate(pts_all)
    keys = np.round(pts / WELD).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    vertices = pts[first]
    triangles = inverse[np.concatenate(tris_all)]
    tri_polygon = np.concatenate(tri_poly)
    good = (triangles[:, 0] != triangles[:, 1]) & (triangles[:, 1] != triangles[:, 2]) & (
        triangles[:, 0] != triangles[:, 2])
    triangles, tri_polygon = triangles[good], tri_polygon[good]

    rings_w: list[list[np.ndarray]] = []
    edge_parts = []
    for p, (off, rids) in enumerate(zip(poly_offsets, ring_local, strict=True)):
        wr = [inverse[r + off] for r in rids]
        rings_w.append(wr)
        for r in wr:
            a, b = r, np.roll(r, -1)
            m = a != b
            edge_parts.append(np.column_stack([np.full(int(m.sum()), p), a[m], b[m]]))
    edges = np.concatenate(edge_parts) if edge_parts else np.zeros((0, 3), np.int64)
    return Triangulation(vertices, triangles, tri_polygon, kept, np.asarray(normals), edges, rings_w,
                         skipped, repaired)


def merge_facets(tri: Triangulation, poly_building: np.ndarray, poly_class: np.ndarray,
                 angle_tol_deg: float = ANGLE_TOL_DEG) -> Facets:
    """Group kept polygons into facets: coplanar, edge-sharing, same building and surface class."""
    n_poly = len(tri.normals)
    if n_poly == 0:
        z = np.zeros(0, np.int64)
        return Facets(z, z, z, z, 0)
    e = tri.edges
    lo = np.minimum(e[:, 1], e[:, 2])
    hi = np.maximum(e[:, 1], e[:, 2])
    order = np.lexsort((e[:, 0], hi, lo))
    lo, hi, poly = lo[order], hi[order], e[order, 0]
    same = (lo[1:] == lo[:-1]) & (hi[1:] == hi[:-1]) & (poly[1:] != poly[:-1])
    pa, pb = poly[:-1][same], poly[1:][same]
    ok = (poly_building[pa] == poly_building[pb]) & (poly_class[pa] == poly_class[pb])
    cos_tol = np.cos(np.radians(angle_tol_deg))
    ok &= np.abs(np.einsum("ij,ij->i", tri.normals[pa], tri.normals[pb])) > cos_tol
    pa, pb = pa[ok], pb[ok]
    pairs = np.unique(np.column_stack([np.minimum(pa, pb), np.maximum(pa, pb)]), axis=0) if len(pa) else \
        np.zeros((0, 2), np.int64)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n_poly, n_poly))
    _, labels = connected_components(graph, directed=False)
    # Number facets in order of their first polygon, so ids follow the source order.
    _, first = np.unique(labels, return_index=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    poly_facet = rank[labels]
    nf = len(first)
    facet_building = np.zeros(nf, np.int64)
    facet_class = np.zeros(nf, np.int64)
    facet_building[poly_facet] = poly_building
    facet_class[poly_facet] = poly_class
    facet_polygons = np.bincount(poly_facet, minlength=nf)
    return Facets(poly_facet, facet_building, facet_class, facet_polygons, len(pairs))


def footprints(tri: Triangulation, poly_building: np.ndarray, poly_class: np.ndarray,
               n_buildings: int, ground_class: int = 3) -> list[Polygon | MultiPolygon | None]:
    """2D footprint per building: union of its ground polygons, else of all its non-vertical polygons,
    else the convex hull of its vertices."""
    by_building: list[list[int]] = [[] for _ in range(n_buildings)]
    for p, b in enumerate(poly_building):
        by_building[b].append(p)
    out: list[Polygon | MultiPolygon | None] = []
    for plist in by_building:
        if not plist:
            out.append(None)
            continue
        ground = [p for p in plist if poly_class[p] == ground_class]
        flat = [p for p in plist if abs(tri.normals[p][2]) > 0.1]
        chosen = ground or flat
        geoms = []
        for p in chosen:
            rings = [tri.vertices[r][:, :2] for r in tri.rings[p]]
            if len(rings[0]) >= 3:
                geoms.append(shapely.make_valid(Polygon(rings[0], rings[1:])))
        fp = shapely.union_all(geoms, grid_size=WELD) if geoms else None
        if fp is None or fp.area < MIN_AREA:
            pts = np.concatenate([tri.vertices[r][:, :2] for p in plist for r in tri.rings[p]])
            fp = shapely.MultiPoint(pts).convex_hull
        out.append(_polygonal(fp))
    return out


def _polygonal(g: shapely.Geometry) -> Polygon | MultiPolygon | None:
    if isinstance(g, Polygon | MultiPolygon):
        return g if g.area > MIN_AREA else None
    polys = [p for p in getattr(g, "geoms", []) if isinstance(p, Polygon) and p.area > MIN_AREA]
    if not polys:
        return None
    return polys[0] if len(polys) == 1 else MultiPolygon(polys)
