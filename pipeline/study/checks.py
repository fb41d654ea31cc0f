"""The values of a study config beyond its keys: every section checked before anything runs.

:mod:`pipeline.study.keys` refuses keys no stage reads; :func:`pipeline.study.runner.parse_config` checks the AOIs,
grids, inputs and the numbers of ``[train]`` and ``[render]``. This module checks the rest, so that
``citygeo study --dry-run`` refuses every value the run would fail on (after hours of training) or write
into its outputs (a NaN height):

* the image-size fit: the training image size (``[train] image_size``, the preset's otherwise) must be the
  render size divided by one integer, for the study's datasets and for the LoD swap's own renders;
* each ``[extras.NAME]`` table: its types and ranges (the localization's through
  :meth:`pipeline.study.localization.LocalizationOptions.from_dict`), its inputs and named datasets, its ``train``
  overrides by the same rules as ``[train]``.

Each bad value is one :class:`CityGeoError` naming the setting (``extras.localization.n: not a number, got
'many'``); :func:`pipeline.study.runner.load_config` prefixes the file.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from citygeo import checks
from citygeo.errors import CityGeoError
from citygeo.settings import GRID_PRESETS
from learn.data import INPUTS, parse_image_size, reduction_factor
from learn.labels import ORIENTATIONS
from learn.retrieval import DESCRIPTORS
from learn.settings import TRAIN_RULES
from pipeline.study.localization import LocalizationOptions

Resolve = Callable[[str, Path], Path]
MAX_K = 1000
"""Most neighbours the retrieval section may ask for."""


def check_latlon(value: tuple[float, float], what: str) -> tuple[float, float]:
    """A (latitude, longitude) pair in degrees."""
    lat, lon = value
    checks.in_range(lat, -90, 90, f"{what} latitude")
    checks.in_range(lon, -180, 180, f"{what} longitude")
    return lat, lon


def render_size(cfg: Any) -> tuple[int, int]:
    """The study's render size: ``[render] size``, else the AOI preset's."""
    size = cfg.render.get("size")
    if size is not None:
        w, h = (size, size) if isinstance(size, int | float) else size
        return checks.check_pixels(w, h, "[render] size")
    preset = GRID_PRESETS.get(str(cfg.aoi_options.get("preset", "paper")))
    return tuple(preset.image_size) if preset is not None else (160, 120)  # type: ignore[return-value]


def fits(image_size: Any, rendered: tuple[int, int]) -> bool:
    """Whether a training image size is ``rendered`` divided by one integer (None, the stored size, fits)."""
    try:
        check_fit(image_size, rendered, "image size")
    except CityGeoError:
        return False
    return True


def check_fit(image_size: Any, rendered: tuple[int, int], what: str) -> None:
    """The training image size must be ``rendered`` divided by one integer."""
    if image_size in (None, ""):
        return
    try:
        reduction_factor(rendered, parse_image_size(image_size))
    except (CityGeoError, TypeError, ValueError) as exc:
        raise CityGeoError(f"{what} {image_size!r} does not fit the render size {rendered[0]}x{rendered[1]} "
                           f"({exc})") from None


def _input(opts: dict[str, Any], where: str) -> None:
    if "input" in opts and opts["input"] not in INPUTS:
        raise CityGeoError(f"{where}.input {opts['input']!r}: use {', '.join(INPUTS)}")


def _train(opts: dict[str, Any], where: str) -> dict[str, Any]:
    train = opts.get("train") or {}
    if not isinstance(train, dict):
        raise CityGeoError(f"{where}.train: must be a table")
    train = dict(train)
    checks.check_fields(train, TRAIN_RULES, f"{where}.train")
    return train


def _strings(v: Any, what: str) -> list[str]:
    items = [v] if isinstance(v, str) else v
    if not isinstance(items, list | tuple) or not all(isinstance(x, str) for x in items):
        raise CityGeoError(f"{what}: give a name or a list of names, got {v!r}")
    return list(items)


def check_retrieval(opts: dict[str, Any], where: str = "extras.retrieval") -> None:
    _input(opts, where)
    for d in _strings(opts.get("descriptors") or [opts.get("descriptor", "thumb")], f"{where}.descriptors"):
        if d not in DESCRIPTORS:
            raise CityGeoError(f"{where}.descriptors: unknown descriptor {d!r}; use {', '.join(DESCRIPTORS)}")
    checks.integer(opts.get("k", 4), f"{where}.k", 1, MAX_K)


def check_orientation(opts: dict[str, Any], where: str = "extras.orientation") -> None:
    _input(opts, where)
    for t in _strings(opts.get("targets", list(ORIENTATIONS)), f"{where}.targets"):
        if t not in ORIENTATIONS:
            raise CityGeoError(f"{where}.targets: unknown orientation target {t!r}; use {', '.join(ORIENTATIONS)}")
    weights = opts.get("orientation_weight", {})
    if not isinstance(weights, dict):
        raise CityGeoError(f"{where}.orientation_weight: give a table of target = weight")
    for k, v in weights.items():
        if k not in ORIENTATIONS:
            raise CityGeoError(f"{where}.orientation_weight: unknown orientation target {k!r}")
        checks.positive(v, f"{where}.orientation_weight.{k}")


def check_lod_swap(opts: dict[str, Any], cfg: Any, train_image_size: Any, resolve: Resolve,
                   where: str = "extras.lod_swap") -> None:
    _input(opts, where)
    train = _train(opts, where)
    for key in ("osm", "citygml"):
        paths = _strings(opts.get(key, []), f"{where}.{key}")
        if not paths:
            raise CityGeoError(f"{where}.{key}: give the model's files")
        for text in paths:
            if not resolve(text, cfg.base).is_file():
                raise CityGeoError(f"{where}.{key}: {text} does not exist (paths are relative to the config file)")
    if "center_xy" not in opts:
        raise CityGeoError(f"{where}: give center_xy = [x, y] (the models' CRS)")
    checks.check_pair(_two(opts["center_xy"], f"{where}.center_xy"), f"{where}.center_xy")
    if "size" in opts:
        checks.check_size(_two(opts["size"], f"{where}.size"), f"{where}.size")
    for key in ("step", "yaw_step"):
        if key in opts:
            checks.positive(opts[key], f"{where}.{key}")
    if "pitch" in opts:
        checks.check_pitch(opts["pitch"] if isinstance(opts["pitch"], list | tuple) else [opts["pitch"]],
                           f"{where}.pitch")
    image = checks.check_pixels(*_two(opts.get("image_size", (80, 60)), f"{where}.image_size"),
                                f"{where}.image_size")
    if opts.get("fov_deg") is not None:
        checks.in_range(opts["fov_deg"], 0, 180, f"{where}.fov_deg", lo_open=True, hi_open=True)
    if "margin" in opts:
        checks.non_negative(opts["margin"], f"{where}.margin")
    if "min_overlap" in opts:
        checks.in_range(opts["min_overlap"], 0, 1, f"{where}.min_overlap")
    if "common_buildings" in opts and not isinstance(opts["common_buildings"], bool):
        raise CityGeoError(f"{where}.common_buildings: true or false, got {opts['common_buildings']!r}")
    if "preset" in opts and opts["preset"] not in GRID_PRESETS:
        raise CityGeoError(f"{where}.preset {opts['preset']!r}: use {', '.join(sorted(GRID_PRESETS))}")
    check_fit(train.get("image_size", train_image_size), image, f"{where}: the training image size")


def check_transfer(opts: dict[str, Any], cfg: Any, where: str = "extras.transfer") -> None:
    _input(opts, where)
    _train(opts, where)
    names = {a.name for a in cfg.aois} | {f"{a.name}-{g.name}" for a, g in cfg.datasets()}
    for key in ("source", "target"):
        if key not in opts:
            raise CityGeoError(f"{where}: give {key} (a dataset or AOI name)")
        if str(opts[key]) not in names:
            raise CityGeoError(f"{where}.{key} {opts[key]!r}: no such dataset or AOI in the study "
                               f"(have {', '.join(sorted(names))})")


def _two(v: Any, what: str) -> tuple[Any, Any]:
    """A pair, or one number for both (``size = 60``): each checked by the caller."""
    if isinstance(v, int | float) and not isinstance(v, bool):
        return v, v
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise CityGeoError(f"{what}: give two numbers, e.g. [60, 60], got {v!r}")
    return v[0], v[1]


def check_values(cfg: Any, train_image_size: Any, resolve: Resolve) -> None:
    """Every value :func:`pipeline.study.runner.parse_config` does not check itself (module doc); ``resolve`` turns
    a config's path into a file (:func:`pipeline.study.runner.resolve_path`)."""
    check_fit(train_image_size, render_size(cfg), "[train] image_size")
    extras = cfg.extras
    for name, opts in extras.items():
        if not isinstance(opts, dict | bool):
            raise CityGeoError(f"[extras] {name}: true, false or a table, got {opts!r}")
        if isinstance(opts, dict) and "enabled" in opts and not isinstance(opts["enabled"], bool):
            raise CityGeoError(f"extras.{name}.enabled: true or false, got {opts['enabled']!r}")
    tables = {k: ({x: v for x, v in o.items() if x != "enabled"} if isinstance(o, dict) else {})
              for k, o in extras.items() if o is not False and not (isinstance(o, dict) and o.get("enabled") is False)}
    if "retrieval" in tables:
        check_retrieval(tables["retrieval"])
    if "orientation" in tables:
        check_orientation(tables["orientation"])
    if "localization" in tables:
        LocalizationOptions.from_dict(tables["localization"])
    if "lod_swap" in tables:
        check_lod_swap(tables["lod_swap"], cfg, train_image_size, resolve)
    if "transfer" in tables:
        check_transfer(tables["transfer"], cfg)

