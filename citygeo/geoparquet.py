"""GeoParquet as citygeo writes it: one geometry encoding (WKB) and the GIS heading beside the yaw.

* **Encoding.** Every GeoParquet file (``buildings.parquet``, the bundle's and the dataset's
  ``poses.parquet``) stores its geometry as WKB, geopandas' default and the encoding of GeoParquet 1.0:
  GDAL before 3.8 (and so many QGIS installs) cannot read GeoParquet 1.1's native ``point`` encoding.
  The points of a pose table are two float columns (``x``, ``y``) anyway, so nothing is gained from the
  native encoding; WKB costs 21 bytes a point before compression.
* **Heading.** ``yaw_deg`` is the camera's direction counter-clockwise from east (the maths convention the
  renderer uses); ``heading_deg`` is the same direction clockwise from north (the GIS / compass convention):
  ``heading = (90 - yaw) mod 360``. Yaw 0 (east) is heading 90, yaw 90 (north) heading 0.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

ENCODING = "WKB"


def heading_from_yaw(yaw_deg: Any) -> np.ndarray:
    """Clockwise-from-north heading in [0, 360) of a counter-clockwise-from-east yaw (degrees)."""
    return np.mod(90.0 - np.asarray(yaw_deg, np.float64), 360.0)


def with_heading(table: Any, yaw: str = "yaw_deg", heading: str = "heading_deg") -> Any:
    """``table`` with column ``heading`` (from column ``yaw``) right after ``yaw``; replaced if present."""
    if yaw not in table.columns:
        return table
    table = table.drop(columns=heading) if heading in table.columns else table.copy()
    table.insert(table.columns.get_loc(yaw) + 1, heading, heading_from_yaw(table[yaw].to_numpy()))
    return table


def write_geoparquet(frame: Any, path: str | Path) -> None:
    """Write a GeoDataFrame as GeoParquet with WKB geometry (the one encoding citygeo uses)."""
    frame.to_parquet(path, geometry_encoding=ENCODING.lower())
