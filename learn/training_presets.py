"""Training presets: the one owner of named training settings (``cpu``, ``gpu``/``paper``, ``cpu-small``,
``cpu-demo``, ``cpu-experiments``); a study config's ``train.preset`` and ``citygeo train --preset`` name one
of them (``train.train_run({**CPU_SMALL, "dataset": ..., ...})``).

How a preset, a config and flags combine is :func:`learn.settings.resolve_training`'s one order: the flags
given always win over the config, the config over the preset; without a named preset the choice is
device-aware: ``cpu-demo`` (:data:`CPU_DEFAULT`) on a CPU, ``paper`` (:data:`CUDA_DEFAULT`) on CUDA. A preset
never chooses the input type, the task or the device (:data:`NOT_FROM_PRESET`). config.json records the
preset.

``CPU_TRAIN`` is the demo's CPU setting (measured with it: see the demo's report); ``GPU_TRAIN`` (``gpu``,
``paper``) is the paper's setting as far as it states one: ResNet-50 through conv4_x (``resnet50-c4``,
8.55 M parameters, the paper's "around 8.5 million"), the unweighted l2 loss on the w >= 0 quaternion,
160x120 (the store's size), 40 epochs; the optimizer and schedule are this project's (the paper names none).
``CPU_SMALL``, ``CPU_DEMO`` and the CPU default were tuned on the embedded Berlin sample (and Rotterdam's
CityJSON subset); their measurements: ``docs/training-presets.md``.
"""

from __future__ import annotations

from typing import Any

from citygeo.errors import CityGeoError
from learn.runtime import cuda_available

CPU_TRAIN: dict[str, Any] = {"arch": "resnet18-w0.25", "orientation": "circle", "orientation_weight": 3.0,
                             "batch_size": 64, "lr": 8e-3, "schedule": "onecycle", "epochs": 15,
                             "image_size": "80x60"}
GPU_TRAIN: dict[str, Any] = {"arch": "resnet50-c4", "orientation": "quaternion", "orientation_weight": 1.0,
                             "batch_size": 64, "lr": 2e-3, "schedule": "onecycle", "epochs": 40,
                             "image_size": None}

# the continuous orientation target, weighted 3x: a 10 m step in a 30-60 m AOI is a far larger label
# change (0.17-0.33) than a 5 degree yaw step (0.087) or a 3 degree pitch step (0.052); see learn.labels
CPU_SMALL: dict[str, Any] = {"arch": "resnet18-w0.25", "input": "edges+faces", "epochs": 30, "batch_size": 32,
                             "lr": 6e-3, "schedule": "onecycle", "optimizer": "adamw", "orientation": "circle",
                             "orientation_weight": 3.0}

CPU_DEMO: dict[str, Any] = {**CPU_SMALL, "epochs": 20}

CPU_EXPERIMENTS: dict[str, Any] = {"arch": "resnet18-w0.25", "epochs": 12, "batch_size": 32, "lr": 3e-3,
                                   "orientation": "circle", "orientation_weight": 3.0}
"""The CPU settings of :mod:`pipeline.study.experiments` and its real-data tests (small AOIs: the continuous orientation
target, weighted up)."""

TRAINING_PRESETS: dict[str, dict[str, Any]] = {"cpu": CPU_TRAIN, "gpu": GPU_TRAIN, "paper": GPU_TRAIN,
                                               "cpu-small": CPU_SMALL, "cpu-demo": CPU_DEMO,
                                               "cpu-experiments": CPU_EXPERIMENTS}


def training_preset(name: str) -> dict[str, Any]:
    """A copy of the named training preset's settings."""
    if name not in TRAINING_PRESETS:
        raise CityGeoError(f"unknown training preset {name!r}; use {', '.join(TRAINING_PRESETS)}")
    return dict(TRAINING_PRESETS[name])


NO_PRESET = "none"
"""``citygeo train --preset none``: no preset, the built-in defaults of :class:`learn.train.TrainConfig`."""
CPU_DEFAULT = "cpu-demo"
CUDA_DEFAULT = "paper"
NOT_FROM_PRESET = ("input", "task", "device", "progress")
"""Keys a preset may hold for ``train_run`` callers that the resolver (:func:`learn.settings.resolve_training`)
never takes from it: the caller decides them."""


def default_for(device: str | None) -> str:
    """The preset used when none is named: :data:`CUDA_DEFAULT` where training runs on CUDA (``cuda``,
    ``cuda:N``, or ``auto`` with a GPU present), else :data:`CPU_DEFAULT`."""
    d = (device or "auto").strip().lower()
    cuda = cuda_available() if d == "auto" else d.startswith("cuda")
    return CUDA_DEFAULT if cuda else CPU_DEFAULT
