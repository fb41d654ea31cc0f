"""Named presets and documented defaults (one place for every number a user may want to change).

``paper``: Kadosh et al. (2019): grid step 20 m (the paper also uses 10 and 40), yaw 0-355 step 5,
pitch 0-15 step 3, camera 1.7 m above ground, 160x120 images, 400x400 m AOIs.
``demo``: the paper's dense angular grid on a small area with a 10 m step, so that the whole study
(AOI, render, two trainings, evaluation) fits in about 10 minutes on a 2-core CPU.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from citygeo import checks
from citygeo.errors import CityGeoError

PACKAGE_DIR = Path(__file__).resolve().parent
"""The installed citygeo package (a study config's ``package:samples/...`` paths are relative to it)."""
SAMPLES_DIR = PACKAGE_DIR / "samples"
BERLIN_SAMPLE = SAMPLES_DIR / "berlin_lod2_3910_5817.gml.gz"
"""The embedded LoD2 CityGML sample (Berlin Kreuzberg), the demo's and the tests' city."""
SAMPLE_CENTER_XY = (391490.0, 5817850.0)
"""A square in Kreuzberg with streets around it (EPSG:25833): the demo's, the walkthrough's and the tests' AOI
centre in the sample."""
SAMPLE_CENTER_LATLON = (52.4999, 13.4015)
"""The same centre in WGS84, latitude first (``--center 52.4999,13.4015``; within 10 m of
:data:`SAMPLE_CENTER_XY`)."""

CAMERA_HEIGHT_M = 1.7
DEFAULT_IMAGE_SIZE = (160, 120)
"""Lean-image size (width, height) in pixels where a preset names none: the paper's."""
DEFAULT_FOV_DEG = 60.0
"""Horizontal field of view in degrees where nothing names one (this is its one owner: :class:`Preset`,
``render.camera.Camera`` and ``render.store.dataset_camera`` take it from here)."""
DEFAULT_MARGIN_M = 300.0
"""Buildings this far outside the AOI are kept: they are seen from inside it."""
GRID_STEP_M = 20.0
YAW_STEP_DEG = 5.0
PITCH_DEG = (0.0, 3.0, 6.0, 9.0, 12.0, 15.0)
"""The pose grid's defaults (:class:`GridSpec`): the paper's step, yaw step and pitch values."""


def camera_height_of(grid: Mapping[str, Any]) -> float:
    """The camera height of a stored grid (``aoi.json``'s or ``index.json``'s ``grid``; the default where a
    folder written before it was stored has none)."""
    return float(grid.get("camera_height", CAMERA_HEIGHT_M))


def _check_grid(grid: GridSpec) -> None:
    """Finite, in-range grid numbers (:mod:`citygeo.checks`; ValueError, as the other grid checks)."""
    try:
        checks.positive(grid.step, "grid step")
        checks.in_range(grid.yaw_step, 0, 360, "yaw step", lo_open=True)
        checks.check_pitch(grid.pitch, "pitch")
        checks.positive(grid.camera_height, "camera height")
    except CityGeoError as exc:
        raise ValueError(str(exc)) from None


@dataclass(frozen=True)
class GridSpec:
    """The 4D pose grid: positions every ``step`` metres, yaw every ``yaw_step`` degrees, pitch values."""

    step: float = GRID_STEP_M
    yaw_step: float = YAW_STEP_DEG
    pitch: tuple[float, ...] = PITCH_DEG
    camera_height: float = CAMERA_HEIGHT_M

    def __post_init__(self) -> None:
        _check_grid(self)
        if self.step <= 0:
            raise ValueError("grid step must be positive")
        if not 0 < self.yaw_step <= 360 or abs(360 / self.yaw_step - round(360 / self.yaw_step)) > 1e-9:
            raise ValueError("yaw step must divide 360")
        if len(self.pitch) == 0:
            raise ValueError("at least one pitch value is needed")

    @property
    def yaws(self) -> list[float]:
        return [i * self.yaw_step for i in range(round(360 / self.yaw_step))]

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["pitch"] = list(self.pitch)
        d["n_yaw"] = len(self.yaws)
        return d


@dataclass(frozen=True)
class Preset:
    name: str
    grid: GridSpec
    size: tuple[float, float] = (400.0, 400.0)
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE
    fov_deg: float = DEFAULT_FOV_DEG
    extra: dict[str, Any] = field(default_factory=dict)

    def with_grid(self, **changes: Any) -> Preset:
        return replace(self, grid=replace(self.grid, **changes))


GRID_PRESETS: dict[str, Preset] = {
    "paper": Preset("paper", GridSpec(step=20.0), size=(400.0, 400.0)),  # the paper's own step, not a copy
    "demo": Preset("demo", GridSpec(step=10.0), size=(60.0, 60.0), image_size=(80, 60)),
}


def grid_preset(name: str) -> Preset:
    try:
        return GRID_PRESETS[name]
    except KeyError:
        raise CityGeoError(f"unknown preset {name!r}; choose one of {', '.join(GRID_PRESETS)}") from None


def parse_range(text: str) -> tuple[float, ...]:
    """``START:STOP:STEP`` (stop included) or a comma list ``0,6,12``."""
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) != 3 or not all(map(math.isfinite, parts)) or parts[2] <= 0 or parts[1] < parts[0] \
                    or (parts[1] - parts[0]) / parts[2] > 1e4:
                raise ValueError
            start, stop, step = parts
            n = int(round((stop - start) / step)) + 1
            vals = [start + i * step for i in range(n) if start + i * step <= stop + 1e-9]
            return tuple(round(v, 9) for v in vals)
        vals = tuple(float(p) for p in text.split(","))
        if not all(map(math.isfinite, vals)):
            raise ValueError
        return vals
    except ValueError:
        raise CityGeoError(f"bad range {text!r}: use START:STOP:STEP (e.g. 0:15:3) or a list (0,6,12)") from None
