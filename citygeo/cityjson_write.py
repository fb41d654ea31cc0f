"""Write a :class:`~citygeo.city.City` as CityJSON 2.0 (and, optionally, as a GLB mesh).

CityJSON
--------
* ``transform``: scale 0.001 (millimetres), translate = the minimum of the vertices rounded down to the
  millimetre (so written vertices fall in the same millimetre bins as the builder's weld and a city read
  back gets the same facets); vertices that fall on the same millimetre are written once.
* ``metadata.referenceSystem``: ``https://www.opengis.net/def/crs/EPSG/0/<code>`` (left out when the
  CRS has no EPSG code), ``metadata.geographicalExtent``.
* One ``Building`` per city building, keyed by its ``source_id`` (``way/123``; made unique with ``#n``
  where needed), attributes ``measuredHeight``, ``source_id``, ``parts`` (when it has parts) and the
  building's own attributes (the OSM tags used, the height rule).
* Geometry: one surface per facet: the outline of the facet's triangles (their boundary edges chained
  into rings; a polygon with holes where the facet has them: courtyards in flat roofs), made of the
  mesh's own vertices so neighbouring surfaces share vertices exactly. Exterior rings are counter-clockwise seen
  from outside (the triangles' orientation), holes clockwise. A facet whose triangles face both ways
  (two coincident surfaces back to back) gives one surface per side.
  Facets that are not flat within ``PLANAR_TOL`` (a gently curved wall is one facet by the angle rule)
  are written as several flat surfaces; a reader's builder merges them back into one facet.
  ``Solid`` when the building's mesh is one closed shell (triangles joined across edges used once in
  each direction, every directed edge once) enclosing a volume (over ``MIN_SOLID_VOLUME``, outward),
  else ``MultiSurface``. A building of several closed shells
  (separate blocks of one OSM multipolygon, CityGML parts, shells touching only along an edge) is a
  ``Building`` without geometry whose ``children`` are one ``BuildingPart`` per shell, each a ``Solid``
  (ids ``<building id>-1``, ``-2`` ...; the Building keeps the attributes). CityJSON 2.0 allows no
  ``MultiSolid`` on a Building; a ``CompositeSolid`` would pass the JSON schema, but its solids must
  share faces and form one solid (ISO 19107; val3dity's 501-503), which disjoint or edge-touching shells
  do not, while a Building made of BuildingParts is how CityGML and CityJSON model a building of
  several volumes (3D BAG does the same). Readers, citygeo's own included, merge the parts back into
  the building.
* ``semantics``: ``WallSurface`` / ``RoofSurface`` / ``GroundSurface`` from the facet class (``null``
  for unclassified facets).
* The file is written to a temporary file next to the target and moved into place (:mod:`citygeo.io`), so
  a reader never sees half a file. A ``.gz`` suffix writes gzip.

GLB
---
:func:`write_glb`: the triangle mesh with per-face colours by surface class, in glTF's Y-up frame
(x, z, -y) and shifted by ``offset`` (the centre of the model's x/y extent, stored in the mesh's
``extras``) so float32 positions keep millimetres.

Size: one writer for CityJSON 2.0 and GLB, which share the facet-to-surface mapping; split, each half would
import the other's helpers.
"""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from shapely.geometry import Polygon

from citygeo.city import City, SurfaceClass
from citygeo.errors import CityGeoError
from citygeo.io import FileKind, atomic_file, signature

SCALE = 0.001
PLANAR_TOL = 0.01  # m: surfaces written are flat within this (readers check 0.1 m)
MIN_SOLID_VOLUME = 1e-3  # m³: a closed shell enclosing less (or facing inwards) is written as surfaces

SEMANTIC_TYPES = {
    SurfaceClass.WALL: "WallSurface",
    SurfaceClass.ROOF: "RoofSurface",
    SurfaceClass.GROUND: "GroundSurface",
}

FACE_COLOURS = {  # RGBA per surface class in GLB output
    SurfaceClass.OTHER: (160, 160, 160, 255),
    SurfaceClass.WALL: (225, 220, 210, 255),
    SurfaceClass.ROOF: (170, 80, 60, 255),
    SurfaceClass.GROUND: (90, 90, 90, 255),
}


def _json_value(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _json_value(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_value(x) for x in v]
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating | float):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.bool_):
        return bool(v)
    if v is None or isinstance(v, str | int | bool):
        return v
    return str(v)


def _closed_shells(tris: np.ndarray) -> list[np.ndarray] | None:
    """Triangle indices per closed shell, or None where the mesh is not a set of closed shells.

    Triangles connect across edges used by exactly two triangles in opposite directions; a shell is
    closed when each of its directed edges occurs once and its reverse occurs too. Shells that touch
    along an edge (an edge of four triangles) are separate shells.
    """
    a = np.concatenate([tris[:, 0], tris[:, 1], tris[:, 2]]).astype(np.int64)
    b = np.concatenate([tris[:, 1], tris[:, 2], tris[:, 0]]).astype(np.int64)
    owner = np.tile(np.arange(len(tris)), 3)
    n = int(max(a.max(), b.max())) + 1
    und = np.minimum(a, b) * n + np.maximum(a, b)
    order = np.argsort(und, kind="stable")
    su = und[order]
    starts = np.flatnonzero(np.concatenate([[True], su[1:] != su[:-1]]))
    sizes = np.diff(np.concatenate([starts, [len(su)]]))
    two = starts[sizes == 2]
    e1, e2 = order[two], order[two + 1]
    ok = a[e1] == b[e2]  # opposite directions
    graph = coo_matrix((np.ones(int(ok.sum())), (owner[e1[ok]], owner[e2[ok]])), shape=(len(tris), len(tris)))
    k, labels = connected_components(graph, directed=False)
    fwd = (labels[owner] * n + a) * n + b
    rev = (labels[owner] * n + b) * n + a
    uf, counts = np.unique(fwd, return_counts=True)
    if (counts > 1).any() or not np.isin(rev, uf).all():
        return None
    return [np.flatnonzero(labels == c) for c in range(k)]


def _solid_shells(qv: np.ndarray, tris: np.ndarray) -> list[np.ndarray] | None:
    """:func:`_closed_shells` of the welded mesh (``qv`` its vertices, ``tris`` in their ids), or None where
    a shell encloses no volume (a polygon doubled back to back) or faces inwards: no Solid then."""
    shells = _closed_shells(tris)
    if shells is None:
        return None
    p = qv[tris] - qv[tris].reshape(-1, 3).mean(axis=0)
    vol6 = np.einsum("ij,ij->i", p[:, 0], cross_rows(p[:, 1], p[:, 2]))
    if any(float(vol6[s].sum()) / 6.0 <= MIN_SOLID_VOLUME for s in shells):
        return None
    return shells


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product (np.cross is slow for small arrays)."""
    return np.column_stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]])


def _basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane of unit normal ``n``, (u, v, n) right-handed."""
    a = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = cross_rows(a[None], n[None])[0]
    u /= np.linalg.norm(u)
    return u, cross_rows(n[None], u[None])[0]


def _boundary_rings(tris: np.ndarray, xy: dict[int, tuple[float, float]] | None = None
                    ) -> list[list[int]] | None:
    """Boundary loops of an oriented triangle patch (edges without their reverse), chained in order.

    Where the boundary passes a vertex twice (a pinch: a courtyard touching the outer wall at a corner,
    two lobes meeting at a point) the loops are split there into simple ones by taking, at the pinch,
    the outgoing edge reached first turning clockwise from the way back (needs ``xy``, the vertices in the
    facet plane; without it such patches give None). None also where an edge is used twice the same way.
    Plain Python: patches are small (a wall is two triangles).
    """
    fwd: dict[tuple[int, int], None] = {}
    for a, b, c in tris.tolist():
        for e in ((a, b), (b, c), (c, a)):
            if e in fwd:
                return None
            fwd[e] = None
    out: dict[int, list[int]] = {}
    for a, b in fwd:
        if (b, a) not in fwd:
            out.setdefault(a, []).append(b)
    pinched = any(len(v) > 1 for v in out.values())
    if pinched and xy is None:
        return None
    rings = []
    while out:
        start = next(iter(out))
        prev, cur = start, _take(out, start, None, xy)
        ring = [start]
        while cur != start:
            ring.append(cur)
            if cur not in out:
                return None
            prev, cur = cur, _take(out, cur, prev, xy)
        rings.append(ring)
    if pinched:  # a loop may still pass a pinch twice when it started there: split it at repeats
        rings = [r for ring in rings for r in _split_at_repeats(ring)]
    return rings


def _take(out: dict[int, list[int]], v: int, prev: int | None, xy: dict[int, tuple[float, float]] | None
          ) -> int:
    """Remove and return the outgoing boundary edge of ``v`` to follow (see :func:`_boundary_rings`)."""
    nxt = out[v]
    k = 0
    if len(nxt) > 1 and prev is not None and xy is not None:
        vx, vy = xy[v]
        back = math.atan2(xy[prev][1] - vy, xy[prev][0] - vx)
        k = min(range(len(nxt)), key=lambda i: (back - math.atan2(xy[nxt[i]][1] - vy, xy[nxt[i]][0] - vx))
                % (2 * math.pi) or 2 * math.pi)
    w = nxt.pop(k)
    if not nxt:
        del out[v]
    return w


def _split_at_repeats(ring: list[int]) -> list[list[int]]:
    seen: dict[int, int] = {}
    stack: list[int] = []
    loops: list[list[int]] = []
    for v in ring:
        if v in seen:
            i = seen[v]
            loops.append(stack[i:])
            for u in stack[i + 1:]:
                seen.pop(u, None)
            stack = stack[:i + 1]
        else:
            seen[v] = len(stack)
            stack.append(v)
    if len(stack) >= 3:
        loops.append(stack)
    return [lp for lp in loops if len(lp) >= 3]


def planar_pieces(verts: np.ndarray, tris: np.ndarray, tol: float = PLANAR_TOL) -> list[np.ndarray]:
    """Split a facet's triangles into edge-connected pieces that are each flat within ``tol``.

    Facets follow an angle rule (:mod:`citygeo.facets`), so a gently curved wall is one facet; a polygon
    must be planar. Region growing from the largest triangle keeps the pieces as large as possible;
    a planar facet comes back whole.
    """
    p = verts[tris]
    cr = cross_rows(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n = cr.sum(axis=0)
    if np.linalg.norm(n) > 1e-12:
        ids = np.unique(tris)
        d = (verts[ids] - verts[ids].mean(axis=0)) @ (n / np.linalg.norm(n))
        if float(d.max() - d.min()) <= tol:
            return [np.arange(len(tris))]
    area = np.linalg.norm(cr, axis=1)
    edge_tris: dict[tuple[int, int], list[int]] = {}
    for t, (a, b, c) in enumerate(tris.tolist()):
        for e in ((a, b), (b, c), (c, a)):
            edge_tris.setdefault((min(e), max(e)), []).append(t)
    left = np.ones(len(tris), bool)
    pieces = []
    for seed in np.argsort(-area):
        if not left[seed]:
            continue
        nrm = cr[seed] / max(area[seed], 1e-300)
        origin = verts[tris[seed, 0]]
        piece = [int(seed)]
        left[seed] = False
        stack = [int(seed)]
        while stack:
            t = stack.pop()
            a, b, c = tris[t].tolist()
            for e in ((a, b), (b, c), (c, a)):
                for nb in edge_tris[(min(e), max(e))]:
                    if left[nb] and np.abs((verts[tris[nb]] - origin) @ nrm).max() <= tol:
                        left[nb] = False
                        piece.append(nb)
                        stack.append(nb)
        pieces.append(np.asarray(piece, np.int64))
    return pieces


def facet_surfaces(verts: np.ndarray, tris: np.ndarray) -> list[list[np.ndarray]]:
    """Polygons (vertex-index rings: exterior, then holes) covering one planar facet's triangles.

    The rings are the facet's boundary edges, so they use the mesh's own vertices; the exterior keeps the
    triangles' orientation (counter-clockwise seen from the side the normal points to), holes run the
    other way. Triangles facing against the facet's mean normal (back-to-back coincident surfaces) form
    surfaces of their own.
    """
    if len(tris) == 1:
        return [[np.asarray(tris[0], np.int64)]]
    p = verts[tris]
    cross = cross_rows(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    total = cross.sum(axis=0)
    if np.linalg.norm(total) < 1e-12:
        total = cross[np.argmax(np.linalg.norm(cross, axis=1))]
    if np.linalg.norm(total) < 1e-300:
        return []
    n = total / np.linalg.norm(total)
    side = cross @ n >= 0
    surfaces: list[list[np.ndarray]] = []
    for sign, sel in ((1.0, side), (-1.0, ~side)):
        if sel.any():
            surfaces.extend(_side_surfaces(verts, tris[sel], n * sign))
    return surfaces


def _side_surfaces(verts: np.ndarray, tris: np.ndarray, n: np.ndarray) -> list[list[np.ndarray]]:
    rings = _boundary_rings(tris)
    if rings is not None and len(rings) == 1:
        # One boundary loop: the patch is a disc and the loop runs the triangles' way round.
        return [[np.asarray(rings[0], np.int64)]]
    u, v = _basis(n)
    if rings is None:
        ids = np.unique(tris)
        d = verts[ids] - verts[ids[0]]
        xy = dict(zip(ids.tolist(), zip((d @ u).tolist(), (d @ v).tolist(), strict=True), strict=True))
        rings = _boundary_rings(tris, xy)
    if rings is not None:
        centre = verts[tris[0, 0]]
        outers: list[tuple[np.ndarray, np.ndarray]] = []
        holes: list[tuple[np.ndarray, np.ndarray]] = []
        for r in rings:
            ids = np.asarray(r, np.int64)
            d = verts[ids] - centre
            x, y = d @ u, d @ v
            area = 0.5 * float(x @ np.concatenate([y[1:], y[:1]]) - y @ np.concatenate([x[1:], x[:1]]))
            if len(ids) < 3 or abs(area) < 1e-12:
                continue
            (outers if area > 0 else holes).append((ids, np.column_stack([x, y])))
        if len(outers) == 1:
            return [[outers[0][0], *(h[0] for h in holes)]]
        if outers:
            polys = [Polygon(xy) for _, xy in outers]
            out: list[list[np.ndarray]] = [[ids] for ids, _ in outers]
            placed = True
            for ids, xy in holes:
                hp = Polygon(xy)
                k = next((i for i, op in enumerate(polys) if op.buffer(1e-9).covers(hp)), None)
                if k is None:
                    placed = False
                    break
                out[k].append(ids)
            if placed:
                return out
    return _union_surfaces(verts, tris, u, v)


def _union_surfaces(verts: np.ndarray, tris: np.ndarray, u: np.ndarray, v: np.ndarray
                    ) -> list[list[np.ndarray]]:
    """Fallback for patches that touch themselves: union of the triangles in the plane."""
    ids = np.unique(tris)
    centre = verts[ids].mean(axis=0)
    uv = np.column_stack([(verts[ids] - centre) @ u, (verts[ids] - centre) @ v])
    lookup = {(float(x), float(y)): int(i) for (x, y), i in zip(uv, ids, strict=True)}
    polys = shapely.polygons(uv[np.searchsorted(ids, tris)])
    polys = polys[shapely.area(polys) > 1e-12]
    surfaces: list[list[np.ndarray]] = []
    if not len(polys):
        return surfaces
    for poly in shapely.get_parts(shapely.union_all(polys)):
        if not isinstance(poly, Polygon) or poly.area <= 1e-12:
            continue
        poly = shapely.orient_polygons(poly)  # exterior counter-clockwise in (u, v): along the normal
        rings = []
        for ring in [poly.exterior, *poly.interiors]:
            idx = _ring_ids(np.asarray(ring.coords)[:-1], lookup, uv, ids)
            if idx is not None:
                rings.append(idx)
            elif not rings:
                break
        if rings:
            surfaces.append(rings)
    return surfaces


def _ring_ids(coords: np.ndarray, lookup: dict[tuple[float, float], int], uv: np.ndarray,
              ids: np.ndarray) -> np.ndarray | None:
    """Mesh vertex ids of a ring from the overlay (by exact coordinates, else the nearest vertex)."""
    out: list[int] = []
    for x, y in coords:
        i = lookup.get((float(x), float(y)))
        if i is None:
            d = np.hypot(uv[:, 0] - x, uv[:, 1] - y)
            j = int(np.argmin(d))
            if d[j] > 1e-4:
                continue  # a node the overlay added on an edge: the ring is the same without it
            i = int(ids[j])
        if not out or out[-1] != i:
            out.append(i)
    while len(out) > 1 and out[0] == out[-1]:
        out.pop()
    return np.asarray(out, np.int64) if len(set(out)) >= 3 else None


def _geometry(gtype: str, lod: str, boundaries: Any, values: Any) -> list[dict[str, Any]]:
    """A one-geometry ``geometry`` array with the WallSurface / RoofSurface / GroundSurface semantics."""
    surfaces = [{"type": t} for t in SEMANTIC_TYPES.values()]
    return [{"type": gtype, "lod": str(lod), "boundaries": boundaries,
             "semantics": {"surfaces": surfaces, "values": values}}]


def _unique_id(oid: str, used: set[str]) -> str:
    """``oid``, or ``oid#2``, ``oid#3`` ... where it is taken; the id returned is added to ``used``."""
    out, k = oid, 2
    while out in used:
        out, k = f"{oid}#{k}", k + 1
    used.add(out)
    return out


def _written_ring(w: np.ndarray) -> list[int] | None:
    """A ring in written (millimetre-welded) vertex ids without repeats; None if under 3 vertices."""
    w = w[np.concatenate([[True], w[1:] != w[:-1]])]
    if len(w) > 1 and w[0] == w[-1]:
        w = w[:-1]
    return w.tolist() if len(np.unique(w)) >= 3 else None


def cityjson_dict(city: City, lod: str = "1") -> dict[str, Any]:
    """The CityJSON 2.0 document of a city (see the module docstring)."""
    verts = np.asarray(city.vertices, np.float64)
    # translate on the millimetre grid, so written vertices fall in the same bins as the builder's weld
    t_mm = np.floor(verts.min(axis=0) / SCALE).astype(np.int64) if len(verts) else np.zeros(3, np.int64)
    translate = t_mm * SCALE
    q = np.round(verts / SCALE).astype(np.int64) - t_mm
    uq, vmap = np.unique(q, axis=0, return_inverse=True) if len(q) else (np.zeros((0, 3), np.int64),
                                                                        np.zeros(0, np.int64))
    vmap = np.asarray(vmap).ravel()
    sem_index = {c: i for i, c in enumerate(SEMANTIC_TYPES)}

    tri_facet = city.tri_facet
    tri_b = city.tri_building if len(tri_facet) else np.zeros(0, np.int64)
    tri_order = np.argsort(tri_b, kind="stable")
    bounds = np.searchsorted(tri_b[tri_order], np.arange(len(city.buildings) + 1))
    objects: dict[str, Any] = {}
    used_ids: set[str] = set()
    for b in city.buildings:
        tri_idx = tri_order[bounds[b.id]:bounds[b.id + 1]]
        tris = city.triangles[tri_idx]
        facets = tri_facet[tri_idx]
        shells = _solid_shells(uq * SCALE, vmap[tris]) if len(tris) else None
        tri_shell = np.zeros(len(tris), np.int64)
        for k, s in enumerate(shells or []):
            tri_shell[s] = k
        # surfaces per facet and shell (a facet can span two shells that touch along an edge: a ground
        # polygon running on under a neighbouring part), remembering each surface's shell and class
        surf_rings: list[list[list[int]]] = []
        surf_value: list[int | None] = []
        surf_shell: list[int] = []
        group = facets.astype(np.int64) * max(len(shells or []), 1) + tri_shell
        g_order = np.argsort(group, kind="stable")
        g_cuts = np.flatnonzero(np.diff(group[g_order])) + 1
        for sel in np.split(g_order, g_cuts):
            f = int(facets[sel[0]])
            cls = SurfaceClass(int(city.facet_class[f]))
            for piece in planar_pieces(verts, tris[sel]):
                for rings in facet_surfaces(verts, tris[sel[piece]]):
                    wr = [w for w in (_written_ring(vmap[r]) for r in rings) if w is not None]
                    if not wr or len(wr[0]) < 3:
                        continue
                    surf_rings.append(wr)
                    surf_value.append(sem_index.get(cls))
                    surf_shell.append(int(tri_shell[sel[0]]))
        if not surf_rings:
            continue
        solids: list[tuple[Any, Any]] = []  # (boundaries, values) of each Solid
        if shells:
            per_shell: list[list[int]] = [[] for _ in shells]
            for s_i, k in enumerate(surf_shell):
                per_shell[k].append(s_i)
            solids = [([[surf_rings[s] for s in sh]], [[surf_value[s] for s in sh]]) for sh in per_shell if sh]
        oid = _unique_id(b.source_id or f"building/{b.id}", used_ids)
        attributes = {"measuredHeight": round(float(b.height), 3), "source_id": b.source_id}
        if b.parts:
            attributes["parts"] = int(b.parts)
        for k, v in b.attributes.items():
            attributes.setdefault(str(k), _json_value(v))
        if len(solids) == 1:
            objects[oid] = {"type": "Building", "attributes": attributes,
                            "geometry": _geometry("Solid", lod, *solids[0])}
        elif solids:  # several closed shells: one BuildingPart (a Solid) each
            part_ids = [_unique_id(f"{oid}-{k}", used_ids) for k in range(1, len(solids) + 1)]
            objects[oid] = {"type": "Building", "attributes": attributes, "children": part_ids}
            for pid, solid in zip(part_ids, solids, strict=True):
                objects[pid] = {"type": "BuildingPart", "parents": [oid], "geometry": _geometry("Solid", lod, *solid)}
        else:
            objects[oid] = {"type": "Building", "attributes": attributes,
                            "geometry": _geometry("MultiSurface", lod, surf_rings, surf_value)}

    metadata: dict[str, Any] = {}
    epsg = city.crs.to_epsg() if city.crs is not None else None
    if epsg:
        metadata["referenceSystem"] = f"https://www.opengis.net/def/crs/EPSG/0/{epsg}"
    if len(verts):
        metadata["geographicalExtent"] = [*np.round(verts.min(axis=0), 3).tolist(),
                                          *np.round(verts.max(axis=0), 3).tolist()]
    return {
        "type": "CityJSON",
        "version": "2.0",
        "+citygeo": signature(CITYJSON_FILE.name),  # an extension root property: citygeo wrote this file
        "transform": {"scale": [SCALE, SCALE, SCALE], "translate": [float(x) for x in translate]},
        "metadata": metadata,
        "CityObjects": objects,
        "vertices": uq.tolist(),
    }


CITYJSON_FILE = FileKind("cityjson", "a CityJSON file")
GLB_FILE = FileKind("glb", "a GLB mesh")
"""The output rule's kinds of ``citygeo extrude`` files (:mod:`citygeo.io`): a rerun replaces a file only
when it carries citygeo's signature (CityJSON: the ``+citygeo`` root property; GLB: its metadata)."""


def _atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` atomically (:func:`citygeo.io.atomic_file`), creating the folder."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CityGeoError(f"{path}: cannot write there ({exc.strerror or exc})") from exc
    with atomic_file(path, "wb") as fh:
        fh.write(data)


def write_cityjson(city: City, path: Path, lod: str = "1") -> None:
    """Write a city as CityJSON 2.0 (valid against the official 2.0.2 schemas), atomically.

    Parameters
    ----------
    city : City
        The buildings to write (:func:`citygeo.load_city`, or the extruded OSM city).
    path : Path
        The file to write; gzip-compressed when it ends in ``.gz``.
    lod : str
        The level of detail written on every geometry.

    Returns
    -------
    None
        The file is written; a building of several closed shells becomes one Solid BuildingPart per shell.

    Raises
    ------
    CityGeoError
        The file's folder cannot be created.
    OSError
        The file cannot be written (a full disk, no permission).
    """
    data = json.dumps(cityjson_dict(city, lod), separators=(",", ":"), allow_nan=False).encode()
    if str(path).endswith(".gz"):
        data = gzip.compress(data, mtime=0)
    _atomic_write(Path(path), data)


def write_glb(city: City, path: Path) -> None:
    """Write the city mesh as binary glTF (GLB) for viewers, faces coloured by surface class.

    Parameters
    ----------
    city : City
        The buildings to write.
    path : Path
        The ``.glb`` file to write (atomically); Y is up and the mesh is offset to its centre.

    Returns
    -------
    None
        The file is written.

    Raises
    ------
    CityGeoError
        The file's folder cannot be created.
    OSError
        The file cannot be written (a full disk, no permission).
    """
    import trimesh

    verts = np.asarray(city.vertices, np.float64)
    if len(verts):
        lo, hi = verts.min(axis=0), verts.max(axis=0)
        offset = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
    else:
        offset = np.zeros(3)
    local = verts - offset
    yup = np.column_stack([local[:, 0], local[:, 2], -local[:, 1]])
    cls = city.facet_class[city.tri_facet] if len(city.tri_facet) else np.zeros(0, np.uint8)
    colours = np.array([FACE_COLOURS[SurfaceClass(int(c))] for c in range(4)], np.uint8)[cls.astype(int)]
    mesh = trimesh.Trimesh(vertices=yup, faces=city.triangles, face_colors=colours, process=False)
    mesh.metadata = {"written_by": signature(GLB_FILE.name),
                     "crs": city.crs.to_string() if city.crs is not None else None,
                     "offset": offset.tolist(), "up": "y", "frame": "x=east, y=up, z=-north"}
    _atomic_write(Path(path), mesh.export(file_type="glb"))
