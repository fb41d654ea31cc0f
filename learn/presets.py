"""Named training settings: ``citygeo train --preset NAME`` and ``train.main({**CPU_SMALL, "dataset": ...})``.

``citygeo train`` starts from a preset and applies the flags given on the command line over it (a flag
always wins, whatever its value). Without ``--preset`` the choice is device-aware: ``cpu-demo``
(:data:`CPU_DEFAULT`) on a CPU, ``paper`` (:data:`CUDA_DEFAULT`) on CUDA. A preset never chooses the input
type (``--input``, default edges): that is the experiment's variable. config.json records the preset.

``paper``: the paper's setting as far as it states one: ResNet-50 through conv4_x (``resnet50-c4``,
8.54 M parameters, the paper's "around 8.5 million"), the unweighted l2 loss on the w >= 0 quaternion,
160x120 (the store's size), 40 epochs; the optimizer and schedule are this project's (the paper names none).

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

# the continuous orientation target, weighted 3x: a 10 m step in a 30-60 m AOI is a far larger label
# change (0.17-0.33) than a 5 degree yaw step (0.087) or a 3 degree pitch step (0.052); see learn.labels
CPU_SMALL: dict[str, Any] = {"arch": "resnet18-w0.25", "input": "edges+faces", "epochs": 30, "batch_size": 32,
                             "lr": 6e-3, "schedule": "onecycle", "optimizer": "adamw", "orientation": "circle",
                             "orientation_weight": 3.0}

CPU_DEMO: dict[str, Any] = {**CPU_SMALL, "epochs": 20}

PAPER: dict[str, Any] = {"arch": "resnet50-c4", "epochs": 40, "batch_size": 64, "lr": 2e-3, "schedule": "onecycle",
                         "optimizer": "adamw", "loss": "l2", "orientation": "quaternion", "orientation_weight": 1.0}

PRESETS = {"cpu-small": CPU_SMALL, "cpu-demo": CPU_DEMO, "paper": PAPER}
CPU_DEFAULT = "cpu-demo"
CUDA_DEFAULT = "paper"
NOT_FROM_PRESET = ("input",)
"""Keys a preset holds for ``train.main`` callers but the CLI never takes from it."""


def preset(name: str) -> dict[str, Any]:
    """A copy of the named preset's settings."""
    from citygeo.errors import CityGeoError

    if name not in PRESETS:
        raise CityGeoError(f"unknown training preset {name!r}; choose {', '.join(PRESETS)}")
    return dict(PRESETS[name])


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
    that is not None (the CLI's flags default to None, so a flag given on the command line always wins,
    even where it equals a built-in default). The result holds ``preset``."""
    name = name or default_for(device)
    base = {k: v for k, v in preset(name).items() if k not in NOT_FROM_PRESET}
    out = {**base, **{k: v for k, v in given.items() if v is not None}}
    out["preset"] = name
    return out
