"""LoD1 city from building footprints: OSM outlines and parts (or any footprint file) extruded to blocks.

* :mod:`citygeo.extrude.heights`: the height rules (tags to base and top of every row) and their defaults;
* :mod:`citygeo.extrude.solids`: footprints to closed meshes (Simple 3D Buildings parts, manifold3d),
  :func:`extrude` (a GeoDataFrame to a :class:`~citygeo.city.City`);
* :mod:`citygeo.extrude.files`: ``citygeo extrude`` (files in, CityJSON and GLB out).
"""

from citygeo.extrude.files import extrude_files, read_buildings
from citygeo.extrude.heights import DEFAULT_LEVELS, HeightRules, building_heights, parse_length, parse_levels
from citygeo.extrude.solids import choose_crs, extrude, planar_groups, watertight

__all__ = ["DEFAULT_LEVELS", "HeightRules", "building_heights", "choose_crs", "extrude", "extrude_files",
           "parse_length", "parse_levels", "planar_groups", "read_buildings", "watertight"]
