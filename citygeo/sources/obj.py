"""Wavefront OBJ loader (city tiles such as 3dfier output).

What is read
------------
``.obj`` or ``.obj.gz`` (gzip detected by the magic bytes). ``v`` and ``f`` lines give the geometry;
``o`` / ``g`` / ``usemtl`` lines give, for every face, its object and material. One building per ``o``
object (per ``g`` group when the file has no objects; the whole file when it has neither), named by the
object name. OBJ carries no CRS: the city's CRS is ``None`` unless ``crs`` is passed (3dfier writes raw
RD New metres: pass ``--crs EPSG:28992``). ``vt`` / ``vn`` and the ``.mtl`` file are not needed: the
material *names* come from ``usemtl`` and the ``.mtl`` only holds colours.

How
---
* Geometry is parsed by trimesh (``trimesh.exchange.obj.load_obj``, no ``Trimesh`` object is built, so
  nothing is merged, reordered or "processed"). trimesh alone does not give the face -> object / material
  map: with ``group_material=False`` each object keeps only the *last* ``usemtl`` of that object (a
  3dfier building's roof faces come back labelled ``BuildingWall``), and with ``group_material=True``
  the material name survives only when the ``.mtl`` resolves, object and material are joined with ``_``
  in a geometry key, and chunks come back in reverse order. So a single pass over the lines here records
  each face's object / group / material and hands trimesh only the ``v`` and ``f`` lines (vertex indices
  only, relative indices made absolute) as one chunk, for which it returns the faces in file order: one
  row per face, or ``n - 2`` fan triangles per face when face sizes are mixed.
* Objects whose materials are all non-building (terrain, road, water, forest, vegetation, bridge,
  separation ...: :data:`NON_BUILDING_WORDS`) are skipped (``skipped['non_building_object']``); faces with
  such a material inside a building object are dropped (``skipped['non_building_face']``). Faces without
  a material count as building faces.
* Surface class from the material name (``BuildingWall`` -> WALL, ``...Roof`` -> ROOF ...); where the name
  does not say (``Building``, no material) from the face normal: within ``VERTICAL_DEG`` of vertical ->
  WALL, facing up -> ROOF, facing down -> GROUND.
* Each face is one polygon for :class:`~citygeo.city.CityBuilder`, which merges coplanar edge-sharing faces
  of one building and class into facets (a flat LoD1 roof of many triangles is one facet).

Bad input never raises a traceback: unknown line keywords are counted (``skipped['unparsed_line']``);
faces with fewer than 3 corners, unparsable or zero indices (``malformed_face``) or indices out of range
(``bad_vertex_index``) are dropped; an unparsable vertex becomes NaN (``malformed_vertex``) so the faces
using it are dropped as degenerate. An empty file is a city with no buildings. Files that cannot be read
raise :class:`~citygeo.errors.SourceError`.
"""

from __future__ import annotations

import gzip
import io
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pyproj import CRS
from trimesh.exchange.obj import load_obj as _trimesh_load_obj

from citygeo.city import City, CityBuilder, SurfaceClass, surface_class_from_name
from citygeo.crs import crs_label, parse_crs
from citygeo.errors import SourceError

NON_BUILDING_WORDS = ("terrain", "road", "water", "forest", "vegetation", "tree", "grass", "bridge",
                      "separation", "railway", "landuse", "river")
VERTICAL_DEG = 10.0
_KNOWN = frozenset({"v", "vt", "vn", "vp", "f", "o", "g", "s", "usemtl", "mtllib", "l", "p", "cstype", "deg",
                    "bmat", "step", "curv", "curv2", "surf", "parm", "trim", "hole", "scrv", "sp", "end",
                    "con", "mg", "lod", "usemap", "maplib", "shadow_obj", "trace_obj", "bevel", "c_interp",
                    "d_interp", "ctech", "stech"})
_GZIP_MAGIC = b"\x1f\x8b"


def load_obj(path: str | Path, crs: str | CRS | None = None) -> City:
    """Load an OBJ (or ``.obj.gz``) city tile: one building per object, non-building objects skipped."""
    path = Path(path)
    user_crs = parse_crs(crs)
    builder = CityBuilder(path, "obj", None)
    builder.crs = user_crs
    builder.crs_name = crs_label(user_crs)
    scan = _scan(_read_text(path), builder)
    verts, faces, face_line = _geometry(scan, path, builder)
    builder.counts["obj_vertices"] = scan.n_v
    builder.counts["obj_faces"] = len(scan.f_obj)
    builder.counts["objects"] = 0
    if len(faces):
        _add_buildings(scan, verts, faces, face_line, builder)
    return builder.build()


@dataclass
class _Scan:
    """Per-face structure from one pass over the lines, and the text handed to trimesh."""

    lines: list[str] = field(default_factory=list)  # "v ..." and "f ..." lines, in file order
    line_no: list[int] = field(default_factory=list)  # their 1-based line numbers in the file
    n_v: int = 0
    f_obj: list[int] = field(default_factory=list)  # per kept face: object, group, material ids (-1: none)
    f_grp: list[int] = field(default_factory=list)
    f_mtl: list[int] = field(default_factory=list)
    f_corners: list[int] = field(default_factory=list)
    objects: dict[str, int] = field(default_factory=dict)
    groups: dict[str, int] = field(default_factory=dict)
    materials: dict[str, int] = field(default_factory=dict)


def _read_text(path: Path) -> str:
    try:
        data = path.read_bytes()
        if data[:2] == _GZIP_MAGIC:
            data = gzip.decompress(data)
    except (EOFError, zlib.error, gzip.BadGzipFile) as exc:
        raise SourceError(path, f"truncated or corrupt gzip data: {exc}") from exc
    except OSError as exc:
        raise SourceError(path, f"cannot read file: {exc.strerror or exc}") from exc
    if b"\0" in data[:4096]:
        raise SourceError(path, "not an OBJ text file (binary data)")
    return data.decode("utf-8", errors="replace")


def _scan(text: str, builder: CityBuilder) -> _Scan:
    s = _Scan()
    obj = grp = mtl = -1
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line[0] == "#":
            continue
        key, _, rest = line.replace("\t", " ").partition(" ")
        if key == "v":
            s.n_v += 1
            s.lines.append("v " + rest)
            s.line_no.append(no)
        elif key == "f":
            tokens = rest.split()
            if "/" in rest or "-" in rest:
                tokens = _vertex_tokens(tokens, s.n_v)
            if tokens is None or len(tokens) < 3 or "0" in tokens:
                builder.skip("malformed_face")
                continue
            s.lines.append("f " + " ".join(tokens))
            s.line_no.append(no)
            s.f_obj.append(obj)
            s.f_grp.append(grp)
            s.f_mtl.append(mtl)
            s.f_corners.append(len(tokens))
        elif key == "o":
            obj = s.objects.setdefault(rest.strip(), len(s.objects))
        elif key == "g":
            grp = s.groups.setdefault(rest.strip(), len(s.groups))
        elif key == "usemtl":
            mtl = s.materials.setdefault(rest.strip(), len(s.materials))
        elif key not in _KNOWN:
            builder.skip("unparsed_line")
    return s


def _vertex_tokens(tokens: list[str], n_v: int) -> list[str] | None:
    """Face corners reduced to vertex indices, relative (negative) ones made absolute; None if unparsable."""
    out = []
    for t in tokens:
        head = t.split("/", 1)[0]
        if head.startswith("-"):
            try:
                head = str(int(head) + n_v + 1)
            except ValueError:
                return None
        out.append(head)
    return out


def _geometry(scan: _Scan, path: Path, builder: CityBuilder) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, face rows (polygons or fan triangles) and each row's face number, parsed by trimesh."""
    if not scan.f_obj:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    try:
        return _trimesh_parse(scan)
    except (ValueError, IndexError, TypeError):
        pass
    # Something trimesh cannot take (or got wrong): check each line, drop / blank what is bad, try again.
    _clean(scan, builder)
    if not scan.f_obj:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    try:
        return _trimesh_parse(scan)
    except (ValueError, IndexError, TypeError) as exc:
        raise SourceError(path, f"cannot parse the OBJ geometry: {exc}") from exc


def _trimesh_parse(scan: _Scan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kw = _trimesh_load_obj(io.StringIO("\n".join(scan.lines)), skip_materials=True,
                               group_material=False, maintain_order=True)
    geoms = list(kw.get("geometry", {}).values())
    if len(geoms) != 1:
        raise ValueError(f"expected one mesh from trimesh, got {len(geoms)}")
    verts = np.asarray(geoms[0]["vertices"], np.float64)
    faces = np.asarray(geoms[0]["faces"], np.int64)
    if verts.ndim != 2 or verts.shape[0] != scan.n_v or verts.shape[1] < 3:
        raise ValueError(f"vertex array of shape {verts.shape} for {scan.n_v} vertex lines")
    corners = np.asarray(scan.f_corners, np.int64)
    n_f = len(corners)
    if faces.ndim == 2 and faces.shape[0] == n_f and (corners == faces.shape[1]).all():
        face_line = np.arange(n_f)
    elif faces.ndim == 2 and faces.shape[1] == 3 and faces.shape[0] == int((corners - 2).sum()):
        face_line = np.repeat(np.arange(n_f), corners - 2)
    else:
        raise ValueError(f"face array of shape {faces.shape} for {n_f} faces")
    if faces.size and (faces.min() < 0 or faces.max() >= scan.n_v):
        raise IndexError("face index out of range")
    return verts[:, :3], faces, face_line


def _clean(scan: _Scan, builder: CityBuilder) -> None:
    """Blank unparsable vertices (NaN keeps the numbering); drop faces that are malformed / out of range."""
    lines: list[str] = []
    line_no: list[int] = []
    keep: list[bool] = []
    for line, no in zip(scan.lines, scan.line_no, strict=True):
        if line[0] == "v":
            try:
                xyz = [float(x) for x in line.split()[1:4]]
                ok = len(xyz) == 3
            except ValueError:
                ok = False
            if not ok:
                builder.skip("malformed_vertex")
                line = "v nan nan nan"
            else:
                line = "v {} {} {}".format(*xyz)
        else:
            try:
                idx = [int(t) for t in line.split()[1:]]
            except ValueError:
                builder.skip("malformed_face")
                keep.append(False)
                continue
            if min(idx) < 1 or max(idx) > scan.n_v:
                builder.skip("bad_vertex_index")
                keep.append(False)
                continue
            keep.append(True)
        lines.append(line)
        line_no.append(no)
    k = np.asarray(keep, bool)
    scan.lines, scan.line_no = lines, line_no
    for name in ("f_obj", "f_grp", "f_mtl", "f_corners"):
        setattr(scan, name, np.asarray(getattr(scan, name), np.int64)[k].tolist())


def _is_non_building(material: str) -> bool:
    m = material.lower()
    return any(w in m for w in NON_BUILDING_WORDS)


def _add_buildings(scan: _Scan, verts: np.ndarray, faces: np.ndarray, face_line: np.ndarray,
                   builder: CityBuilder) -> None:
    # Which unit makes a building: objects, else groups, else the whole file.
    if scan.objects:
        unit, names = np.asarray(scan.f_obj, np.int64), list(scan.objects)
    elif scan.groups:
        unit, names = np.asarray(scan.f_grp, np.int64), list(scan.groups)
    else:
        unit, names = np.full(len(scan.f_obj), -1, np.int64), []
    mat_names = list(scan.materials)
    mat_nb = np.array([_is_non_building(m) for m in mat_names] + [False], bool)  # index -1: no material
    mat_cls = np.array([int(surface_class_from_name(m)) for m in mat_names] + [0], np.int64)
    f_mtl = np.asarray(scan.f_mtl, np.int64)

    rows = verts[faces]  # (R, k, 3): polygons (one per face) or fan triangles
    nxt = np.roll(rows, -1, axis=1)  # Newell's normal, vectorized
    normal = np.stack([
        ((rows[..., 1] - nxt[..., 1]) * (rows[..., 2] + nxt[..., 2])).sum(1),
        ((rows[..., 2] - nxt[..., 2]) * (rows[..., 0] + nxt[..., 0])).sum(1),
        ((rows[..., 0] - nxt[..., 0]) * (rows[..., 1] + nxt[..., 1])).sum(1),
    ], axis=1)
    length = np.linalg.norm(normal, axis=1)
    nz = np.divide(normal[:, 2], length, out=np.zeros(len(rows)), where=length > 0)
    sin_tol = np.sin(np.radians(VERTICAL_DEG))
    by_normal = np.where(np.abs(nz) < sin_tol, int(SurfaceClass.WALL),
                         np.where(nz > 0, int(SurfaceClass.ROOF), int(SurfaceClass.GROUND)))
    row_mtl = f_mtl[face_line]
    row_cls = mat_cls[row_mtl]
    row_cls = np.where(row_cls == int(SurfaceClass.OTHER), by_normal, row_cls)
    row_nb = mat_nb[row_mtl]

    # Units (objects / groups) in order of first appearance; rows grouped per unit, in file order.
    uniq, first_idx, uinv = np.unique(unit, return_index=True, return_inverse=True)
    face_nb = mat_nb[f_mtl]
    has_building = np.bincount(uinv, weights=(~face_nb).astype(float), minlength=len(uniq)) > 0
    row_u = uinv[face_line]
    order = np.argsort(row_u, kind="stable")
    starts = np.searchsorted(row_u[order], np.arange(len(uniq)))
    ends = np.searchsorted(row_u[order], np.arange(len(uniq)), side="right")
    builder.counts["objects"] = len(uniq)
    for j in np.argsort(first_idx):
        if not has_building[j]:
            builder.skip("non_building_object")
            continue
        u = int(uniq[j])
        b = builder.add_building(names[u] if u >= 0 else _stem(builder.path))
        r = order[starts[j]:ends[j]]
        drop = row_nb[r]
        if drop.any():
            builder.skip("non_building_face", int(np.unique(face_line[r[drop]]).size))
        for i in r[~drop]:
            builder.add_polygon(b, rows[i], surface=int(row_cls[i]))


def _stem(path: str) -> str:
    """Building name for faces outside any object / group: the file name without .obj / .gz."""
    name = Path(path).name
    for suffix in (".gz", ".obj", ".OBJ"):
        name = name.removesuffix(suffix)
    return name
