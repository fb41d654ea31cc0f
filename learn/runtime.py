"""Where and how fast learn runs: the device, torch's CPU threads, mixed precision, library versions.

torch is imported inside the functions: ``citygeo --help`` and the CLI's argument parsing stay fast.
"""

from __future__ import annotations

import functools
import os
import platform
import time
from collections.abc import Callable
from typing import Any, ParamSpec, TypeVar

import numpy as np

from citygeo.errors import CityGeoError

P = ParamSpec("P")
R = TypeVar("R")


def cuda_available() -> bool:
    """Whether torch finds a CUDA device here."""
    import torch

    return bool(torch.cuda.is_available())


def resolve_device(name: str) -> Any:
    """``auto`` → cuda when available, else cpu; a clear error for CUDA where there is none."""
    import torch

    name = (name or "auto").lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            build = f"torch {torch.__version__}" + (" is a CPU-only build" if torch.version.cuda is None
                                                    else " finds no CUDA device")
            raise CityGeoError(f"--device {name}: CUDA is not available here ({build}); use --device cpu or auto")
        dev = torch.device(name)
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise CityGeoError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s)")
        return dev
    if name == "cpu":
        return torch.device("cpu")
    raise CityGeoError(f"unknown device {name!r}; use auto, cpu or cuda")


def cpu_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def auto_threads(samples: int = 5) -> int:
    """Torch CPU threads for a run: the cores not kept busy by other processes right now (at least 1).

    On a shared machine torch's OpenMP threads thrash when there are more runnable threads than cores
    (measured on 2 cores with other jobs running: 1 thread 190-420 images/s, 2 threads 7-105). The
    count of runnable tasks is sampled from ``/proc/loadavg`` (instantaneous, unlike the load average);
    where that is not readable, all cores.
    """
    cores = cpu_cores()
    seen = []
    for i in range(samples):
        try:
            with open("/proc/loadavg") as f:
                seen.append(int(f.read().split()[3].split("/")[0]) - 1)  # minus this process
        except (OSError, ValueError, IndexError):
            return cores
        if i + 1 < samples:
            time.sleep(0.01)
    return max(1, min(cores, cores - int(np.median(seen))))


def set_threads(threads: int | None) -> None:
    """torch's CPU threads: the count the user gave the process (``--threads`` / ``CITYGEO_THREADS``,
    :func:`render.threads.explicit`) where there is one, else ``threads``, else all cores; a stage that calls it
    is :func:`restores_torch_threads`."""
    import torch

    from render.threads import explicit

    n = explicit() or threads or cpu_cores()
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


def restores_torch_threads(fn: Callable[P, R]) -> Callable[P, R]:
    """Decorate a stage function that sets torch's thread count (:func:`set_threads`): the caller's count is back
    when it returns or raises (a notebook or a test calling several stages keeps its own)."""

    @functools.wraps(fn)
    def stage(*args: P.args, **kwargs: P.kwargs) -> R:
        import torch

        old = torch.get_num_threads()
        try:
            return fn(*args, **kwargs)
        finally:
            if torch.get_num_threads() != old:
                torch.set_num_threads(old)

    return stage


def default_channels_last(device: Any) -> bool:
    """The memory format :mod:`learn.train` uses when the settings leave it open: channels_last, on CUDA and on the
    CPU (oneDNN's convolutions, max-pooling and batch norm run faster on it; on 2 cores the demo's network trains
    1.2-1.5x faster and infers 1.35x faster than channels-first, ``bench/train_throughput.py``)."""
    return device.type in ("cuda", "cpu")


MATMUL_N = 2048


def matmul_gflops(threads: int | None = None, n: int = MATMUL_N, seconds: float = 1.0, rounds: int = 3) -> float:
    """The machine's float32 matmul rate in GFLOP/s: ``n`` x ``n`` products on torch's CPU threads (``threads``,
    default the current count), the best of ``rounds`` turns of about ``seconds / rounds`` each.

    The reference for "share of the machine's peak": a dense matmul is the fastest thing the CPU does, so a
    training's GFLOP/s over this rate says how much of the machine the training used.
    """
    import torch

    old = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        gen = torch.Generator().manual_seed(0)
        a, b = torch.rand(n, n, generator=gen), torch.rand(n, n, generator=gen)
        out = torch.empty(n, n)
        torch.mm(a, b, out=out)  # warm-up (thread pool, MKL's buffers)
        best = 0.0
        for _ in range(max(1, rounds)):
            k, t0 = 0, time.perf_counter()
            while True:
                torch.mm(a, b, out=out)
                k += 1
                dt = time.perf_counter() - t0
                if dt >= seconds / max(1, rounds):
                    break
            best = max(best, 2.0 * n ** 3 * k / dt / 1e9)
        return best
    finally:
        torch.set_num_threads(old)


def amp_dtype(setting: str, device: Any) -> Any:
    import torch

    if device.type != "cuda" or setting == "off":
        return None
    if setting == "auto":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return {"bf16": torch.bfloat16, "fp16": torch.float16}[setting]


def versions() -> dict[str, str]:
    """Versions recorded in a run's config.json."""
    import torch

    return {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "platform": platform.platform()}
