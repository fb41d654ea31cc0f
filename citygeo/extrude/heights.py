"""Height rules of the extrusion: the base and top of every footprint row, from its OSM tags.


Height rules
------------
Every footprint row (outline or ``building:part``) gets a base (``min_height``) and a top (``height``),
in metres above the ground (the ground is z = 0: OSM has no terrain). The first rule that applies wins;
the rule's name is kept as ``source`` and counted in the summary.

Top (``height``):

``height``
    the ``height`` tag (Simple 3D Buildings: ground to the top of the roof).
``building:height``
    the older ``building:height`` tag, where ``height`` is missing.
``levels``
    ``building:levels`` x ``level_height``, plus the roof: ``roof:height`` if tagged, else
    ``roof:levels`` x ``roof_level_height``. ``building:levels`` counts every level above ground,
    including those a part skips with ``building:min_level`` (Simple 3D Buildings).
``roof_only``
    no ``height`` and no levels, but ``min_height`` and ``roof:height`` are tagged: a part that is only a
    roof (domes, spires on a base): top = ``min_height`` + ``roof:height``.
``inherited``
    a ``building:part`` with none of the above takes its outline's top when the outline has one from a
    tag (OSM2World does the same: parts inherit the tags they lack from their building).
``type_default``
    nothing tagged: :data:`DEFAULT_LEVELS` levels for the building type (``building:part`` value, else
    the ``building`` value, else the outline's ``building`` value) x ``level_height``, plus a tagged roof.
``fallback_default``
    nothing tagged and a type not in :data:`DEFAULT_LEVELS`: ``fallback_levels`` x ``level_height``.

A defaulted top is at least one level above the base.

Base (``min_height``), reported as ``min_source``:

``min_height``
    the ``min_height`` tag.
``min_level``
    ``building:min_level`` x ``level_height``.
``ground``
    0.

Lengths are parsed as OSM writes them: ``12``, ``12.5``, ``12 m``, ``12,5`` (decimal comma), feet
``40'``, ``40 ft``, ``12'6"``. Values that cannot be parsed (or are negative) are ignored, the next
rule is used and the key is counted in ``unparsable:<key>``. A row whose top is not above its base
(e.g. ``min_height=10`` with ``height=8``) is skipped (``height_not_above_min_height``).

Defaults and where they come from
---------------------------------
* ``level_height = 3.0`` m: OSM Buildings (osmbuildings.org) counts 3 m per level; OSM2World uses 2.5 m
  and OpenMapTiles' ``render_height`` 3.66 m, so 3 m is the middle of common OSM-3D practice.
* ``roof_level_height``: the same as ``level_height`` unless set.
* ``fallback_levels = 3``: OSM2World's default for a building type it does not know.
* :data:`DEFAULT_LEVELS` by ``building`` type: one level for the small single-storey types
  (garage, garages, carport, shed, hut, cabin, greenhouse, roof: OSM2World's one-level types; kiosk,
  toilets, service, guardhouse, pavilion, bungalow, static_caravan, container, bunker, shelter: small
  single-storey structures as the OSM wiki's Key:building describes them); two for single-family
  houses (house, detached, semidetached_house, terrace, farm); ``apartments`` 5 (the median of tagged
  ``building:levels`` of apartment buildings is 6 in the Berlin-Mitte extract (84 tagged) and 5 in the
  Helsinki extract (24 tagged)).
  Everything else falls back to 3 levels.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from citygeo.errors import CityGeoError
from citygeo.sources.osm import TAG_KEYS

#: Levels by ``building`` / ``building:part`` type when nothing is tagged (see the module docstring).
DEFAULT_LEVELS: dict[str, float] = {
    # single storey (OSM2World one-level types, then OSM wiki Key:building small structures)
    "garage": 1, "garages": 1, "carport": 1, "shed": 1, "hut": 1, "cabin": 1, "greenhouse": 1, "roof": 1,
    "kiosk": 1, "toilets": 1, "service": 1, "guardhouse": 1, "pavilion": 1, "bungalow": 1,
    "static_caravan": 1, "container": 1, "bunker": 1, "shelter": 1,
    # single-family houses
    "house": 2, "detached": 2, "semidetached_house": 2, "terrace": 2, "farm": 2,
    # apartment blocks (median of the tagged ones in the shipped Berlin-Mitte and Helsinki extracts)
    "apartments": 5,
}

@dataclass
class HeightRules:
    """Height rules and Simple 3D Buildings thresholds (module docstring: meaning and sources)."""

    level_height: float = 3.0
    roof_level_height: float | None = None  # None: level_height
    default_levels: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_LEVELS))
    fallback_levels: float = 3.0
    inherit_from_outline: bool = True
    fill_under_parts: bool = True
    part_min_overlap: float = 0.5
    remainder_min_fraction: float = 0.1
    remainder_min_area: float = 10.0
    sliver_width: float = 0.5

    def __post_init__(self) -> None:
        checks = {"level_height": (self.level_height > 0, "> 0 m"),
                  "fallback_levels": (self.fallback_levels > 0, "> 0"),
                  "roof_level_height": (self.roof_level >= 0, ">= 0 m"),
                  "remainder_min_area": (self.remainder_min_area >= 0, ">= 0 m²"),
                  "sliver_width": (self.sliver_width >= 0, ">= 0 m"),
                  "part_min_overlap": (0 <= self.part_min_overlap <= 1, "within 0..1"),
                  "remainder_min_fraction": (0 <= self.remainder_min_fraction <= 1, "within 0..1")}
        for name, (ok, rule) in checks.items():
            value = getattr(self, name)
            if not ok or not math.isfinite(value if value is not None else 0.0):
                raise CityGeoError(f"bad {name.replace('_', ' ')} {value!r}: must be {rule}")

    @property
    def roof_level(self) -> float:
        return self.level_height if self.roof_level_height is None else self.roof_level_height


# -- parsing -------------------------------------------------------------------------------------------
_METRIC = re.compile(r"^([+-]?\d+(?:[.,]\d+)?|[+-]?[.,]\d+)\s*(m|meters?|metres?)?$", re.IGNORECASE)
_FEET = re.compile(
    r"^(\d+(?:\.\d+)?)\s*(?:'|ft|feet|foot)\s*(?:(\d+(?:\.\d+)?)\s*(?:\"|''|in|inch|inches))?$", re.IGNORECASE)
_INCHES = re.compile(r"^(\d+(?:\.\d+)?)\s*(?:\"|in|inch|inches)$", re.IGNORECASE)


def _missing(value: Any) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value)) or (
        isinstance(value, str) and not value.strip())


def parse_length(value: Any) -> float | None:
    """Metres from an OSM length (``12``, ``12.5 m``, ``12,5``, ``40'``, ``12'6"``); None if missing.

    Raises ``ValueError`` for values that are present but not a non-negative length.
    """
    if _missing(value):
        return None
    if isinstance(value, int | float | np.integer | np.floating):
        out = float(value)
    else:
        text = str(value).strip()
        if m := _METRIC.match(text):
            out = float(m.group(1).replace(",", "."))
        elif m := _FEET.match(text):
            out = float(m.group(1)) * 0.3048 + (float(m.group(2)) * 0.0254 if m.group(2) else 0.0)
        elif m := _INCHES.match(text):
            out = float(m.group(1)) * 0.0254
        else:
            raise ValueError(f"not a length: {value!r}")
    if not math.isfinite(out) or out < 0:
        raise ValueError(f"not a length: {value!r}")
    return out


def parse_levels(value: Any) -> float | None:
    """A level count (``5``, ``2.5``); None if missing; ``ValueError`` if not a non-negative number."""
    if _missing(value):
        return None
    try:
        out = float(str(value).strip().replace(",", ".")) if isinstance(value, str) else float(value)
    except ValueError:
        raise ValueError(f"not a level count: {value!r}") from None
    if not math.isfinite(out) or out < 0:
        raise ValueError(f"not a level count: {value!r}")
    return out


@dataclass
class RowHeight:
    min_height: float
    height: float
    source: str
    min_source: str
    unparsable: tuple[str, ...]
    type: str | None


def building_type(tags: dict[str, Any], outline_type: str | None = None) -> str | None:
    part = tags.get("building:part")
    if isinstance(part, str) and part not in ("yes", "no"):
        return part
    b = tags.get("building")
    if isinstance(b, str) and b not in ("yes", "no"):
        return b
    return outline_type or (b if isinstance(b, str) else None)


def row_height(tags: dict[str, Any], rules: HeightRules, outline_type: str | None = None) -> RowHeight:
    bad: list[str] = []

    def get(key: str, parser: Any) -> float | None:
        try:
            return parser(tags.get(key))
        except ValueError:
            bad.append(key)
            return None

    lh = rules.level_height
    top = get("height", parse_length)
    source = "height"
    if top is None:
        top = get("building:height", parse_length)
        source = "building:height"
    tagged_min = get("min_height", parse_length)
    min_level = get("building:min_level", parse_levels)
    if tagged_min is not None:
        base, min_source = tagged_min, "min_height"
    elif min_level is not None:
        base, min_source = min_level * lh, "min_level"
    else:
        base, min_source = 0.0, "ground"
    roof_h = get("roof:height", parse_length)
    roof_levels = get("roof:levels", parse_levels)
    roof_from_levels = roof_levels * rules.roof_level if roof_levels is not None else 0.0
    roof = roof_h if roof_h is not None else roof_from_levels
    btype = building_type(tags, outline_type)
    if top is None:
        levels = get("building:levels", parse_levels)
        if levels is not None:
            top, source = levels * lh + roof, "levels"
        elif tagged_min is not None and roof_h is not None:
            top, source = tagged_min + roof_h, "roof_only"
        else:
            if btype in rules.default_levels:
                n, source = rules.default_levels[btype], "type_default"  # type: ignore[index]
            else:
                n, source = rules.fallback_levels, "fallback_default"
            top = max(n * lh + roof, base + lh)
    return RowHeight(float(base), float(top), source, min_source, tuple(bad), btype)


def row_tags(row: Any) -> dict[str, Any]:
    return {k: (None if _missing(row.get(k)) else row.get(k)) for k in TAG_KEYS}


def building_heights(gdf: pd.DataFrame, rules: HeightRules | None = None) -> pd.DataFrame:
    """Per row: ``min_height``, ``height`` (metres above ground), ``source`` (the rule for the top),
    ``min_source`` (the rule for the base), ``unparsable`` (keys whose value could not be parsed).

    Rows are judged on their own tags (no inheritance from outlines; :func:`extrude` adds that).
    """
    rules = rules or HeightRules()
    out = []
    for _, row in gdf.iterrows():
        h = row_height(row_tags(row), rules)
        out.append((h.min_height, h.height, h.source, h.min_source, ",".join(h.unparsable)))
    return pd.DataFrame(out, index=gdf.index, columns=["min_height", "height", "source", "min_source",
                                                       "unparsable"])


