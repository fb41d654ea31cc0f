"""``citygeo render --dask local:N`` / ``--scheduler tcp://HOST:8786``: rendering spread over Dask workers.

**Units.** The input is an AOI bundle, a tiles folder (``citygeo tiles``) or several AOI bundles. Each
tile (or bundle) is cut into ``shards`` parts with :mod:`render.run`'s shard mechanism; a *unit* is one
(tile, shard) and renders into its own part folder ``OUT/.parts/<tile>/<k>of<n>``. A unit renders into
``<part>.partial`` with the stage's chunk-level resume and renames it to ``<part>`` when finished, so a
unit is idempotent: run again after it finished, it returns at once; run again after its worker died, it
continues from the chunks recorded (a chunk being written is rendered again; chunks are written whole).
Views are deterministic, so a retried unit neither loses nor duplicates views.

**Scheduling.** Units are submitted to ``dask.distributed`` with ``retries`` (a unit that raises is run
again) and the scheduler's ``allowed-failures`` (a unit whose worker dies, e.g. killed or out of memory,
is given to another worker). ``dask="local:N"`` starts a ``LocalCluster`` of N single-threaded worker
processes on this machine (the renderer of each uses ``cores / N`` threads); ``scheduler`` connects to a
running scheduler, whose workers must see the same paths (a shared file system); their renderers use all
the cores of their machine, or ``CITYGEO_THREADS`` (set in the workers' environment). Each worker sizes its
Dr.Jit pool once when it starts (:func:`worker_threads_plugin`), never per unit. With
neither, the same units run one after another in this process.

**Merge.** The shards of each tile are merged with :func:`render.merge.merge_shards`. A single bundle's merged
dataset is ``OUT``. The tiles of a tiles folder are joined into one dataset ``OUT`` in tile order
(:func:`render.merge.mosaic`): poses get global ids and global grid indices, ``aoi`` in ``render.json`` becomes the
frame of the whole tile grid (origin, size), and the training positions that neighbouring tiles share on
their borders are kept once (from the first tile that has them). The final dataset is written aside and
moved into place, which also removes ``OUT/.parts``; the result does not depend on the number of
workers or shards (rerun with other numbers: the plan saved in ``.parts`` is kept). Several AOI bundles
give one dataset each, ``OUT/<folder name>``, indexed by ``OUT/datasets.json`` (written last).
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from citygeo.bundle import AOI_JSON, read_bundle
from citygeo.checks import renamed_argument
from citygeo.errors import CityGeoError
from citygeo.io import check_output_dir, claim_dir, json_digest, output_dir, read_json, replace, write_json
from citygeo.tiles import is_tiles_dir, read_tiles
from render.merge import merge_shards, mosaic, views_per_second
from render.run import render_aoi
from render.store import (
    DATASET_KIND,
    DATASETS_JSON,
    PARTS,
    RENDER_JSON,
    portable_paths,
    read_render_json,
    write_render_json,
)
from render.threads import cpu_cores

logger = logging.getLogger("citygeo")

PLAN_JSON = "plan.json"
DEFAULT_RETRIES = 3
CONNECT_TIMEOUT_S = 10.0
SINGLE = "aoi"
"""The part folder name of a plain AOI bundle (tiles use their own names)."""


# -- plan -------------------------------------------------------------------------------------------------
def parse_local(text: str) -> int:
    """``local:N`` (or ``N``) -> N workers."""
    t = str(text).strip().lower()
    t = t[len("local:"):] if t.startswith("local:") else t
    try:
        n = int(t)
        if n < 1:
            raise ValueError
    except ValueError:
        raise CityGeoError(f"bad --dask {text!r}: use local:N with N >= 1 workers, e.g. local:2") from None
    return n


def _tiles(source: Path | list[Path]) -> tuple[dict[str, Any] | None, list[tuple[str, Path]]]:
    """(tiles index or None, [(name, bundle folder)]) of an AOI bundle, a tiles folder or several bundles."""
    if isinstance(source, list):
        named: list[tuple[str, Path]] = []
        for p in source:
            if is_tiles_dir(p):
                raise CityGeoError(f"{p}: a tiles folder; render it on its own, not with other folders")
            read_bundle(p)
            name, k = p.resolve().name, 2
            while name in {n for n, _ in named} or name.startswith("."):
                name, k = f"{p.resolve().name}_{k}", k + 1
            named.append((name, p))
        return None, named
    if is_tiles_dir(source):
        index = read_tiles(source)
        tiles = [(t["name"], source / t["path"]) for t in index["tiles"]]
        if not tiles:
            raise CityGeoError(f"{source}: the tiles index lists no tiles")
        return index, tiles
    read_bundle(source)  # a clear error when it is neither
    return None, [(SINGLE, source)]


def _fingerprint(source: Path | list[Path], index: dict[str, Any] | None, options: dict[str, Any]) -> str:
    paths = source if isinstance(source, list) else [source]
    if index is not None:
        ident: Any = index["params"]
    else:
        ident = [hashlib.sha256((p / AOI_JSON).read_bytes()).hexdigest() for p in paths]
    return json_digest({"source": [str(p.resolve()) for p in paths], "ident": ident, "options": options}, 16)


def _n_views(bundle: Path, options: dict[str, Any]) -> int:
    """Views a unit of ``bundle`` renders in all (its renderable poses, at most ``limit``)."""
    import pandas as pd

    split, limit = options.get("split", "all"), options.get("limit")
    t = pd.read_parquet(bundle / "poses.parquet", columns=["split", "valid"])
    if split != "all":
        t = t[t["split"].astype(str) == split]
    n = int(t["valid"].sum())
    return min(n, int(limit)) if limit else n


def plan_units(source: Path | list[Path], out: Path, options: dict[str, Any], shards: int | None, workers: int
               ) -> tuple[dict[str, Any] | None, list[dict[str, Any]], str]:
    """The units of the job (kept from an earlier run of the same job); also the tiles index and fingerprint."""
    index, tiles = _tiles(source)
    fp = _fingerprint(source, index, options)
    plan_path = out / PARTS / PLAN_JSON
    old = read_json(plan_path, missing_ok=True)
    if old is not None and old.get("fingerprint") == fp and (shards is None or old.get("shards") == shards):
        return index, old["units"], fp
    if shards is None:  # enough units to keep every worker busy, whole tiles when there are many
        shards = max(1, math.ceil(2 * workers / len(tiles))) if workers > 1 else 1
    if shards < 1:
        raise CityGeoError(f"--shards {shards}: at least one part per tile")
    units = []
    for name, bundle in tiles:
        n = max(1, min(shards, _n_views(bundle, options)))
        for k in range(n):
            units.append({"tile": name, "bundle": str(bundle.resolve()), "shard": [k, n],
                          "part": str((out / PARTS / name / (f"{k + 1}of{n}" if n > 1 else "full")).resolve()),
                          "options": options})
    claim_dir(out, DATASET_KIND)
    (out / PARTS).mkdir(parents=True, exist_ok=True)
    if old is not None and old.get("fingerprint") != fp:
        for d in (out / PARTS).iterdir():  # parts of another job
            if d.is_dir():
                shutil.rmtree(d, ignore_errors=True)
    write_json(plan_path, {"fingerprint": fp, "shards": shards, "units": units})
    return index, units, fp


# -- one unit (runs on a worker) ------------------------------------------------------------------------
def render_unit(unit: dict[str, Any]) -> dict[str, Any]:
    """Render one (tile, shard) into its part folder; idempotent (see the module docstring)."""
    final = Path(unit["part"])
    done = read_json(final / RENDER_JSON, missing_ok=True)
    if done is not None:
        return _unit_result(unit, done, cached=True)
    size_pool(unit.get("threads"))  # a no-op after the worker's start-up sizing (WorkerThreads)
    partial = final.with_name(final.name + ".partial")
    partial.parent.mkdir(parents=True, exist_ok=True)
    opts = dict(unit["options"])  # the plan keeps the option's name of its first runs ("size"): resumable
    size = opts.pop("size", None)
    opts["image_size_px"] = tuple(size) if size is not None else None
    meta = render_aoi(unit["bundle"], partial, shard=tuple(unit["shard"]), resume=True, progress=False,
                      on_chunk=unit.get("on_chunk"), **opts)
    if final.exists():  # left by an interrupted finish: its render.json is gone, so it is not a part

        shutil.rmtree(final)
    try:
        replace(partial, final)
    except OSError:
        if read_json(final / RENDER_JSON, missing_ok=True) is None:  # not a twin attempt that finished first
            raise
    return _unit_result(unit, meta, cached=False)


def _unit_result(unit: dict[str, Any], meta: dict[str, Any], cached: bool) -> dict[str, Any]:
    return {"tile": unit["tile"], "shard": unit["shard"], "views": int(meta["views"]),
            "seconds": float(meta.get("seconds") or 0.0), "cached": cached, "pid": os.getpid()}


def size_pool(threads: int | str | None = None) -> int:
    """Size this process's Dr.Jit pool and torch threads once (:func:`render.threads.configure`): ``threads``,
    else ``CITYGEO_RENDER_THREADS`` (the older name), ``CITYGEO_THREADS``, the cores. Later calls: no-ops."""
    from render.threads import configure
    from render.variant import prepare_environment

    threads = threads or os.environ.get("CITYGEO_RENDER_THREADS") or None
    prepare_environment()  # the libLLVM choice, before Dr.Jit is imported
    import drjit  # noqa: F401 - imported here so that configure sizes the pool now, before any kernel

    return configure(int(threads) if threads else None)


def worker_threads_plugin(threads: int | None) -> Any:
    """A Dask ``WorkerPlugin``: each worker sizes its pool once when it starts (:func:`size_pool`), never per
    unit (``threads``: None on a remote cluster's workers, whose machine's cores or environment decide)."""
    from distributed import WorkerPlugin

    class WorkerThreads(WorkerPlugin):
        def __init__(self, n: int | None) -> None:
            self.threads = n

        def setup(self, worker: Any) -> None:
            size_pool(self.threads)

    return WorkerThreads(threads)


# -- running the units --------------------------------------------------------------------------------------
@contextmanager
def connect(scheduler: str | None = None, local: int | None = None) -> Iterator[Any]:
    """A ``distributed.Client``: to ``scheduler`` or to a new ``LocalCluster`` of ``local`` workers."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise CityGeoError("Dask is not installed: pip install 'citygeo[scale]' (dask and distributed)") from None
    cluster = None
    try:
        if local is not None:
            cluster = LocalCluster(n_workers=local, threads_per_worker=1, processes=True, dashboard_address=None,
                                   silence_logs=logging.ERROR)
            client = Client(cluster)
            client.register_plugin(worker_threads_plugin(max(1, cpu_cores() // local)), name="citygeo-threads")
        else:
            try:
                client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
            except (OSError, TimeoutError, ValueError) as exc:
                raise CityGeoError(f"cannot reach the Dask scheduler at {scheduler} ({exc}); start one with "
                                   "`dask scheduler` and workers with `dask worker ADDRESS`, or use --dask "
                                   "local:N") from None
            client.register_plugin(worker_threads_plugin(None), name="citygeo-threads")
    except BaseException:
        if cluster is not None:
            cluster.close()
        raise
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _check_paths(client: Any, paths: list[str]) -> None:
    """Every worker must see the bundles and the output folder."""
    def visible(ps: list[str]) -> list[str]:
        return [p for p in ps if not os.path.exists(p)]

    missing = client.run(visible, paths)
    for worker, lost in missing.items():
        if lost:
            raise CityGeoError(f"Dask worker {worker} cannot see {lost[0]}: the workers need the same paths as "
                               "this machine (a shared file system)")


def _run_units(units: list[dict[str, Any]], client: Any | None, retries: int, progress: bool) -> list[dict]:
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(_unit_views(u) for u in units), unit=" views", desc="render", dynamic_ncols=True,
                   disable=None)
    results: list[dict[str, Any]] = []
    try:
        if client is None:
            for u in units:
                results.append(render_unit(u))
                if bar is not None:
                    bar.update(results[-1]["views"])
            return results
        from distributed import as_completed

        futures = {client.submit(render_unit, u, key=f"citygeo-render-{u['fp']}-{u['tile']}-{u['shard'][0]}",
                                 retries=retries, pure=False): u for u in units}
        for fut in as_completed(futures):
            u = futures[fut]
            try:
                res = fut.result()
            except CityGeoError:
                raise
            except Exception as exc:  # noqa: BLE001 - KilledWorker, errors after the retries
                raise CityGeoError(f"rendering {u['tile']} part {u['shard'][0] + 1}/{u['shard'][1]} failed "
                                   f"after {retries} retries: {type(exc).__name__}: {exc}") from exc
            results.append(res)
            if bar is not None:
                bar.update(res["views"])
    finally:
        if bar is not None:
            bar.close()
    return results


def _unit_views(u: dict[str, Any]) -> int:
    return int(u.get("views", 0))


# -- the stage ----------------------------------------------------------------------------------------------
def render_distributed(source: str | Path | list[str | Path], out_dir: str | Path, *, scheduler: str | None = None,
         dask: str | None = None, shards: int | None = None, retries: int = DEFAULT_RETRIES, progress: bool = True,
         variant: str | None = None, image_size_px: tuple[int, int] | None = None, fov_deg: float | None = None,
         depth_far: float | None = None, batch: int | None = None, split: str = "all",
         limit: int | None = None, chunk_views: int | None = None, resume: bool = True,
         on_chunk: Callable[[int], None] | None = None, size: tuple[int, int] | None = None) -> dict[str, Any]:
    """Render an AOI bundle, several bundles or a tiles folder on ``dask.distributed`` workers (or in this process).

    Parameters
    ----------
    source : str, Path or list of them
        An AOI bundle, a tiles folder (``citygeo tiles``: rendered tile by tile into one dataset), or a list of
        bundles (one dataset each, ``OUT/<folder name>``, indexed by ``OUT/datasets.json``, written last).
    out_dir : str or Path
        The dataset folder to write; the parts of an interrupted run in it are reused (see ``resume``).
    scheduler : str, optional
        The address of a running Dask scheduler (``tcp://head:8786``); the workers must see the same paths.
    dask : str, optional
        ``local:N``: a LocalCluster of N single-threaded worker processes on this machine.
    shards : int, optional
        Parts per tile (default: enough to keep every worker busy).
    retries : int
        Times a failed part is run again (a part whose worker dies goes to another worker).
    progress : bool
        Show a progress bar (it switches itself off where stderr is not a terminal).
    variant : str, optional
        The Mitsuba variant of every part (see :func:`render.render_aoi`).
    image_size_px : (int, int), optional
        Image width and height in pixels (default: the bundle's preset's).
    fov_deg : float, optional
        The horizontal field of view in degrees.
    depth_far : float, optional
        The depth normalization range in metres.
    batch : int, optional
        Views per launch.
    split : {"all", "train", "test"}
        The grid poses to render.
    limit : int, optional
        Render only this many poses of each bundle.
    chunk_views : int, optional
        Views per zarr chunk.
    resume : bool
        Reuse the finished parts of an earlier run (False discards them).
    on_chunk : callable, optional
        Called after each chunk in the process that renders a part (on a worker: it must pickle).
    size : (int, int), optional
        Deprecated name of ``image_size_px`` (a :class:`DeprecationWarning`).

    Returns
    -------
    dict
        The ``render.json`` of the dataset (with ``distributed``: scheduler, workers, parts, wall time and
        views per second), or for a list the summary held by ``OUT/datasets.json``.

    Raises
    ------
    CityGeoError
        No source, a missing bundle or tiles folder, an output folder that is not a dataset, a scheduler that
        cannot be reached, or a part that fails after its retries.
    """
    t0 = time.perf_counter()
    if scheduler and dask:
        raise CityGeoError("give either --scheduler ADDRESS or --dask local:N, not both")
    if retries < 0:
        raise CityGeoError(f"--retries {retries}: zero or more")
    local = parse_local(dask) if dask else None
    many = isinstance(source, list | tuple) and len(source) > 1
    if isinstance(source, list | tuple):
        if not source:
            raise CityGeoError("no AOI folder given")
        source = [Path(p) for p in source] if many else Path(source[0])
    else:
        source = Path(source)
    size = renamed_argument(image_size_px, size, "image_size_px", "size", "render_distributed")
    out = _check_out(Path(out_dir), source if many else [source], resume)
    options: dict[str, Any] = {"variant": variant, "size": list(size) if size else None, "fov_deg": fov_deg,
                               "batch": batch, "split": split, "limit": limit, "chunk_views": chunk_views}
    if depth_far is not None:
        options["depth_far"] = depth_far
    with _maybe_client(scheduler, local) as client:
        workers = local or (_workers(client) if client is not None else 1)
        index, units, fp = plan_units(source, out, options, shards, workers)
        done = read_json(out / (DATASETS_JSON if many else RENDER_JSON), missing_ok=True) if resume else None
        if done is not None and (done.get("distributed") or {}).get("fingerprint") == fp:
            if progress:
                logger.info(f"render: {out} is already rendered by this job ({done.get('views')} views)")
            return done
        threads = max(1, cpu_cores() // local) if local else None
        n_views = {b: _n_views(Path(b), options) for b in {u["bundle"] for u in units}}  # one read per bundle
        for u in units:
            u["fp"], u["threads"] = fp, threads
            u["on_chunk"] = on_chunk
            u["views"] = _shard_views(n_views[u["bundle"]], *u["shard"])
        if client is not None:
            _check_paths(client, [str(out.resolve())] + sorted({u["bundle"] for u in units}))
        t_render = time.perf_counter()
        results = _run_units(units, client, retries, progress)
        render_wall = time.perf_counter() - t_render
        n_workers = workers if client is not None else 0
        address = scheduler or (client.scheduler.address if client is not None else None)
    info = {"fingerprint": fp, "scheduler": address, "workers": n_workers, "units": len(units),
            "retries": retries, "render_wall_seconds": round(render_wall, 3),
            "unit_pids": sorted({r["pid"] for r in results}),
            "units_cached": sum(r["cached"] for r in results)}
    by_tile: dict[str, list[dict[str, Any]]] = {}
    for u in units:
        by_tile.setdefault(u["tile"], []).append(u)
    tile_dirs = [_merge_tile(out, name, us, progress) for name, us in by_tile.items()]
    if many:
        return _finish_many(list(by_tile), tile_dirs, out, info, t0)
    if index is None:
        meta = _finish_single(tile_dirs[0], out, info, t0)
    else:
        meta = mosaic(index, list(by_tile), tile_dirs, out, info, progress, t0)
    return meta


def _check_out(out: Path, inputs: list[Path], resume: bool) -> Path:
    """``out`` resolved, when it is new, empty or a dataset / unfinished job of ours (the output rule of
    :mod:`citygeo.io`: never someone's folder); ``resume=False`` drops the parts of an earlier job."""
    out = check_output_dir(out, DATASET_KIND, inputs, replace=False)
    if not resume and (out / PARTS).is_dir():
        shutil.rmtree(out / PARTS)
    return out


def _workers(client: Any) -> int:
    try:
        client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
    except TimeoutError:
        raise CityGeoError(f"the Dask scheduler at {client.scheduler.address} has no workers; start some with "
                           "`dask worker ADDRESS --nthreads 1`") from None
    return len(client.scheduler_info()["workers"])


@contextmanager
def _maybe_client(scheduler: str | None, local: int | None) -> Iterator[Any]:
    if scheduler is None and local is None:
        yield None
        return
    with connect(scheduler, local) as client:
        yield client


def _shard_views(n_total: int, k: int, n: int) -> int:
    """Views of shard ``k`` of ``n`` of a bundle that renders ``n_total`` views."""
    return (n_total * (k + 1)) // n - (n_total * k) // n


def _merge_tile(out: Path, name: str, units: list[dict[str, Any]], progress: bool) -> Path:
    """The tile's dataset: its one part, or its shards merged (once) into ``.parts/<tile>/merged``."""
    parts = [Path(u["part"]) for u in sorted(units, key=lambda u: u["shard"][0])]
    if len(parts) == 1:
        return parts[0]
    merged = out / PARTS / name / "merged"
    if read_json(merged / RENDER_JSON, missing_ok=True) is None:
        merge_shards(parts, merged, progress=False)
    return merged


def _finish_single(dataset: Path, out: Path, info: dict[str, Any], t0: float) -> dict[str, Any]:
    """Move the one dataset to ``OUT`` (replacing ``OUT`` and its parts) with the job's record."""
    meta = read_render_json(dataset)
    meta["distributed"] = {**info, "wall_seconds": round(time.perf_counter() - t0, 3),
                           "views_per_s_wall": views_per_second(meta["views"], info["render_wall_seconds"])}
    with output_dir(out, DATASET_KIND) as tmp:  # a crash here loses this part only (its render.json moves first)
        replace(dataset / RENDER_JSON, tmp / RENDER_JSON)
        for item in dataset.iterdir():
            replace(item, tmp / item.name)
        write_render_json(tmp, meta)
    return meta


def _finish_many(names: list[str], datasets: list[Path], out: Path, info: dict[str, Any], t0: float
                 ) -> dict[str, Any]:
    """Move each bundle's dataset to ``OUT/<name>``; ``OUT/datasets.json`` indexes them."""
    metas = [read_render_json(d) for d in datasets]
    total = sum(int(m["views"]) for m in metas)
    info = {**info, "wall_seconds": round(time.perf_counter() - t0, 3),
            "views_per_s_wall": views_per_second(total, info["render_wall_seconds"])}
    summary = {"format": "citygeo-datasets", "views": total, "valid_views": sum(int(m["valid_views"]) for m in metas),
               "seconds": round(sum(float(m.get("seconds") or 0) for m in metas), 3),
               "variant": metas[0].get("variant"), "peak_memory_mb": max(m.get("peak_memory_mb") or 0 for m in metas),
               "datasets": {n: {"path": n, "aoi_dir": portable_paths(m, out).get("aoi_dir"), "views": m["views"],
                                "valid_views": m["valid_views"]} for n, m in zip(names, metas, strict=True)},
               "distributed": info}
    with output_dir(out, DATASET_KIND) as tmp:
        for name, d, m in zip(names, datasets, metas, strict=True):
            replace(d, tmp / name)
            write_render_json(tmp / name, {**m, "distributed": {**info, "dataset": name}})
        write_json(tmp / DATASETS_JSON, summary)
    return summary

