"""The training loop's inner part: one optimizer step (:class:`Step`) and one epoch of them (:func:`train_epoch`).

Nothing here waits on the host between steps: the three losses of each step are summed on the device (float64,
in the same order as the old per-step ``.item()`` sums, so ``metrics.jsonl`` keeps its figures) and read once at
the end of the epoch; the progress bar's running loss is read every :data:`POSTFIX_EVERY` steps only.

:func:`compile_model` is ``torch.compile`` where it can work: it needs a C++ compiler on the CPU (inductor
generates C++); without one, or when compiling fails on the first batch, the step runs the eager model and says
so once (:class:`Step` falls back by itself). :mod:`learn.train` and ``bench/train_throughput.py`` both drive
this module, so the bench measures the loop that trains.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from collections.abc import Iterable
from typing import Any

import numpy as np

from learn.optim import pose_loss

logger = logging.getLogger("citygeo")

POSTFIX_EVERY = 25
"""Steps between two updates of the progress bar's loss and images/s (each one reads the device)."""


def compiler_available() -> str | None:
    """The C++ compiler torch's inductor would use on the CPU (``$CXX``, c++, g++, clang++), or None."""
    for name in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def compile_model(model: Any, device: Any) -> tuple[Any, str | None]:
    """(``torch.compile(model)``, None), or (``model``, why not) where compiling cannot work here."""
    import torch

    if device.type == "cpu" and compiler_available() is None:
        return model, "no C++ compiler (c++, g++, clang++ or $CXX) for torch.compile on the CPU"
    try:
        return torch.compile(model), None
    except Exception as exc:  # noqa: BLE001 - e.g. an unsupported Python: train eagerly
        return model, f"torch.compile failed ({type(exc).__name__}: {exc})"


class Step:
    """One optimizer step on a batch: forward (``fwd``, possibly compiled, autocast), pose loss, backward, optimizer,
    schedule. Returns the detached (total, position, orientation) losses as a float64 tensor on the device.

    ``eager`` is the uncompiled model, run instead of ``fwd`` (for good) when ``fwd`` fails on its first batch,
    which is when ``torch.compile`` compiles.
    """

    def __init__(self, fwd: Any, opt: Any, sched: Any, scaler: Any, device: Any, *, amp: Any = None,
                 channels_last: bool = False, loss: str = "l2", orientation_weight: float = 1.0,
                 eager: Any = None) -> None:
        self.fwd, self.opt, self.sched, self.scaler, self.device = fwd, opt, sched, scaler, device
        self.amp, self.channels_last, self.loss, self.orientation_weight = amp, channels_last, loss, orientation_weight
        self.eager = eager
        self.fallback: str | None = None

    def forward(self, x: Any) -> Any:
        import torch

        with torch.autocast(self.device.type, dtype=self.amp, enabled=self.amp is not None):
            if self.eager is None or self.eager is self.fwd:
                return self.fwd(x)
            try:
                out = self.fwd(x)
            except Exception as exc:  # noqa: BLE001 - inductor's failures have many types; train eagerly
                self.fallback = f"torch.compile failed on the first batch ({type(exc).__name__}); training eagerly"
                logger.warning("warning: %s", self.fallback)
                self.fwd = self.eager
                return self.fwd(x)
            self.eager = None  # compiled and ran: no fallback from here on
            return out

    def __call__(self, x: Any, y: Any, weight: float | None = None) -> Any:
        import torch

        x = x.to(self.device, non_blocking=True)
        y = y.to(self.device, non_blocking=True)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        out = self.forward(x)
        total, lp, lo = pose_loss(out.float(), y, self.loss, self.orientation_weight)
        self.opt.zero_grad(set_to_none=True)
        self.scaler.scale(total if weight is None else total * weight).backward()
        if self.scaler.is_enabled():
            self.scaler.step(self.opt)
            self.scaler.update()
        else:
            self.opt.step()
        self.sched.step()
        return torch.stack([total, lp, lo]).detach().double()


def train_epoch(step: Step, batches: Iterable[tuple[Any, Any, Any]], weights: list[float] | None = None,
                bar: Any = None) -> tuple[np.ndarray, int]:
    """Run ``step`` over ``batches``; returns the batch-size-weighted sums of the three losses and the images seen.

    ``weights``: each step's loss weight (a DDP rank's share of the global batch); ``bar``: a tqdm bar, advanced
    every step, its loss and images/s shown every :data:`POSTFIX_EVERY` steps.
    """
    import torch

    sums = None
    seen = 0
    t0 = time.perf_counter()
    for i, (x, y, _) in enumerate(batches):
        b = len(y)
        losses = step(x, y, None if weights is None else weights[i]) * b
        sums = losses if sums is None else sums + losses
        seen += b
        if bar is not None:
            bar.update()
            if (i + 1) % POSTFIX_EVERY == 0:
                bar.set_postfix(loss=f"{float(sums[0]) / seen:.4f}",
                                img_s=f"{seen / (time.perf_counter() - t0):.0f}", refresh=False)
    if sums is None:
        return np.zeros(3), 0
    return sums.to("cpu", torch.float64).numpy(), seen
