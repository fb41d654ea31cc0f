"""The service's workers: processes that each load the map once, and the bounded queue in front of them.

``--workers N`` starts N processes (``spawn``: no state is inherited from the server), each of which opens
the map with :class:`pipeline.serve.engine.Engine` and sizes its threads once (:func:`size_threads`: Dr.Jit's
pool and torch's intra-op threads, ``--threads T``, by default the cores shared out), so two requests never
share a Dr.Jit pool. ``--workers 0`` answers in the server process itself, one request at a time (tests,
a notebook). :class:`Pool` admits at most ``workers + queue`` requests at once; one more is refused
(:class:`Busy`: the app answers 503 with ``Retry-After``).
"""

from __future__ import annotations

import asyncio
import logging
import os
import traceback
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path
from typing import Any

from citygeo.errors import CityGeoError

log = logging.getLogger("citygeo")
_ENGINE: Any = None  # the worker process's engine (set by _start)


class Busy(Exception):
    """Every worker is busy and the queue is full."""


def default_threads(workers: int) -> int:
    """The cores this process may use, shared out among ``workers`` (at least 1 each)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, cores // max(1, workers))


def size_threads(threads: int) -> None:
    """Size this process's Dr.Jit pool and torch's threads once, before the first kernel (the one place the
    service does it). Uses the project's thread owner (``render.threads.configure``) where it exists."""
    try:
        from render.threads import configure  # type: ignore[import-not-found]
    except ImportError:
        configure = None
    if configure is not None:
        configure(threads)
        return
    os.environ["OMP_NUM_THREADS"] = str(threads)
    import drjit
    import torch

    drjit.set_thread_count(threads)
    torch.set_num_threads(threads)


def _start(path: str, search: str | None, device: str, threads: int) -> None:
    """A worker's start: threads sized (0: left as they are), then the map opened (the network, the database,
    the scenes)."""
    global _ENGINE
    if threads:
        size_threads(threads)
    from pipeline.serve.engine import Engine

    _ENGINE = Engine(path, search=search, device=device)


def _describe() -> dict[str, Any]:
    return _ENGINE.describe()


def _locate(fields: dict[str, str], files: dict[str, bytes]) -> tuple[int, dict[str, Any]]:
    """(status, body) of one request: 200 and the answer, 400 and the user's mistake, 500 and one line."""
    try:
        return 200, _ENGINE.locate(fields, files)
    except CityGeoError as exc:
        return 400, {"error": str(exc).splitlines()[0] if str(exc) else "bad request"}
    except Exception as exc:  # noqa: BLE001 - a bug: logged with its traceback, answered in one line
        log.error("serve: internal error\n%s", traceback.format_exc())
        return 500, {"error": f"internal error: {type(exc).__name__}"}


def _pid() -> int:
    return os.getpid()


class Pool:
    """The workers and the admission count (see the module doc)."""

    def __init__(self, path: str | Path, *, workers: int = 1, threads: int | None = None, queue: int | None = None,
                 search: str | None = None, device: str = "cpu") -> None:
        if workers < 0:
            raise CityGeoError(f"--workers {workers}: must be 0 or more")
        self.workers = workers
        self.threads = threads or (default_threads(workers) if workers else 0)  # 0: the process's own
        self.capacity = max(1, workers) + (queue if queue is not None else 2 * max(1, workers))
        self.pending = 0
        self.served = 0
        self.ready = False
        args = (str(path), search, device, self.threads)
        self.executor: Executor
        if workers == 0:
            _start(*args)
            self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="citygeo-serve")
        else:
            import multiprocessing as mp

            self.executor = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                                initializer=_start, initargs=args)

    async def warm_up(self) -> list[int]:
        """Start every worker (each opens the map) and wait for them; returns their process ids."""
        loop = asyncio.get_running_loop()
        pids = await asyncio.gather(*(loop.run_in_executor(self.executor, _pid) for _ in range(max(1, self.workers))))
        self.map_info = await loop.run_in_executor(self.executor, _describe)
        self.ready = True
        return sorted(set(pids))

    async def locate(self, fields: dict[str, str], files: dict[str, bytes]) -> tuple[int, dict[str, Any]]:
        """One request through a worker; :class:`Busy` when ``capacity`` requests are in already."""
        if self.pending >= self.capacity:
            raise Busy()
        self.pending += 1
        try:
            loop = asyncio.get_running_loop()
            return await loop.run_in_executor(self.executor, _locate, fields, files)
        finally:
            self.pending -= 1
            self.served += 1

    def close(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)
