"""CityJSON 1.x / 2.0 and CityJSONSeq loader.

What is read
------------
* A CityJSON document (``.city.json``, plain or gzip: detected by the gzip magic bytes, not the name):
  ``{"type": "CityJSON", "version", "transform", "metadata", "CityObjects", "vertices"}``. The document is
  parsed whole (the standard library has no streaming JSON parser).
* CityJSONSeq (``.city.jsonl``, plain or gzip): a first line holding the CityJSON header (transform,
  metadata, empty ``CityObjects`` / ``vertices``), then one ``CityJSONFeature`` per line, each with its
  own ``vertices`` array (scaled by the header transform). It is read line by line, so memory is bounded
  by one feature plus the polygons already handed to the builder. The two are told apart by content: a
  first line that is a complete JSON object starts a sequence (a one-line CityJSON document then simply is
  a sequence with no features).

How
---
* Vertices are ``vertices * transform.scale + transform.translate``; without a ``transform`` (CityJSON
  1.0 style) they are taken as they are.
* Only ``Building`` and ``BuildingPart`` objects are loaded. A BuildingPart is merged into the Building it
  descends from through ``parents`` (``CityBuilder.add_part``); a part whose parents lead to no Building
  becomes a building of its own (``counts['orphan_building_parts']``). Every other object type is counted
  in ``skipped['non_building_object']``.
* Geometry types ``MultiSurface``, ``CompositeSurface``, ``Solid``, ``MultiSolid``, ``CompositeSolid``:
  each surface (exterior ring, then holes) is one polygon for the builder. Only the exterior shell of a
  solid is read (inner shells are voids nobody sees: ``skipped['solid_interior_shell']``).
  ``GeometryInstance`` (templates) and point / line geometries are skipped and counted.
* ``semantics`` (``surfaces`` plus ``values`` nested like the boundaries) give each polygon its class via
  :func:`~citygeo.city.surface_class_from_name` (WallSurface, RoofSurface, GroundSurface, ClosureSurface
  ...); surfaces without semantics are ``OTHER``.
* LoD: per object, the highest LoD that is ``<= lod`` (default: the highest it has). The choice is counted
  in ``counts['lod_<L>']`` (objects taken at LoD L); an object with geometry but none at or below ``lod``
  is counted in ``skipped['no_geometry_at_or_below_lod']``. Several geometries of the chosen LoD are all
  read, with polygons that repeat the same vertex ids counted once. A Building's own geometry is dropped
  when its parts were taken at a higher LoD (3D BAG puts LoD 0 on the Building and LoD 1.2 / 1.3 / 2.2 on
  its BuildingPart: ``skipped['building_geometry_below_parts_lod']``).
* CRS: ``metadata.referenceSystem`` (``https://www.opengis.net/def/crs/EPSG/0/7415``, or CityJSON 1.0's
  URN), parsed by :func:`~citygeo.crs.parse_crs`, which keeps the horizontal part of compound systems
  (7415 = RD New + NAP -> EPSG:28992). A ``crs`` argument overrides the file. Without either the city's
  CRS is ``None``. ``SourceInfo.crs_name`` is the name the file declares, else the label of ``crs``.

Bad input: unreadable / malformed / truncated JSON or gzip, or a top-level ``type`` other than
``"CityJSON"``, raise :class:`~citygeo.errors.SourceError`; a surface with a vertex index out of range is
skipped (``skipped['bad_vertex_index']``), malformed boundaries likewise (``malformed_boundary``); a
CityJSONSeq line that is not a ``CityJSONFeature`` or has malformed vertices is skipped and counted.
"""

from __future__ import annotations

import gzip
import json
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np
from pyproj import CRS

from citygeo.city import City, CityBuilder, SurfaceClass, surface_class_from_name
from citygeo.crs import CRS_HINT, crs_label, parse_crs
from citygeo.errors import CityGeoError, CRSError, SourceError

SURFACE_TYPES = frozenset({"MultiSurface", "CompositeSurface", "Solid", "MultiSolid", "CompositeSolid"})
BUILDING_TYPES = frozenset({"Building", "BuildingPart"})
_GZIP_MAGIC = b"\x1f\x8b"
_MAX_PART_DEPTH = 64


def load_cityjson(path: str | Path, crs: str | CRS | None = None, lod: str | float | None = None) -> City:
    """Load a CityJSON (1.x, 2.0; plain or gzip) or CityJSONSeq file into a :class:`City`.

    ``crs`` overrides the file's ``referenceSystem``; ``lod`` caps the LoD taken per object (``"2.2"``,
    ``2``, ``"LoD1.3"``; default: the highest each object has).
    """
    path = Path(path)
    user_crs = parse_crs(crs)
    loader = _Loader(path, _lod_arg(lod), user_crs)
    read_file(loader, path)
    return loader.builder.build()


def read_file(loader: _Loader, path: Path) -> None:
    """Feed the (possibly gzipped) file at ``path`` to ``loader``; I/O and decoding errors name the file."""
    try:
        with _open_text(path) as fh:
            loader.read(fh)
    except (EOFError, zlib.error, gzip.BadGzipFile) as exc:
        raise SourceError(path, f"truncated or corrupt gzip data: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise SourceError(path, f"not UTF-8 text: {exc}") from exc
    except OSError as exc:
        raise SourceError(path, f"cannot read file: {exc.strerror or exc}") from exc


def stream_cityjson(path: str | Path, sink: Any, crs: CRS | None = None) -> None:
    """Read a CityJSON file (or CityJSONSeq) into ``sink`` (a :class:`citygeo.sources.stream.PolygonSink`),
    ending its buildings after the file's objects and after each feature."""
    path = Path(path)
    loader = _Loader(path, None, crs, end_each_feature=True)
    loader.builder = sink
    read_file(loader, path)


class _Malformed(Exception):
    """A structural problem local to one feature / object (turned into a count or a SourceError)."""


class _Loader:
    def __init__(self, path: Path, max_lod: float | None, user_crs: CRS | None, end_each_feature: bool = False
                 ) -> None:
        self.path = path
        self.end_each_feature = end_each_feature  # streaming: a feature's buildings are complete after it
        self.max_lod = max_lod
        self.user_crs = user_crs
        self.builder = CityBuilder(path, "cityjson")
        self.scale = np.ones(3)
        self.translate = np.zeros(3)
        self.index: dict[str, int] = {}  # Building (or orphan part) id -> builder building index
        self.part_lod: dict[int, float] = {}  # building index -> highest LoD taken from its parts

    def _feature_done(self) -> None:
        if self.end_each_feature:
            self.builder.end_buildings()

    # -- file level ---------------------------------------------------------------------------------
    def read(self, fh: IO[str]) -> None:
        first = fh.readline()
        try:
            doc = json.loads(first)
            seq = True
        except json.JSONDecodeError:
            seq = False
        if not seq:
            text = first + fh.read()
            if not text.strip():
                raise SourceError(self.path, "empty file")
            doc = _loads(text, self.path)
        self._header(doc)
        try:
            verts = self._vertices(doc.get("vertices"))
        except _Malformed as exc:
            raise SourceError(self.path, str(exc)) from None
        self._objects(doc.get("CityObjects"), verts, "")
        self._feature_done()
        if not seq:
            return
        b = self.builder
        for lineno, line in enumerate(fh, start=2):
            if not line.strip():
                continue
            feat = _loads(line, self.path, lineno)
            if not isinstance(feat, dict) or feat.get("type") != "CityJSONFeature":
                b.skip("not_a_cityjson_feature")
                continue
            try:
                verts = self._vertices(feat.get("vertices"))
            except _Malformed:
                b.skip("malformed_feature")
                continue
            b.counts["features"] += 1
            self._objects(feat.get("CityObjects"), verts, f"{lineno}:")
            self._feature_done()

    def _header(self, doc: Any) -> None:
        if not isinstance(doc, dict) or doc.get("type") != "CityJSON":
            found = doc.get("type") if isinstance(doc, dict) else type(doc).__name__
            raise SourceError(self.path, f'not a CityJSON file: top-level "type" is {found!r}, '
                                         f'expected "CityJSON"')
        b = self.builder
        version = doc.get("version")
        b.version = None if version is None else str(version)
        tf = doc.get("transform")
        if tf is not None:
            try:
                scale = np.asarray(tf["scale"], np.float64)
                translate = np.asarray(tf["translate"], np.float64)
            except (TypeError, KeyError, ValueError):
                raise SourceError(self.path, f"invalid transform {tf!r}") from None
            if scale.shape != (3,) or translate.shape != (3,):
                raise SourceError(self.path, f"invalid transform {tf!r}")
            self.scale, self.translate = scale, translate
        declared = _declared_crs(doc.get("metadata"))
        if self.user_crs is not None:
            b.crs = self.user_crs
        elif declared is not None:
            try:
                b.crs = parse_crs(declared)
            except CRSError as exc:
                raise CRSError(f"{self.path}: unknown referenceSystem {declared!r}; {CRS_HINT}") from exc
        b.crs_name = declared if declared is not None else crs_label(self.user_crs)

    def _vertices(self, raw: Any) -> np.ndarray:
        if raw is None or (isinstance(raw, list) and not raw):
            return np.zeros((0, 3))
        try:
            v = np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError):
            raise _Malformed("vertices are not [x, y, z] number triples") from None
        if v.ndim != 2 or v.shape[1] < 3:
            raise _Malformed(f"vertices are not [x, y, z] number triples (array of shape {v.shape})")
        return v[:, :3] * self.scale + self.translate

    # -- objects ------------------------------------------------------------------------------------
    def _objects(self, objects: Any, verts: np.ndarray, tag: str) -> None:
        b = self.builder
        if not objects:
            return
        if not isinstance(objects, dict):
            b.skip("malformed_city_objects")
            return
        for oid, obj in objects.items():
            if isinstance(obj, dict) and obj.get("type") == "Building" and oid not in self.index:
                self.index[oid] = self._add_building(oid, obj)
        # Parts first, so that a Building's own geometry can give way to its parts' higher LoD.
        parts, buildings = [], []
        for oid, obj in objects.items():
            otype = obj.get("type") if isinstance(obj, dict) else None
            if otype == "BuildingPart":
                parts.append((oid, obj))
            elif otype == "Building":
                buildings.append((oid, obj))
            elif otype is None:
                b.skip("malformed_city_object")
            else:
                b.skip("non_building_object")
        for oid, obj in parts:
            root = self._root(oid, objects)
            if root is None:
                if oid not in self.index:
                    self.index[oid] = self._add_building(oid, obj)
                    b.counts["orphan_building_parts"] += 1
                bidx = self.index[oid]
            else:
                bidx = self.index[root]
                b.add_part(bidx)
            lv = self._geometry(bidx, f"{tag}{oid}", obj.get("geometry"), verts)
            if lv is not None:
                self.part_lod[bidx] = max(lv, self.part_lod.get(bidx, lv))
        for oid, obj in buildings:
            bidx = self.index[oid]
            self._geometry(bidx, f"{tag}{oid}", obj.get("geometry"), verts, self.part_lod.get(bidx))

    def _add_building(self, oid: str, obj: dict[str, Any]) -> int:
        attrs = obj.get("attributes")
        attrs = attrs if isinstance(attrs, dict) else {}
        h = attrs.get("measuredHeight")
        height = float(h) if isinstance(h, int | float) and not isinstance(h, bool) else None
        return self.builder.add_building(oid, measured_height=height, attributes=attrs)

    def _root(self, oid: str, objects: dict[str, Any]) -> str | None:
        """The Building a BuildingPart descends from (through ``parents``), or None."""
        seen = {oid}
        cur = objects[oid]
        for _ in range(_MAX_PART_DEPTH):
            parents = cur.get("parents")
            if not isinstance(parents, list) or not parents:
                return None
            pid = parents[0]
            if not isinstance(pid, str) or pid in seen:
                return None
            if pid in self.index:
                return pid
            parent = objects.get(pid)
            if not isinstance(parent, dict) or parent.get("type") != "BuildingPart":
                return None
            seen.add(pid)
            cur = parent
        return None

    # -- geometry -----------------------------------------------------------------------------------
    def _geometry(self, bidx: int, key_prefix: str, geoms: Any, verts: np.ndarray,
                  parts_lod: float | None = None) -> float | None:
        """Add the object's geometry of the chosen LoD; returns that LoD (None: nothing taken).

        A Building whose parts were taken at a higher LoD than its own geometry (3D BAG: LoD 0 on the
        Building, LoD 1.2 / 1.3 / 2.2 on its parts) keeps only the parts' geometry.
        """
        b = self.builder
        if not geoms:
            return None
        if not isinstance(geoms, list):
            b.skip("malformed_geometry")
            return None
        cands: list[tuple[float, dict[str, Any]]] = []
        for g in geoms:
            gtype = g.get("type") if isinstance(g, dict) else None
            if gtype == "GeometryInstance":
                b.skip("geometry_instance")
            elif gtype in SURFACE_TYPES:
                lv = _lod_value(g.get("lod"))
                if lv is None:
                    b.skip("geometry_without_lod")
                else:
                    cands.append((lv, g))
            elif gtype in ("MultiPoint", "MultiLineString"):
                b.skip("non_surface_geometry")
            else:
                b.skip("malformed_geometry")
        if not cands:
            return None
        eligible = cands if self.max_lod is None else [c for c in cands if c[0] <= self.max_lod + 1e-9]
        if not eligible:
            b.skip("no_geometry_at_or_below_lod")
            return None
        best = max(lv for lv, _ in eligible)
        if parts_lod is not None and parts_lod > best:
            b.skip("building_geometry_below_parts_lod")
            return None
        chosen = [g for lv, g in eligible if lv == best]
        b.counts[f"lod_{best:g}"] += 1
        prefix = f"{key_prefix}|" if len(chosen) > 1 else None
        for g in chosen:
            self._add_geometry(bidx, g, verts, prefix)
        return best

    def _add_geometry(self, bidx: int, g: dict[str, Any], verts: np.ndarray, key_prefix: str | None) -> None:
        b = self.builder
        sem = g.get("semantics")
        classes: list[SurfaceClass] = []
        values: Any = None
        if isinstance(sem, dict):
            surfaces = sem.get("surfaces")
            if isinstance(surfaces, list):
                classes = [surface_class_from_name(s.get("type") if isinstance(s, dict) else None)
                           for s in surfaces]
            values = sem.get("values")
        try:
            for surface, sidx in self._surfaces(g["type"], g.get("boundaries"), values):
                rings = self._rings(surface, verts)
                if rings is None:
                    continue
                ok = isinstance(sidx, int) and 0 <= sidx < len(classes)
                cls = classes[sidx] if ok else SurfaceClass.OTHER
                key = None if key_prefix is None else key_prefix + json.dumps(surface, separators=(",", ":"))
                b.add_polygon(bidx, rings[0], rings[1:], cls, key=key)
        except _Malformed:
            b.skip("malformed_geometry")

    def _surfaces(self, gtype: str, bnd: Any, values: Any) -> Iterator[tuple[Any, Any]]:
        """(surface, semantic index) pairs of the exterior shell(s) of one geometry."""
        if not isinstance(bnd, list):
            raise _Malformed
        shells: list[tuple[Any, Any]] = []
        if gtype in ("MultiSurface", "CompositeSurface"):
            shells.append((bnd, values))
        else:
            solids = [(bnd, values)] if gtype == "Solid" else [(s, _at(values, i)) for i, s in enumerate(bnd)]
            for solid, svals in solids:
                if not isinstance(solid, list) or not solid:
                    raise _Malformed
                shells.append((solid[0], _at(svals, 0)))
                if len(solid) > 1:
                    self.builder.skip("solid_interior_shell", len(solid) - 1)
        for shell, vals in shells:
            if not isinstance(shell, list):
                raise _Malformed
            for i, surface in enumerate(shell):
                yield surface, _at(vals, i)

    def _rings(self, surface: Any, verts: np.ndarray) -> list[np.ndarray] | None:
        """3D rings of one surface (exterior first); None (counted) when it cannot be used."""
        if not isinstance(surface, list) or not surface:
            self.builder.skip("malformed_boundary")
            return None
        out = []
        n = len(verts)
        for ring in surface:
            try:
                idx = np.asarray(ring, dtype=np.int64)
            except (TypeError, ValueError, OverflowError):
                self.builder.skip("malformed_boundary")
                return None
            if idx.ndim != 1:
                self.builder.skip("malformed_boundary")
                return None
            if idx.size and (idx.min() < 0 or idx.max() >= n):
                self.builder.skip("bad_vertex_index")
                return None
            out.append(verts[idx])
        return out


# -- helpers --------------------------------------------------------------------------------------------
def _open_text(path: Path) -> IO[str]:
    with open(path, "rb") as f:
        magic = f.read(2)
    if magic == _GZIP_MAGIC:
        return gzip.open(path, "rt", encoding="utf-8-sig")
    return open(path, encoding="utf-8-sig")


def _loads(text: str, path: Path, line: int | None = None) -> Any:
    """``json.loads`` with a SourceError naming the line and column (``line``: the file line of ``text``)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        lineno = exc.lineno if line is None else line
        hint = " (the data ends early: truncated file?)" if exc.pos >= len(text.rstrip()) else ""
        problem = f"malformed JSON at line {lineno} column {exc.colno}: {exc.msg}{hint}"
        raise SourceError(path, problem) from None


def _declared_crs(meta: Any) -> str | None:
    if not isinstance(meta, dict):
        return None
    rs = meta.get("referenceSystem")
    if isinstance(rs, str) and rs.strip():
        return rs.strip()
    legacy = meta.get("crs")  # CityJSON 0.x: {"epsg": 7415}
    if isinstance(legacy, dict) and isinstance(legacy.get("epsg"), int):
        return f"EPSG:{legacy['epsg']}"
    return None


def _at(x: Any, i: int) -> Any:
    return x[i] if isinstance(x, list) and 0 <= i < len(x) else None


def _lod_value(v: Any) -> float | None:
    if isinstance(v, bool) or v is None:
        return None
    try:
        return float(str(v).strip().lower().removeprefix("lod"))
    except ValueError:
        return None


def _lod_arg(lod: str | float | None) -> float | None:
    if lod is None:
        return None
    v = _lod_value(lod)
    if v is None:
        raise CityGeoError(f"invalid LoD {lod!r}: expected a number such as 2 or 2.2")
    return v
