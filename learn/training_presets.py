"""Training presets: the one owner of named training settings (``cpu``, ``gpu``/``paper``, ``cpu-small``,
``cpu-demo``); a study config's ``train.preset`` and ``citygeo train --preset`` name one of them
(``train.main({**CPU_SMALL, "dataset": ..., ...})``).

``citygeo train`` starts from a preset and applies the flags given on the command line over it (a flag
always wins, whatever its value: :func:`apply`). Without ``--preset`` the choice is device-aware:
``cpu-demo`` (:data:`CPU_DEFAULT`) on a CPU, ``paper`` (:data:`CUDA_DEFAULT`) on CUDA. A preset never
chooses the input type, the task or the device there (:data:`NOT_FROM_PRESET`). config.json records the
preset.

``CPU_TRAIN`` is the demo's CPU setting (measured with it: see the demo's report); ``GPU_TRAIN`` (``gpu``,
``paper``) is the paper's setting as far as it states one: ResNet-50 through conv4_x (``resnet50-c4``,
8.55 M parameters, the paper's "around 8.5 million"), the unweighted l2 loss on the w >= 0 quaternion,
160x120 (the store's size), 40 epochs; the optimizer and schedule are this project's (the paper names none).

``cpu-demo`` as the CPU default of ``citygeo train DS -o RUN --task A --input edges+faces --arch
resnet18-w0.25 --epochs 20``, measured on 60 x 60 m AOIs at step 10, yaw 5, pitch 0-15 step 3, 80x60
(shared 2-core machine; A over the fitted views, C over all mid-points, last epoch):

=====================================================  =====  =====  ==========  =========  ==========
AOI (valid training views)                             A 1nn  A 3nn  C D<1 (2D)  C D<3 2D   constant
                                                                                             C D<1 / D<3
=====================================================  =====  =====  ==========  =========  ==========
Berlin sample, (391490, 5817850) (14,481: 13,033 fit)  0.987  0.998  0.668       0.973      0.032 / 0.389
Rotterdam CityJSON, (90963, 435651) (1,630: 1,467 fit)  0.813  0.954  0.421       0.867      0.000 / 0.419
=====================================================  =====  =====  ==========  =========  ==========

Rotterdam's subset has 16 buildings in one block: 91 % of its AOI's poses are invalid, so an epoch is 45
steps (Berlin's 407). There the 20 epochs fall short of 0.9 whatever the batch (8, 16: 0.78, 0.77 on the
per-epoch monitor), peak rate (1e-2, 2e-2: 0.85, 0.81), orientation weight (5: 0.80) or weight decay (0:
0.81); more epochs do: ``--epochs 60`` (cpu-demo otherwise) reaches A 1nn 0.999, 3nn 1.000, C 2D
D<1 0.485, D<3 0.900 there.

``CPU_SMALL`` was tuned on the embedded Berlin sample (Kreuzberg tile): a 30 x 30 m AOI centred on
(391490, 5817850) EPSG:25833, AOI preset ``demo`` (step 10 m, yaw every 5 degrees) with pitch 0, 3, 6,
rendered at 80x60 (3,672 views, 3,094 valid; 2,325 valid training views, 769 valid mid-points).
Measured there (2 shared cores, 1 torch thread, other jobs running, so ~120 images/s instead of the
~1,150 of an idle machine with 2 threads), task A on the training views / task C on the mid-points:

==================================  =====  =====  ==========  =========  ==========
settings (all else as below)        A 1nn  A 3nn  C D<1 (2D)  C D<3 4D   C xy median
==================================  =====  =====  ==========  =========  ==========
12 epochs, lr 3e-3 (the old test)   0.52   0.79   0.32        0.39       8.4 m
24 epochs, lr 3e-3                  0.87   0.97   0.40        0.46       7.3 m
24 epochs, lr 3e-3, at 40x30        0.80   0.95   0.22        0.25       11.5 m
30 epochs, lr 3e-3                  0.93   0.98   0.37        0.47       7.3 m
24 epochs, lr 1e-2                  0.95   0.99   0.39        0.54       7.7 m
**30 epochs, lr 6e-3 (CPU_SMALL)**  0.96   0.99   0.43        0.55       6.8 m
task B (shuffled), CPU_SMALL        0.15   0.34
constant prediction (mean label)    0.00          0.00        0.02       10.1 m
==================================  =====  =====  ==========  =========  ==========

The epoch count matters most; a higher peak learning rate helps (onecycle keeps it stable up to 1e-2);
40x30 images are about twice as fast per image but learn less per epoch and interpolate far worse.

For a larger AOI (more views, so more steps per epoch) fewer epochs reach the same 1nn. ``CPU_DEMO``
is the recommendation for ``citygeo demo``, measured on a 60 x 60 m AOI at the same centre (step 10,
yaw 5, pitch 0, 3, 6, 80x60: 13,464 views, 6,995 valid training views, 3,665 valid mid-points; same
shared machine, 1 thread, 130-200 images/s; ~6 s per epoch expected on 2 idle cores):

=========================  =====  =====  ==========  =========  ===========
60 x 60 m                  A 1nn  A 3nn  C D<1 (2D)  C D<3 4D   C xy median
=========================  =====  =====  ==========  =========  ===========
12 epochs, lr 6e-3         0.77   0.92   0.30        0.57       8.8 m
**20 epochs (CPU_DEMO)**   0.94   0.98   0.40        0.67       7.1 m
constant prediction        0.00          0.03        0.007      21.9 m
=========================  =====  =====  ==========  =========  ===========
"""

from __future__ import annotations

from typing import Any

from citygeo.errors import CityGeoError

CPU_TRAIN: dict[str, Any] = {"arch": "resnet18-w0.25", "orientation": "circle", "orientation_weight": 3.0,
                             "batch_size": 32, "lr": 3e-3, "schedule": "onecycle", "epochs": 16,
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

CPU_EXPERIMENTS: dict[str, Any] = {"task": "A", "arch": "resnet18-w0.25", "input": "edges+faces", "epochs": 12,
                                   "batch_size": 32, "lr": 3e-3, "orientation": "circle", "orientation_weight": 3.0,
                                   "progress": False, "device": "auto"}
"""The CPU settings of :mod:`pipeline.experiments` and its real-data tests (small AOIs: the continuous orientation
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
"""Keys a preset may hold for ``train.main`` callers that ``citygeo train`` never takes from it."""


def default_for(device: str | None) -> str:
    """The preset used when none is named: :data:`CUDA_DEFAULT` where training runs on CUDA (``cuda``,
    ``cuda:N``, or ``auto`` with a GPU present), else :data:`CPU_DEFAULT`."""
    d = (device or "auto").strip().lower()
    if d == "auto":
        import torch

        cuda = torch.cuda.is_available()
    else:
        cuda = d.startswith("cuda")
    return CUDA_DEFAULT if cuda else CPU_DEFAULT


def apply(name: str | None, device: str | None, given: dict[str, Any]) -> dict[str, Any]:
    """Training settings: the preset ``name`` (or the device's default), overridden by every ``given`` value
    that is not None (the CLI's preset-held flags default to None, so a flag given on the command line always
    wins, even where it equals a built-in default). The result holds ``preset``."""
    name = name or default_for(device)
    base = {} if name == NO_PRESET else {k: v for k, v in training_preset(name).items() if k not in NOT_FROM_PRESET}
    out = {**base, **{k: v for k, v in given.items() if v is not None or k not in base}}
    out["preset"] = name
    return out
