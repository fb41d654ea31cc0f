"""The public streaming interface of the 3D readers: buildings pushed into a sink as they are read.

A reader builds a city by calling a *sink*: :class:`citygeo.city.CityBuilder` is the sink that keeps
everything (``load_citygml``, ``load_cityjson``); :mod:`citygeo.tiles` passes its own sink, which routes each
building to its tile as soon as it ends, so a city larger than memory is read once. A sink implements
:class:`PolygonSink`; :func:`stream_buildings` feeds one file to it:

* CityGML is read building by building: a building ends at the next :meth:`PolygonSink.add_building` (and
  at the end of the file);
* CityJSON (and each feature of CityJSONSeq) ends its buildings with :meth:`PolygonSink.end_buildings`,
  since parts may come before their building.

After the call the sink's ``version``, ``crs`` and ``crs_name`` describe the file and its ``counts`` and
``skipped`` say what was read and what was left out. A new streaming format: a ``stream_<format>(path, sink,
crs)`` function in its reader module that makes these calls, and its branch here.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from pyproj import CRS

from citygeo.city import SurfaceClass
from citygeo.errors import SourceError
from citygeo.sources import detect_format
from citygeo.sources.citygml import stream_citygml
from citygeo.sources.cityjson import stream_cityjson


class SourceRecord:
    """What a sink records of the source it is fed (the data attributes of :class:`PolygonSink`): its version,
    CRS, counts, and what was skipped or repaired; a base for sinks other than :class:`citygeo.city.CityBuilder`."""

    def __init__(self) -> None:
        self.version: str | None = None
        self.crs: CRS | None = None
        self.crs_name: str | None = None
        self.counts: Counter[str] = Counter()
        self.skipped: Counter[str] = Counter()
        self.repaired: Counter[str] = Counter()

    def skip(self, reason: str, n: int = 1) -> None:
        self.skipped[reason] += n


class PolygonSink(Protocol):
    """What a streaming reader calls (the loader side of :class:`citygeo.city.CityBuilder`)."""

    version: str | None
    crs: CRS | None
    crs_name: str | None
    counts: Counter[str]
    skipped: Counter[str]
    repaired: Counter[str]

    def add_building(self, source_id: str, *, measured_height: float | None = None,
                     attributes: dict[str, Any] | None = None) -> int:
        """Start a building; returns its index for :meth:`add_polygon` and :meth:`add_part`."""
        ...

    def add_part(self, building: int) -> None:
        """Count one ``BuildingPart`` of ``building``."""
        ...

    def skip(self, reason: str, n: int = 1) -> None:
        """Count ``n`` things left out, by reason."""
        ...

    def add_polygon(self, building: int, exterior: np.ndarray, interiors: list[np.ndarray] | tuple = (),
                    surface: SurfaceClass | int = SurfaceClass.OTHER, key: str | None = None) -> bool:
        """One planar polygon (rings of (n, 3) coordinates) of ``building``; False where it was refused."""
        ...

    def end_buildings(self) -> None:
        """Every building started so far is complete."""
        ...


STREAMED_FORMATS = ("citygml", "cityjson")


def stream_buildings(path: str | Path, sink: PolygonSink, crs: CRS | None = None) -> str:
    """Read the CityGML or CityJSON file at ``path`` into ``sink`` (``crs``: where the file declares none);
    returns the format. Other formats are refused: they are not read in a stream."""
    path = Path(path)
    fmt = detect_format(path)
    if fmt == "citygml":
        stream_citygml(path, sink, crs)
    elif fmt == "cityjson":
        stream_cityjson(path, sink, crs)
    else:
        raise SourceError(path, f"{fmt} files are not read in a stream (only {', '.join(STREAMED_FORMATS)})")
    sink.end_buildings()
    return fmt
