"""The settings and stage records of ``citygeo index`` (:mod:`locate.index.build`): presets, the build's records."""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from citygeo.errors import CityGeoError
from citygeo.index_meta import INDEX_JSON, TILES_DIR
from citygeo.io import OutputKind, check_output_dir, json_digest, read_json, write_json
from citygeo.memory import peak_memory_mb
from citygeo.settings import CAMERA_HEIGHT_M, DEFAULT_FOV_DEG, GridSpec, grid_preset

logger = logging.getLogger("citygeo")

BUILD_DIR = ".build"
STAGES = ("area", "tiles", "views", "skyline", "descriptor", "database", "photo", "calibration")
PAPER = grid_preset("paper")


@dataclass(frozen=True)
class IndexSettings:
    """Everything that decides an index (a preset's values, flags over them)."""

    tile: float = 250.0
    margin: float = 150.0
    step: float = 5.0
    yaw_step: float = 30.0
    pitch: tuple[float, ...] = (0.0, 10.0)
    camera_height: float = CAMERA_HEIGHT_M
    size: tuple[int, int] = (80, 60)
    fov_deg: float = DEFAULT_FOV_DEG
    view_factor: int = 2
    steps: int = 1000
    photo_steps: int | None = None
    batch: int = 256
    pool: str = "flat"
    dim: int = 128
    calibration_queries: int = 120
    calibration_corrupt: tuple[float, float, int] = (0.2, 0.01, 1)
    seed: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @property
    def photo_training_steps(self) -> int:
        """The photo descriptor's training steps (``photo_steps``, by default ``steps``; 0: none)."""
        return self.steps if self.photo_steps is None else int(self.photo_steps)

    @property
    def view_size(self) -> tuple[int, int]:
        w, h = self.size
        return (w // self.view_factor, h // self.view_factor)


INDEX_PRESETS: dict[str, IndexSettings] = {
    "default": IndexSettings(),
    "demo": IndexSettings(step=10.0, pitch=(6.0,), steps=150, batch=128, calibration_queries=40),
    "paper": IndexSettings(tile=400.0, step=PAPER.grid.step, yaw_step=PAPER.grid.yaw_step, pitch=PAPER.grid.pitch,
                           size=PAPER.image_size, view_factor=2, steps=20000),
}
"""``citygeo index --preset``: ``default`` (the city-wide goals' settings: 5 m, 30° and 10° steps, 80x60 queries,
40x30 views), ``demo`` (a small area in a few minutes: 10 m, one pitch, a short training) and ``paper``
(the paper's grid and 160x120 images, for a GPU)."""


def index_preset(name: str, **changes: Any) -> IndexSettings:
    if name not in INDEX_PRESETS:
        raise CityGeoError(f"unknown index preset {name!r}; use {', '.join(INDEX_PRESETS)}")
    s = replace(INDEX_PRESETS[name], **{k: v for k, v in changes.items() if v is not None})
    try:
        GridSpec(step=s.step, yaw_step=s.yaw_step, pitch=tuple(s.pitch), camera_height=s.camera_height)
    except ValueError as exc:
        raise CityGeoError(f"bad grid: {exc}") from None
    if abs(s.tile / s.step - round(s.tile / s.step)) > 1e-9:
        raise CityGeoError(f"--step {s.step:g} must divide --tile {s.tile:g}, so the tiles' grids join into one")
    w, h = s.size
    if w % s.view_factor or h % s.view_factor or min(s.view_size) < 8:
        raise CityGeoError(f"--size {w}x{h}: the index's views are 1/{s.view_factor} of it and need whole pixels, "
                           "at least 8 a side (e.g. 80x60)")
    return s


def stage_key(obj: Any) -> str:
    return json_digest(obj, 16)


peak_mb = peak_memory_mb


def is_index_build(folder: Path) -> bool:
    """An index (finished or not) made before output markers: its stage records or its index.json."""
    return (Path(folder) / BUILD_DIR).is_dir() or (Path(folder) / INDEX_JSON).is_file()


INDEX_KIND = OutputKind("index", "a citygeo index",
                        (INDEX_JSON, BUILD_DIR, TILES_DIR, "views", "skyline", "photo", "descriptor", "database",
                         "calibration"),
                        legacy=is_index_build)
"""The output rule's kind of a ``citygeo index`` folder (:mod:`citygeo.io`)."""


def check_index_output(out: Path, sources: list[Path]) -> Path:
    """``out`` is new, empty, or an index (finished or not) this command made; never an input, a folder holding
    one, the home folder or ``/`` (the output rule of :mod:`citygeo.io`). Creates nothing; returns it resolved."""
    return check_output_dir(out, INDEX_KIND, sources, replace=False)


class Build:
    """One build's stage records (``.build/<stage>.json``)."""

    def __init__(self, out: Path, progress: bool) -> None:
        self.out, self.progress = out, progress
        (out / BUILD_DIR).mkdir(parents=True, exist_ok=True)

    def done(self, stage: str, key: str) -> dict[str, Any] | None:
        rec = read_json(self.out / BUILD_DIR / f"{stage}.json", missing_ok=True)
        return rec if rec is not None and rec.get("key") == key else None

    def record(self, stage: str, key: str, t0: float, **figures: Any) -> dict[str, Any]:
        rec = {"key": key, "seconds": round(time.perf_counter() - t0, 3), **figures}
        write_json(self.out / BUILD_DIR / f"{stage}.json", rec)
        return rec

    def say(self, stage: str, text: str) -> None:
        if self.progress:
            logger.info(f"index: [{STAGES.index(stage) + 1}/{len(STAGES)}] {stage}: {text}")


def remove_ours(path: Path) -> None:
    """Remove a stage's own output folder (inside the index, made by an earlier build)."""
    if path.exists():
        shutil.rmtree(path)
