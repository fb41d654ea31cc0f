"""CityGML 1.0 / 2.0 / 3.0 buildings read into a :class:`~citygeo.city.City`.

**Streaming.** The file (``.gml``, or gzip-compressed, recognised by its magic bytes) is read with
``lxml.etree.iterparse`` restricted to ``Building`` elements of the building module (any version) plus
the top-level members (``cityObjectMember``, ``appearanceMember``, ``gml:featureMember``) and
``gml:Envelope``. Each top-level ``Building`` is processed when it ends, with its whole subtree
(BuildingParts included) in memory; then it is cleared and every previous sibling on its ancestor path
is deleted, so memory is bounded by the largest building, not the file. The parser resolves no
entities, loads no DTD and uses no network (no XXE, no entity expansion; libxml2 rejects amplification
bombs).

**Geometry.** Every ``gml:Polygon`` (also ``PolygonPatch``, ``Triangle``, ``Rectangle``) under a building's
LoD geometry properties is read: ``boundedBy`` (3.0: ``boundary``) Wall/Roof/Ground/Closure/... surfaces
with ``lodNMultiSurface``, and ``lodNSolid`` / ``lodNMultiSurface`` / ``lodNGeometry`` directly on the
building or a BuildingPart. Rings are ``gml:exterior`` / ``gml:interior`` ``LinearRing``\\ s with
``gml:posList`` (``srsDimension`` from the element or its nearest ancestor, default 3; 2D rings get
z = 0), a sequence of ``gml:pos`` or ``gml:coordinates``. Interior rooms, interior installations and
furniture are left out. Each BuildingPart is merged into its building (:meth:`CityBuilder.add_part`).

**LoD.** The LoD of a polygon is the ``N`` of its nearest ``lodN...`` property. Per Building or
BuildingPart, the highest LoD present is used (LoD0 footprints only when nothing else is there), or the
``lod`` asked for; polygons of other LoDs are skipped (``skipped['other_lod_polygon']``).

**xlink.** ``xlink:href="#id"`` references (e.g. a ``lod2Solid`` whose surface members point at the
``boundedBy`` polygons, as in the Berlin model) are resolved inside the building when it ends. Each
polygon is added once: the loader keys polygons by ``gml:id`` (the builder dedups keys), so
``counts['polygons']`` is the number of distinct polygons with readable coordinates. A reference
makes its target count for the referencing LoD and lends it its surface semantics when the target has
none. References that do not resolve inside the building are counted (``skipped['unresolved_xlink']``).

**Semantics.** The nearest boundary surface (or opening) ancestor names the class, through
:func:`~citygeo.city.surface_class_from_name` as in the other loaders (Wall -> WALL, Roof and
OuterFloor -> ROOF, Ground -> GROUND; Closure, OuterCeiling, Window, Door -> OTHER). A polygon
with no boundary surface (a Solid or MultiSurface without ``boundedBy``) is classed by its normal,
assuming GML's outward orientation: within 15 degrees of vertical -> WALL, facing up -> ROOF, facing
down -> GROUND (``counts['polygons_classified_by_normal']``; ``gml:OrientableSurface orientation="-"``
flips the normal).

**CRS.** ``srsName`` is looked for on the file's ``gml:Envelope``, then on each Building (its Envelope
or any geometry: CityGML 1.0 has it on every MultiSurface, the Berlin 2.0 files only on the Building's
Envelope). The first one found is the model CRS (:func:`citygeo.crs.parse_crs`, which reduces compound
URNs to their horizontal part); ``crs_name`` keeps it raw. A building with an ``srsName`` naming a
different CRS is skipped and counted (``skipped['conflicting_srs']``): citygeo does not mix CRSs. An
explicit ``crs`` argument overrides the file and disables the check. No ``srsName`` and no argument
leaves ``City.crs`` ``None`` for the caller to decide.

**Attributes.** ``gml:id`` is the building's source id (else ``building_<n>``); ``measuredHeight``
(3.0: ``con:height/con:Height/con:value``, the measured one first) is handed to the builder as the
measured height; ``function``, ``usage``, ``class``, ``roofType``, ``yearOfConstruction``,
``storeysAboveGround`` and ``gml:name`` are kept as strings in ``attributes`` under their CityGML names,
plus ``lod``.

**Bad input.** Malformed or truncated XML raises :class:`SourceError` with the line; a document that is
not CityGML raises :class:`SourceError` saying so; a CityGML file without buildings gives an empty city
(``counts['city_objects']`` and ``skipped['non_building_object']`` say what was there). Polygons with
unparseable coordinates (non-numbers, NaN, a count not a multiple of the dimension) are skipped
(``skipped['bad_coordinates']``); degenerate, non-planar and self-intersecting ones are the builder's.

Size: one streaming reader for CityGML 1.0, 2.0 and 3.0 (LoD selection, CRS, repairs), one pass over the XML.
"""

from __future__ import annotations

import gzip
import re
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from lxml import etree
from pyproj import CRS

from citygeo.city import City, CityBuilder, SurfaceClass, surface_class_from_name
from citygeo.crs import crs_label, parse_crs
from citygeo.errors import CRSError, SourceError
from citygeo.facets import newell_normal

__all__ = ["load_citygml", "sniff_citygml"]

GML_NS = ("http://www.opengis.net/gml", "http://www.opengis.net/gml/3.2")
XLINK_HREF = "{http://www.w3.org/1999/xlink}href"
_GML_PREFIXES = tuple(f"{{{ns}}}" for ns in GML_NS)
_GML_ID = tuple(f"{{{ns}}}id" for ns in GML_NS)
VERSIONS = ("1.0", "2.0", "3.0")
_CITYGML_NS = re.compile(r"^http://www\.opengis\.net/citygml/(?:([a-z]+)/)?(\d\.\d)$")

_BUILDING_TAGS = tuple(f"{{http://www.opengis.net/citygml/building/{v}}}Building" for v in VERSIONS)
_MEMBER_TAGS = (
    *(f"{{http://www.opengis.net/citygml/{v}}}cityObjectMember" for v in VERSIONS),
    *(f"{{http://www.opengis.net/citygml/appearance/{v}}}appearanceMember" for v in VERSIONS[:2]),
    "{http://www.opengis.net/citygml/3.0}appearanceMember",
    *(f"{{{ns}}}featureMember" for ns in GML_NS),
)
_ORIENTABLE_TAGS = tuple(f"{{{ns}}}OrientableSurface" for ns in GML_NS)
_ENVELOPE_TAGS = tuple(f"{{{ns}}}Envelope" for ns in GML_NS)
_POLYGON_TAGS = tuple(f"{{{ns}}}{n}" for ns in GML_NS for n in ("Polygon", "PolygonPatch", "Triangle",
                                                                   "Rectangle"))
_SRS_NAMES = etree.XPath(".//@srsName", smart_strings=False)
_HREFS = etree.XPath(".//*[@xlink:href]", namespaces={"xlink": "http://www.w3.org/1999/xlink"})
_WITH_IDS = etree.XPath(".//*[@g:id or @g32:id]", namespaces={"g": GML_NS[0], "g32": GML_NS[1]})
_PARSER_OPTIONS = {"resolve_entities": False, "no_network": True, "load_dtd": False, "huge_tree": True}

#: Boundary surfaces (1.0/2.0 ``bldg:``, 3.0 ``con:``) and openings, by local name; their class is
#: :func:`~citygeo.city.surface_class_from_name`'s, shared with the other loaders.
_SURFACES = frozenset({
    "WallSurface", "ClosureSurface", "RoofSurface", "GroundSurface", "OuterCeilingSurface",
    "OuterFloorSurface", "Window", "Door", "WindowSurface", "DoorSurface",
})
#: Interior features whose geometry is not part of the building's outer shell.
_INTERIOR = frozenset({
    "Room", "BuildingRoom", "IntBuildingInstallation", "BuildingFurniture", "interiorRoom",
    "interiorFurniture", "interiorBuildingInstallation", "buildingRoom", "buildingFurniture",
    "InteriorWallSurface", "CeilingSurface", "FloorSurface",
})
_PART = "BuildingPart"
_ATTRIBUTES = ("function", "usage", "class", "roofType", "yearOfConstruction", "storeysAboveGround")
#: Within this |n_z| of vertical a polygon without semantics is a wall (15 degrees).
WALL_MAX_NZ = float(np.sin(np.radians(15.0)))


# -- file access ------------------------------------------------------------------------------------------
@contextmanager
def _open(path: Path) -> Iterator[IO[bytes]]:
    """The file's bytes, decompressed when it starts with the gzip magic."""
    try:
        with open(path, "rb") as fh:
            gz = fh.read(2) == b"\x1f\x8b"
    except FileNotFoundError:
        raise SourceError(path, "no such file") from None
    except OSError as exc:
        raise SourceError(path, f"cannot read: {exc}") from None
    with (gzip.open(path, "rb") if gz else open(path, "rb")) as fh:
        yield fh  # type: ignore[misc]


def _read_errors(path: Path, exc: Exception) -> SourceError:
    if isinstance(exc, etree.XMLSyntaxError):
        line = exc.lineno or exc.position[0]
        msg = re.sub(r",? line \d+, column \d+.*$", "", (exc.msg or str(exc)).strip())
        return SourceError(path, f"malformed XML{f' at line {line}' if line else ''}: {msg}")
    if isinstance(exc, EOFError):
        return SourceError(path, "truncated gzip file")
    return SourceError(path, f"cannot read: {exc}")


_READ_ERRORS = (etree.XMLSyntaxError, EOFError, gzip.BadGzipFile, zlib.error, OSError)


# -- sniffing ---------------------------------------------------------------------------------------------
def _root_info(path: Path) -> tuple[str, dict[str, str]]:
    """Root tag and the namespaces declared up to the root element."""
    namespaces: dict[str, str] = {}
    root_tag = ""
    with _open(path) as fh:
        try:
            for event, item in etree.iterparse(fh, events=("start-ns", "start"), **_PARSER_OPTIONS):
                if event == "start-ns":
                    prefix, uri = item  # type: ignore[misc]
                    namespaces[prefix] = uri
                else:
                    root_tag = item.tag  # type: ignore[union-attr]
                    break
        except _READ_ERRORS as exc:
            raise _read_errors(path, exc) from None
    return root_tag, namespaces


def _citygml_version(root_tag: str, namespaces: dict[str, str]) -> tuple[bool, str | None]:
    uris = list(namespaces.values())
    if root_tag.startswith("{"):
        uris.append(root_tag[1:root_tag.index("}")])
    module_versions: dict[str | None, str] = {}
    for uri in uris:
        m = _CITYGML_NS.match(uri)
        if m:
            module_versions.setdefault(m.group(1), m.group(2))
    is_citygml = bool(module_versions) or _local(root_tag) == "CityModel"
    version = module_versions.get("building") or module_versions.get(None) or next(
        iter(module_versions.values()), None)
    return is_citygml, version


def sniff_citygml(path: str | Path) -> tuple[str, str | None]:
    """``("citygml", version)`` from the namespaces declared at the root, ``("xml", None)`` for other XML.

    The version is the building module's (``1.0``, ``2.0``, ``3.0``), else the core module's. Raises
    :class:`SourceError` for a file that is not well-formed XML.
    """
    root_tag, namespaces = _root_info(Path(path))
    is_citygml, version = _citygml_version(root_tag, namespaces)
    return ("citygml", version) if is_citygml else ("xml", None)


# -- loading ----------------------------------------------------------------------------------------------
def load_citygml(path: str | Path, crs: str | CRS | None = None, *, lod: int | None = None) -> City:
    """Load the buildings of a CityGML 1.0 / 2.0 / 3.0 file (``.gml`` or gzip) into a :class:`City`.

    ``crs`` overrides the file's ``srsName``; ``lod`` picks one LoD instead of each building's highest.
    See the module docstring for what is read and counted.
    """
    path = Path(path)
    root_tag, namespaces = _root_info(path)
    is_citygml, version = _citygml_version(root_tag, namespaces)
    if not is_citygml:
        ns = root_tag[1:root_tag.index("}")] if root_tag.startswith("{") else "no namespace"
        raise SourceError(path, f"not a CityGML file: the root element is <{_local(root_tag)}> ({ns}) and "
                                "no CityGML namespace is declared")
    builder = CityBuilder(path, "citygml", version)
    GMLReader(path, builder, crs, lod).read()
    return builder.build()


def stream_citygml(path: str | Path, sink: Any, crs: str | CRS | None = None, *, lod: int | None = None) -> None:
    """Read a CityGML file into ``sink`` (a :class:`citygeo.sources.stream.PolygonSink`), building by building;
    ``sink.version`` is set from the file's namespace."""
    path = Path(path)
    kind, version = sniff_citygml(path)
    if kind != "citygml":
        raise SourceError(path, "not a CityGML file: no CityGML namespace is declared")
    sink.version = version
    GMLReader(path, sink, crs, lod).read()


@dataclass
class _Poly:
    """A polygon of the building being read, with what its context says about it."""

    el: etree._Element
    key: str | None
    feature: int
    lods: set[int] = field(default_factory=set)
    surface: etree._Element | None = None  # nearest boundary surface (own, else a referrer's)
    excluded: bool = False


class GMLReader:
    """Streams one file into a :class:`CityBuilder`."""

    def __init__(self, path: Path, builder: CityBuilder, crs: str | CRS | None, lod: int | None) -> None:
        self.path = path
        self.builder = builder
        self.lod = lod
        self.override = parse_crs(crs) if crs is not None else None
        if self.override is not None:
            builder.crs = self.override
        self._crs_cache: dict[str, bool] = {}  # srsName -> same CRS as the model's
        self._n_buildings = 0

    # -- streaming -------------------------------------------------------------------------------------
    def read(self) -> None:
        depth = 0
        tags = (*_BUILDING_TAGS, *_MEMBER_TAGS, *_ENVELOPE_TAGS)
        with _open(self.path) as fh:
            try:
                for event, el in etree.iterparse(fh, events=("start", "end"), tag=tags, **_PARSER_OPTIONS):
                    tag = el.tag
                    if tag in _BUILDING_TAGS:
                        if event == "start":
                            depth += 1
                            continue
                        depth -= 1
                        if depth == 0:
                            self._building(el)
                            _release(el)
                    elif event == "start":
                        continue
                    elif tag in _ENVELOPE_TAGS:
                        if depth == 0 and self.builder.crs_name is None and el.get("srsName"):
                            self._srs_ok([el.get("srsName")])
                    elif depth == 0:  # a top-level member
                        if tag.endswith("cityObjectMember") or tag.endswith("featureMember"):
                            for child in el:
                                if not isinstance(child.tag, str):
                                    continue
                                self.builder.counts["city_objects"] += 1
                                if child.tag not in _BUILDING_TAGS:
                                    self.builder.skip("non_building_object")
                        _release(el)
            except _READ_ERRORS as exc:
                raise _read_errors(self.path, exc) from None
        if self.builder.crs_name is None and self.override is not None:
            self.builder.crs_name = crs_label(self.override)

    # -- CRS ---------------------------------------------------------------------------------------------
    def _srs_ok(self, names: list[str]) -> bool:
        """Record the first srsName; False when one of ``names`` is a CRS other than the model's."""
        ok = True
        for name in names:
            same = self._crs_cache.get(name)
            if same is None:
                if self.builder.crs_name is None:
                    self.builder.crs_name = name
                if self.override is not None:
                    same = True
                else:
                    try:
                        parsed = parse_crs(name)
                    except CRSError as exc:
                        raise CRSError(f"{self.path}: {exc}") from None
                    if self.builder.crs is None:
                        self.builder.crs = parsed
                    same = parsed is None or parsed == self.builder.crs
                self._crs_cache[name] = same
            ok = ok and same
        return ok

    # -- one building ------------------------------------------------------------------------------------
    def _building(self, b: etree._Element) -> None:
        builder = self.builder
        self._n_buildings += 1
        builder.counts["buildings_read"] += 1
        if not self._srs_ok(list(dict.fromkeys(n for n in _SRS_NAMES(b) if n))):
            builder.skip("conflicting_srs")
            return
        source_id = _gml_id(b) or f"building_{self._n_buildings - 1}"
        height, attributes = _attributes(b)
        polys, parts = self._collect(b)
        chosen = self._choose_lods(polys)
        attributes["lod"] = max(chosen.values()) if chosen else None
        bidx = builder.add_building(source_id, measured_height=height, attributes=attributes)
        for _ in range(len(parts) - 1):
            builder.add_part(bidx)
        self._add_polygons(bidx, polys, chosen)

    def _collect(self, b: etree._Element) -> tuple[dict[object, _Poly], list[etree._Element]]:
        """Polygons of the building by key (gml:id, else the element), in document order."""
        parts = [b, *b.iter(*(t[:-len("Building")] + _PART for t in _BUILDING_TAGS))]
        part_index = {p: i for i, p in enumerate(parts)}
        polys: dict[object, _Poly] = {}
        for el in b.iter(*_POLYGON_TAGS):
            key = _gml_id(el)
            lod, surface, part, excluded = _context(el, b)
            polys[key or el] = _Poly(el, key, part_index.get(part, 0), {lod} if lod is not None else set(),
                                     surface, excluded)
        refs = [r for r in _HREFS(b) if _is_geometry_ref(r)]
        if refs:
            ids = {_gml_id(e): e for e in _WITH_IDS(b)}
            for ref in refs:
                self._resolve(ref, ids, polys, b)
        return polys, parts

    def _resolve(self, ref: etree._Element, ids: dict[str | None, etree._Element],
                 polys: dict[object, _Poly], b: etree._Element) -> None:
        builder = self.builder
        href = ref.get(XLINK_HREF, "").strip()
        target = ids.get(href[1:]) if href.startswith("#") else None
        if target is None:
            builder.skip("unresolved_xlink")
            return
        builder.counts["xlink_references"] += 1
        lod, surface, _, excluded = _context(ref, b, include_self=True)
        stack, seen = [target], set()
        while stack:
            t = stack.pop()
            tid = _gml_id(t)
            if tid in seen:
                continue
            seen.add(tid)
            targets = [t] if t.tag in _POLYGON_TAGS else list(t.iter(*_POLYGON_TAGS))
            for p in targets:
                entry = polys.get(_gml_id(p) or p)
                if entry is None:
                    continue
                builder.counts["xlink_polygons"] += 1
                if lod is not None:
                    entry.lods.add(lod)
                if entry.surface is None:
                    entry.surface = surface
                entry.excluded = entry.excluded and excluded
            for nested in t.iter():
                nested_href = nested.get(XLINK_HREF, "").strip()
                if nested is not t and nested_href.startswith("#") and _is_geometry_ref(nested):
                    nt = ids.get(nested_href[1:])
                    if nt is not None:
                        stack.append(nt)

    def _choose_lods(self, polys: dict[object, _Poly]) -> dict[int, int]:
        """The LoD to use per feature (0 = the Building, then its BuildingParts)."""
        available: dict[int, set[int]] = {}
        for p in polys.values():
            if not p.excluded:
                available.setdefault(p.feature, set()).update(p.lods)
        if self.lod is not None:
            return {f: self.lod for f, lods in available.items() if self.lod in lods}
        return {f: max(lods) for f, lods in available.items() if lods}

    def _add_polygons(self, bidx: int, polys: dict[object, _Poly], chosen: dict[int, int]) -> None:
        builder = self.builder
        counts = builder.counts
        surfaces: set[etree._Element] = set()
        for p in polys.values():
            if p.excluded:
                builder.skip("interior_polygon")
                continue
            if not p.lods:
                builder.skip("polygon_outside_lod_geometry")
                continue
            if chosen.get(p.feature) not in p.lods:
                builder.skip("other_lod_polygon")
                continue
            rings = _rings(p.el)
            if rings is None:
                builder.skip("bad_coordinates")
                continue
            if not rings:
                builder.skip("polygon_without_exterior")
                continue
            if p.surface is not None:
                cls = _surface_class(p.surface)
            else:
                cls = _class_from_normal(rings[0], _reversed(p.el))
                counts["polygons_classified_by_normal"] += 1
            if builder.add_polygon(bidx, rings[0], rings[1:], cls, key=p.key):
                label = cls.name.lower()
                counts[f"{label}_polygons"] += 1
                counts["interior_rings"] += len(rings) - 1
                if p.surface is not None and p.surface not in surfaces:
                    surfaces.add(p.surface)
                    counts[f"{label}_surfaces"] += 1


def _release(el: etree._Element) -> None:
    """Clear a processed element and drop what came before it on its ancestor path."""
    el.clear(keep_tail=False)
    node: etree._Element | None = el
    while node is not None:
        parent = node.getparent()
        if parent is None:
            break
        while node.getprevious() is not None:
            del parent[0]
        node = parent


# -- element helpers --------------------------------------------------------------------------------------
def _local(tag: object) -> str:
    return tag.rpartition("}")[2] if isinstance(tag, str) else ""


def _gml_id(el: etree._Element) -> str | None:
    return el.get(_GML_ID[0]) or el.get(_GML_ID[1])


def _is_geometry_ref(el: etree._Element) -> bool:
    """An href that stands for geometry: a GML property, a CityGML ``lodN...`` or boundary property."""
    tag = el.tag
    if not isinstance(tag, str):
        return False
    ns, _, name = tag[1:].rpartition("}")
    return ns in GML_NS or (name.startswith("lod") and name[3:4].isdigit()) or name in ("boundedBy",
                                                                                          "boundary")


def _context(el: etree._Element, stop: etree._Element, include_self: bool = False
             ) -> tuple[int | None, etree._Element | None, etree._Element, bool]:
    """(LoD, nearest boundary surface, nearest Building(Part), inside an interior feature) of ``el``."""
    lod: int | None = None
    surface = None
    part = stop
    excluded = False
    chain = el.iterancestors()
    if include_self:
        chain = (x for first in ([el], chain) for x in first)
    for anc in chain:
        if anc is stop:
            break
        tag = anc.tag
        name = _local(tag)
        if name.startswith("lod") and name[3:4].isdigit():
            if lod is None:
                lod = int(name[3])
        elif name in _INTERIOR:
            excluded = True
        elif surface is None and (name in _SURFACES or _is_ade_surface(name, tag)):
            surface = anc
        elif name == _PART and part is stop:
            part = anc
    return lod, surface, part, excluded


def _is_ade_surface(name: str, tag: str) -> bool:
    """A boundary surface this module does not list (an ADE's): ``...Surface`` outside GML."""
    return name.endswith("Surface") and name != "TexturedSurface" and not tag.startswith(_GML_PREFIXES)


def _surface_class(surface: etree._Element) -> SurfaceClass:
    return surface_class_from_name(_local(surface.tag))


def _attributes(b: etree._Element) -> tuple[float | None, dict[str, object]]:
    height: float | None = None
    attrs: dict[str, object] = {}
    for child in b:
        name = _local(child.tag)
        if name == "measuredHeight":
            height = _float(child.text)
        elif name in _ATTRIBUTES or name == "name":
            text = (child.text or "").strip()
            if text and name not in attrs:
                attrs[name] = text
        elif name == "height":  # CityGML 3.0 con:height/con:Height
            for h in child:
                values = {_local(c.tag): (c.text or "").strip() for c in h}
                v = _float(values.get("value"))
                if v is not None and (height is None or values.get("status") == "measured"):
                    height = v
    if height is not None:
        attrs["measuredHeight"] = height
    return height, attrs


def _float(text: str | None) -> float | None:
    try:
        v = float(text) if text is not None else None
    except ValueError:
        return None
    return v if v is not None and np.isfinite(v) else None


# -- coordinates ------------------------------------------------------------------------------------------
def _rings(poly: etree._Element) -> list[np.ndarray] | None:
    """Exterior then interior rings as (n, 3) arrays; None if coordinates are bad, [] if no exterior."""
    exterior = None
    interiors = []
    for child in poly:
        name = _local(child.tag)
        if name in ("exterior", "outerBoundaryIs"):
            exterior = child
        elif name in ("interior", "innerBoundaryIs"):
            interiors.append(child)
    if exterior is None:
        return []
    dim = _inherited_dim(poly)
    out = []
    for boundary in (exterior, *interiors):
        ring = next((c for c in boundary if _local(c.tag) == "LinearRing"), None)
        coords = _ring_coords(ring, dim) if ring is not None else None
        if coords is None:
            return None
        out.append(coords)
    return out


def _inherited_dim(el: etree._Element) -> int:
    for node in (el, *el.iterancestors()):
        d = node.get("srsDimension")
        if d is not None:
            try:
                return int(d)
            except ValueError:
                return 3
    return 3


def _ring_coords(ring: etree._Element, dim: int) -> np.ndarray | None:
    values: list[str] = []
    for c in ring:
        name = _local(c.tag)
        if name == "posList":
            d = c.get("srsDimension") or c.get("dimension")
            dim = int(d) if d and d.isdigit() else dim
            values = (c.text or "").split()
            break
        if name == "pos":
            p = (c.text or "").split()
            d = c.get("srsDimension")
            dim = int(d) if d and d.isdigit() else (len(p) if not values else dim)
            if len(p) != dim:
                return None
            values.extend(p)
        elif name == "coordinates":
            cs, ts = c.get("cs", ","), c.get("ts", " ")
            dec = c.get("decimal", ".")
            tuples = [t for t in (c.text or "").strip().split(ts if ts.strip() else None) if t]
            split = [t.replace(dec, ".").split(cs) if dec != "." else t.split(cs) for t in tuples]
            if not split or len({len(t) for t in split}) != 1:
                return None
            dim = len(split[0])
            values = [v for t in split for v in t]
            break
    if dim < 2 or not values or len(values) % dim:
        return None
    try:
        arr = np.array(values, dtype=np.float64).reshape(-1, dim)
    except ValueError:
        return None
    if not np.isfinite(arr).all():
        return None
    if dim == 2:
        return np.column_stack([arr, np.zeros(len(arr))])
    return arr[:, :3]


def _reversed(el: etree._Element) -> bool:
    """Whether an odd number of ``gml:OrientableSurface orientation="-"`` wrap ``el``."""
    flips = sum(1 for a in el.iterancestors(*_ORIENTABLE_TAGS) if a.get("orientation") == "-")
    return flips % 2 == 1


def _class_from_normal(ring: np.ndarray, reversed_: bool = False) -> SurfaceClass:
    n = -newell_normal(ring) if reversed_ else newell_normal(ring)
    length = float(np.linalg.norm(n))
    if length == 0.0:
        return SurfaceClass.OTHER
    nz = n[2] / length
    if abs(nz) <= WALL_MAX_NZ:
        return SurfaceClass.WALL
    return SurfaceClass.ROOF if nz > 0 else SurfaceClass.GROUND


