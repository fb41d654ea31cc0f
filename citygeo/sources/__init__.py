"""Loaders: every supported city-model format read into one :class:`citygeo.city.City`.

=================  ==========================================  =========================================
format             files                                       module
=================  ==========================================  =========================================
CityGML 1.0-3.0    ``.gml``, ``.gml.gz``, ``.xml``             :mod:`citygeo.sources.citygml`
CityJSON 1.1/2.0   ``.city.json``, ``.json``, ``.json.gz``,    :mod:`citygeo.sources.cityjson`
                   ``.city.jsonl`` (CityJSONSeq)
OBJ                ``.obj``, ``.obj.gz`` (+ ``.mtl``)          :mod:`citygeo.sources.obj`
OpenStreetMap      ``.osm``, ``.osm.bz2``, ``.osm.pbf``        :mod:`citygeo.sources.osm` + extrusion
footprints         ``.geojson``, ``.gpkg``, ``.parquet``,      :mod:`citygeo.sources.footprints`
                   ``.shp``                                    + extrusion
=================  ==========================================  =========================================

OSM and footprint files are read to footprints here (:func:`read_footprint_file`) and extruded to LoD1 on the
fly by :func:`citygeo.load.load_city` (:mod:`citygeo.extrude`); ``citygeo extrude`` writes the same result to a
CityJSON file once, to be reused. :func:`citygeo.load.load_city` is the one entry point for any file.

A new 3D format: a module here with ``load_<format>(path, crs=None) -> City`` (build the city with
:class:`citygeo.city.CityBuilder`), its suffixes in :func:`detect_format`, its branch in
:func:`citygeo.load.load_city`; a streaming reader for :mod:`citygeo.tiles` implements
:class:`citygeo.sources.stream.PolygonSink`'s producer side (see that module).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from pyproj import CRS

from citygeo.errors import CityGeoError, SourceError
from citygeo.sources.footprints import read_footprints
from citygeo.sources.osm import read_osm_buildings

FOOTPRINT_SUFFIXES = (".geojson", ".gpkg", ".parquet", ".geoparquet", ".shp", ".fgb")


def detect_format(path: str | Path) -> str:
    """One of ``citygml``, ``cityjson``, ``obj``, ``osm``, ``footprints`` from the file name."""
    name = Path(path).name.lower()
    for suffix in (".gz", ".bz2"):
        if name.endswith(suffix) and not name.endswith((".osm.bz2", ".osm.gz")):
            name = name[: -len(suffix)]
    if name.endswith((".gml", ".xml", ".citygml")):
        return "citygml"
    if name.endswith((".json", ".jsonl", ".cityjson")):
        return "cityjson"
    if name.endswith(".obj"):
        return "obj"
    if name.endswith((".osm", ".osm.bz2", ".osm.gz", ".pbf", ".o5m")):
        return "osm"
    if name.endswith(FOOTPRINT_SUFFIXES):
        return "footprints"
    raise SourceError(path, "unknown file type; supported: CityGML (.gml[.gz]), CityJSON (.city.json, "
                            ".city.jsonl), OBJ (.obj), OSM (.osm, .osm.bz2, .osm.pbf), footprints "
                            "(.geojson, .gpkg, .parquet, .shp)")


def check_source_files(sources: Iterable[str | Path]) -> list[Path]:
    """The source files as paths, each an existing file of a format citygeo reads (the check a stage makes before
    it writes anything); CityGeoError for none given, SourceError naming a missing or unknown file."""
    paths = [Path(p) for p in sources]
    if not paths:
        raise CityGeoError("no source files given")
    for p in paths:
        if not p.is_file():
            raise SourceError(p, "no such file")
        detect_format(p)
    return paths


def is_footprint_source(path: str | Path) -> bool:
    return detect_format(path) in ("osm", "footprints")


def read_footprint_file(path: str | Path, crs: str | CRS | None = None) -> Any:
    """The buildings of an OSM or footprint file as a GeoDataFrame (the one dispatcher over 2D formats);
    ``crs``: the footprint file's CRS where it declares none. A 3D city model is refused: it needs no extrusion."""
    fmt = detect_format(path)
    if fmt == "osm":
        return read_osm_buildings(path)
    if fmt == "footprints":
        return read_footprints(path) if crs is None else read_footprints(path, crs=crs)
    raise SourceError(path, "a 3D city model, not footprints: citygeo extrude reads OSM and footprint files "
                            "(.osm, .osm.pbf, .geojson, .gpkg, .parquet); give this file to citygeo aoi directly")
