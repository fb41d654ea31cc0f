"""The keys a study TOML may hold, section by section (:func:`check_study_keys`).

A key that no stage reads is an error naming it and the closest valid key (``[train] epochz = 12`` ->
``unknown key 'epochz' in [train]; did you mean 'epochs'?``), so a typo cannot pass ``--dry-run`` and be
ignored. Free-form tables are the names of ``[sources]`` and ``[grid_for]`` (checked against the AOIs and
grids by the parser). ``[train]`` takes the settings of :class:`learn.train.TrainConfig` and ``preset``,
less those the study sets itself per cell.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import fields
from typing import Any

from citygeo.aoi import GridOptions
from citygeo.errors import CityGeoError
from citygeo.keys import check_keys
from learn.train import TrainConfig
from pipeline.study import experiments
from pipeline.study.citywide import CitywideOptions
from pipeline.study.localization import LocalizationOptions

TOP = ("name", "description", "sources", "aoi", "grid", "grid_for", "inputs", "tasks", "seeds", "train", "render",
       "aoi_options", "extras")
AOI = ("name", "source", "label", "center_xy", "center_lat_lon", "center", "size", "group")
GRID = ("name", "step", "yaw_step", "pitch")
RENDER = ("size", "fov", "depth_far", "variant")
STUDY_SETS = {"dataset": "the study's datasets", "run_dir": "the study folder", "task": "`tasks`",
              "input": "`inputs`", "seed": "`seeds`", "resume": "the study (always resumes)",
              "progress": "--quiet"}
"""Training settings the study sets per cell (and what sets them); in ``[train]`` they would be overridden."""
AOI_SET = ("sources", "out", "center", "center_xy", "size", "step", "yaw_step", "pitch", "plot")
RETRIEVAL = ("enabled", "input", "descriptor", "descriptors", "k")
ORIENTATION = ("enabled", "input", "targets", "orientation_weight")


def train_keys() -> set[str]:
    """Valid keys of a ``[train]`` table."""
    return {f.name for f in fields(TrainConfig)} - set(STUDY_SETS) | {"preset"}


def _params(fn: Callable[..., Any], drop: tuple[str, ...]) -> set[str]:
    return {p for p in inspect.signature(fn).parameters if p not in drop}


def aoi_option_keys() -> set[str]:
    """Valid keys of ``[aoi_options]``: the :class:`citygeo.aoi.GridOptions` the grids do not set."""
    return {f.name for f in fields(GridOptions)} - set(AOI_SET)


def extras_keys() -> dict[str, set[str]]:
    """Valid keys of each ``[extras.NAME]`` table."""
    common = {"enabled", "input", "train"}

    return {
        "citywide": {"enabled"} | {f.name for f in fields(CitywideOptions)},
        "retrieval": set(RETRIEVAL), "orientation": set(ORIENTATION),
        "localization": {"enabled"} | {f.name for f in fields(LocalizationOptions)},
        "lod_swap": common | {"osm", "citygml"} | _params(experiments.lod_swap, (
            "osm_paths", "citygml_paths", "out_dir", "train_settings", "progress", "figure_format")),
        "transfer": common | {"source", "target"} | _params(experiments.transfer, (
            "source_dataset", "target_dataset", "out_dir", "train_settings", "source_run", "figure_format")),
    }


def _table(v: Any, where: str) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise CityGeoError(f"{where} must be a table, not {type(v).__name__} {v!r}")
    return v


def _check_train(table: Any, where: str) -> None:
    table = _table(table, where)
    for key in table:
        if key in STUDY_SETS:
            raise CityGeoError(f"{where}: {key!r} is set by the study per cell (from {STUDY_SETS[key]}); "
                               "remove it from the table")
    check_keys(table, train_keys(), where)


def check_study_keys(doc: dict[str, Any]) -> None:
    """Raise :class:`CityGeoError` for the first key of a study document that no stage reads."""
    check_keys(doc, TOP, "the study config (top level)")
    for i, a in enumerate(doc.get("aoi") or []):
        check_keys(_table(a, f"[[aoi]] {i + 1}"), AOI, f"[[aoi]] {a.get('name', i + 1)!r}")
    for i, g in enumerate(doc.get("grid") or []):
        check_keys(_table(g, f"[[grid]] {i + 1}"), GRID, f"[[grid]] {g.get('name', i + 1)!r}")
    if "render" in doc:
        check_keys(_table(doc["render"], "[render]"), RENDER, "[render]")
    if "train" in doc:
        _check_train(doc["train"], "[train]")
    if "aoi_options" in doc:
        check_keys(_table(doc["aoi_options"], "[aoi_options]"), aoi_option_keys(), "[aoi_options]")
    extras = _table(doc.get("extras") or {}, "[extras]")
    if extras:
        valid = extras_keys()
        check_keys(extras, valid, "[extras]")
        for name, opts in extras.items():
            if isinstance(opts, dict):
                check_keys(opts, valid[name], f"[extras.{name}]")
                if "train" in opts:
                    _check_train(opts["train"], f"[extras.{name}.train]")
