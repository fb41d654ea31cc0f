"""Training settings: the checks of their numbers and the one resolver every caller uses.

:func:`resolve_training` is how ``citygeo train`` (:func:`learn.cli.train_config`), ``citygeo study``
(:func:`pipeline.study.runner.train_settings`), the demo (a study) and :mod:`pipeline.study.experiments` turn what they
are given into training settings. Each source is laid over the ones before it:

1. **the built-in defaults**: the fields of :class:`learn.train.TrainConfig`, for every setting the others
   leave unset (filled in when the run starts);
2. **one preset** of :mod:`learn.training_presets`: the one named (a ``preset`` flag, else the config's
   ``preset`` key, else the caller's own default: ``cpu-experiments`` for the experiments; ``none``: no
   preset), else the device's: ``cpu-demo`` on a CPU, ``paper`` on CUDA (:func:`default_for`, by the
   ``device`` setting). A named preset *replaces* the device's, it is never laid over it (a preset is a
   whole setting, measured as such; mixing two gave settings neither was measured with). A preset never
   sets ``input``, ``task``, ``device`` or ``progress`` (:data:`NOT_FROM_PRESET`): its caller decides those;
3. **the config**: a study's ``[train]`` table, the demo's settings, an experiment's ``train_settings``;
   every value counts, ``None`` too (``image_size = None``: the stored size);
4. **the flags**: a command line's options; ``None`` is "not given" (the options a preset holds default to
   None, so a flag given always wins, even where it equals a built-in default).

The result holds the merged settings and ``preset`` (the preset used, recorded in ``config.json``).
:data:`TRAIN_RULES` are the numeric settings' checks (:func:`citygeo.checks.check_fields` applies them).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from citygeo.checks import Rule, in_range, integer, non_negative, positive
from learn.training_presets import NO_PRESET, NOT_FROM_PRESET, default_for, training_preset

TRAIN_RULES: dict[str, Rule] = {
    "epochs": lambda v, w: integer(v, w, 1),
    "batch_size": lambda v, w: integer(v, w, 2),
    "lr": positive,
    "weight_decay": non_negative,
    "warmup": lambda v, w: in_range(v, 0, 1, w, hi_open=True),
    "orientation_weight": positive,
    "val_fraction": lambda v, w: in_range(v, 0, 1, w, hi_open=True),
    "seed": lambda v, w: integer(v, w, 0),
    "split_seed": lambda v, w: integer(v, w, 0),
    "label_seed": lambda v, w: integer(v, w, 0),
    "workers": lambda v, w: integer(v, w, 0),
    "threads": lambda v, w: integer(v, w, 1),
    "monitor_views": lambda v, w: integer(v, w, 0),
    "stop_after": lambda v, w: integer(v, w, 1),
}
"""The numeric training settings (:class:`learn.train.TrainConfig`); ``None`` means "the default" for each."""


def resolve_training(config: Mapping[str, Any] | None = None, flags: Mapping[str, Any] | None = None, *,
                     preset: str | None = None) -> dict[str, Any]:
    """Training settings from a preset, a config and flags, in that order of precedence (flags win).

    Parameters
    ----------
    config : mapping, optional
        Settings of a study config or a caller (``TrainConfig`` field names); its ``preset`` names a preset.
    flags : mapping, optional
        Command-line settings; None values are the flags not given.
    preset : str, optional
        The caller's default preset, used when neither the flags nor the config name one (else ``cpu-demo`` on
        a CPU, ``paper`` on CUDA; ``none``: the built-in defaults).

    Returns
    -------
    dict
        The merged settings, with ``preset``: the preset used.

    Raises
    ------
    CityGeoError
        An unknown preset name.
    """
    config = dict(config or {})
    given = {k: v for k, v in (flags or {}).items() if v is not None}
    named = given.pop("preset", None), config.pop("preset", None), preset
    name = next((n for n in named if n is not None), None)
    if name is None:
        name = default_for(given.get("device") or config.get("device"))
    base = {} if name == NO_PRESET else training_preset(name)
    out = {k: v for k, v in base.items() if k not in NOT_FROM_PRESET}
    out.update(config)
    out.update(given)
    out["preset"] = name
    return out
