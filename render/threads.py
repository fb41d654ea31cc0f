"""The process's CPU threads: Dr.Jit's pool and torch's intra-op threads, sized once, here only.

Dr.Jit 1.4-1.5 (nanothread) can hang for ever when its pool **shrinks** while a worker is about to park
(``docs/threads.md``: the worker misses both the stop flag and the wake-up, and ``pool_set_size`` waits in
``join``). So no other module calls ``drjit.set_thread_count``: :func:`configure` sizes the pool once per
process, before the first kernel where it can (Dr.Jit then creates the pool at that size, with no shrink
at all), and every later call is a no-op that returns the size in place.

The count: ``threads`` (the ``--threads N`` option of ``render``, ``locate``, ``index`` and ``serve``), else
the environment variable ``CITYGEO_THREADS``, else the cores this process may run on. torch gets the same
count: at once where torch is imported already, else through ``OMP_NUM_THREADS`` (read when torch starts)
and :func:`explicit`, which :func:`learn.runtime.set_threads` honours. Dr.Jit and torch are imported only
inside the functions.
"""

from __future__ import annotations

import logging
import os
import sys

from citygeo.errors import CityGeoError

__all__ = ["ENV", "add_threads_argument", "configure", "configured", "cpu_cores", "explicit", "pool_size", "resizes",
           "threads_from_env"]

ENV = "CITYGEO_THREADS"
log = logging.getLogger("citygeo")

_size: int | None = None  # the pool size set by configure (None: not yet)
_explicit = False  # the size came from --threads or CITYGEO_THREADS
_applied = False  # Dr.Jit's pool has been sized
_resizes = 0  # drjit.set_thread_count calls made by this module (at most one)


def cpu_cores() -> int:
    """The cores this process may run on (its CPU affinity)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def threads_from_env() -> int | None:
    """``CITYGEO_THREADS`` as a positive count, None where unset or empty; a bad value is the user's error."""
    raw = os.environ.get(ENV, "").strip()
    if not raw:
        return None
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise CityGeoError(f"{ENV}={raw!r}: give a whole number of threads, at least 1")
    return n


def configure(threads: int | None = None) -> int:
    """Decide this process's thread count once and size Dr.Jit's pool and torch's threads with it.

    ``threads``: the count (``--threads``), else ``CITYGEO_THREADS``, else :func:`cpu_cores`. Dr.Jit's pool is
    sized now where Dr.Jit is imported already, else by :func:`render.variant.setup_variant` right after it
    imports Mitsuba, before any kernel (so the libLLVM choice still comes first). A second call changes
    nothing (one size per process, see the module doc); where it asks for another count it says so in a
    debug line. Returns the count.
    """
    global _size, _explicit
    if threads is not None and int(threads) < 1:
        raise CityGeoError(f"--threads {threads}: at least 1")
    want = int(threads) if threads is not None else threads_from_env()
    if _size is None:
        _size, _explicit = (want if want is not None else cpu_cores()), want is not None
        _size_torch(_size)
    elif want is not None and want != _size:
        log.debug("threads: keeping %d threads (asked for %d; the pool is sized once per process)", _size, want)
    if not _applied and "drjit" in sys.modules:
        _size_pool(_size)
    return _size


def _size_pool(n: int) -> None:
    global _applied, _resizes
    import drjit as dr

    if int(dr.thread_count()) != n:  # before the first kernel, the pool is created at this size: no shrink
        dr.set_thread_count(n)
        _resizes += 1
    _applied = True


def _size_torch(n: int) -> None:
    if "torch" in sys.modules:
        import torch

        if torch.get_num_threads() != n:
            torch.set_num_threads(n)
    elif _explicit or "OMP_NUM_THREADS" not in os.environ:
        os.environ["OMP_NUM_THREADS"] = str(n)  # torch's intra-op threads, when it starts


def configured() -> int | None:
    """The pool size :func:`configure` set (None before the first call)."""
    return _size


def explicit() -> int | None:
    """The count where the user gave one (``--threads`` or ``CITYGEO_THREADS``), else None: what torch's
    callers (:func:`learn.runtime.set_threads`) use instead of their own choice."""
    return _size if _explicit else None


def resizes() -> int:
    """How many times this module resized Dr.Jit's pool (tests: at most once per process)."""
    return _resizes


def add_threads_argument(parser: object) -> None:
    """The ``--threads N`` option (an :class:`argparse.ArgumentParser`): ``render``, ``locate``, ``index``,
    ``serve``. The command calls :func:`configure` with it before its first kernel."""
    from citygeo.checks import arg_int

    parser.add_argument("--threads", type=arg_int(1), default=None, metavar="N",  # type: ignore[attr-defined]
                        help=f"CPU threads for rendering and scoring (Dr.Jit's pool) and torch, set once "
                             f"(default: ${ENV}, else the cores this process may use)")


def pool_size() -> int:
    """Dr.Jit's pool size now (reading it is safe; only resizing is this module's)."""
    import drjit as dr

    return int(dr.thread_count())
