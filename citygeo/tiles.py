"""``citygeo tiles``: split a large city model into AOI bundles on a regular grid, reading it once.

**Grid.** The tiles are ``tile`` x ``tile`` metre squares laid from the lower-left corner of the bounding
box (``bbox`` in the model CRS, or ``bbox_wgs84`` as W,S,E,N degrees, turned into the model CRS by its
densified outline's bounds); the box is rounded up to whole tiles, so the last row and column may reach
past it. Tile ``(ix, iy)`` covers ``[x0 + ix*tile, x0 + (ix+1)*tile] x [y0 + iy*tile, ...]`` and is the
folder ``tile_<ix>_<iy>``: a normal AOI bundle (:mod:`citygeo.bundle`), built like ``citygeo aoi`` with
the same preset, grid and margin, whose ``aoi.json`` has a ``tile`` entry. Each tile keeps the buildings
within ``margin`` metres of it, neighbours' included. When ``step`` divides ``tile`` the tiles' pose grids
join into one grid (``tiles.json`` says ``grid_joins``); neighbouring tiles then share their border
row / column of training positions (each bundle is complete on its own). Tiles with no building inside
them (only margin buildings, or none) are not built; ``tiles.json`` counts them.

**Streaming.** The sources are read once. CityGML streams through the CityGML reader into a builder-like
sink: when a building ends, its raw polygons are pickled to the spill file of every tile whose margin box
its bounds reach (``DIR/.spill/tile_<ix>_<iy>.pkl``, written through a bounded buffer); CityJSON streams
the same way, one CityJSONSeq feature at a time (a plain CityJSON document is parsed whole by its
loader). OBJ files are loaded whole (they are tile-sized) and split into per-tile pieces; OSM and
footprint files are read as 2D footprints for the whole file and extruded per tile. Each tile's city is
then built from its spill alone (:class:`~citygeo.city.CityBuilder`: the same validation, facets and
footprints as a whole-file load), so memory is bounded by one tile, not by the city, beyond what a
format's reader holds (2D footprints for OSM, the document for plain CityJSON).

**Resume.** ``tiles.json`` is written last and marks a finished run; the spill stays until then. A rerun
with the same inputs and settings skips the reading pass if it finished (``.spill/plan.json``) and every
tile already built with these settings. Other settings in a folder with tiles raise an error unless
``overwrite``.

The jobs live in three modules: :mod:`citygeo.tile_plan` (the grid and the area), :mod:`citygeo.tile_spill`
(the streaming pass into the spill and a tile's city built from it) and this one (the stage: the read pass's
plan, the tiles built from it, resume, and the reader of a finished folder, :func:`read_tiles`).
"""

from __future__ import annotations

import fnmatch
import json
import math
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from pyproj import CRS

from citygeo.aoi import GridOptions, aoi_from_city
from citygeo.bundle import AOI_JSON
from citygeo.crs import CRS_HINT, crs_label, parse_crs, to_wgs84
from citygeo.errors import CityGeoError, CRSError
from citygeo.io import MARKER, OutputKind, check_output_dir, claim_dir, json_digest, read_json, write_json
from citygeo.memory import peak_memory_mb
from citygeo.settings import GridSpec
from citygeo.sources import check_source_files
from citygeo.tile_plan import TileGrid, bbox_from_degrees, parse_bbox, swapped_bbox_note
from citygeo.tile_spill import SpillRouter, spill_sources, tile_city

TILES_JSON = "tiles.json"
SPILL_DIR = ".spill"
PLAN_JSON = "plan.json"
DEFAULT_TILE_M = 500.0


def _is_tiles_output(folder: Path) -> bool:
    """A tiles folder made before output markers: its index, or the plan of an unfinished read pass."""
    return is_tiles_dir(folder) or (folder / SPILL_DIR / PLAN_JSON).is_file()


TILES_KIND = OutputKind("tiles", "a tiles folder", (TILES_JSON, SPILL_DIR, "tile_*_*"), legacy=_is_tiles_output)
"""The output rule's kind of a ``citygeo tiles`` folder (:mod:`citygeo.io`)."""


def build_tile(job: dict[str, Any]) -> dict[str, Any]:
    """Build one tile bundle from its spill (runs in a worker process when ``jobs`` > 1)."""
    t0 = time.perf_counter()
    crs = CRS.from_wkt(job["crs_wkt"])
    city = tile_city(Path(job["spill"]), job["sources"], crs)
    by_path = {s["path"]: s for s in job["sources"]}
    entries = [{"path": s.path, "sha256": by_path[s.path]["sha256"], "format": s.format, "version": s.version,
                "counts": s.counts, "skipped": s.skipped, "repaired": s.repaired} for s in city.sources
               if s.path in by_path]
    grid = GridSpec(**job["grid"])
    area = job.get("pose_area")
    meta = aoi_from_city(city, job["out"], origin=tuple(job["origin"]), size=(job["tile"], job["tile"]),
                         grid=grid, preset=job["preset"], margin=job["margin"], terrain=job["terrain"],
                         sources=entries, t0=t0, extra={"tile": job["tile_entry"]},
                         pose_area=tuple(area) if area else None)
    return {"name": job["tile_entry"]["name"], "counts": meta["counts"], "seconds": meta["seconds"]}


# -- the stage --------------------------------------------------------------------------------------------
def make_tiles(
    sources: list[str | Path],
    out: str | Path,
    *,
    bbox: tuple[float, float, float, float] | None = None,
    bbox_wgs84: tuple[float, float, float, float] | None = None,
    tile: float = DEFAULT_TILE_M,
    options: GridOptions | None = None,
    jobs: int = 1,
    overwrite: bool = False,
    progress: bool = True,
    clip: bool = False,
) -> dict[str, Any]:
    """Split a large city model into AOI bundles on a regular grid (the sources streamed once).

    Parameters
    ----------
    sources : list of str or Path
        City model files (any format :func:`citygeo.load_city` reads).
    out : str or Path
        The folder for the tiles (``out/tile_<ix>_<iy>``) and their index ``out/tiles.json``.
    bbox : (float, float, float, float), optional
        The area to tile as (min x, min y, max x, max y) in the model CRS; give it or ``bbox_wgs84``.
    bbox_wgs84 : (float, float, float, float), optional
        The area in WGS84 degrees as (west, south, east, north).
    tile : float
        The tile side in metres.
    options : GridOptions, optional
        The grid preset and its overrides, the CRS, margin and terrain of every tile.
    jobs : int
        Tiles built at once, one process each.
    overwrite : bool
        Replace tiles built with other settings (else they are an error).
    progress : bool
        Show a progress bar (it switches itself off where stderr is not a terminal).
    clip : bool
        Poses outside the area (in tiles that reach past it) are invalid, reason ``outside_area``, so they are
        not rendered.

    Returns
    -------
    dict
        The ``tiles.json`` content: the grid (``origin``, ``tile``, ``nx``, ``ny``), ``tiles`` (one entry per
        built tile with its path and counts), ``counts``, ``bbox_wsen``, ``area``, ``seconds`` and peak memory.

    Raises
    ------
    CityGeoError
        Both or neither area given, a bad area or tile size (with a hint where W,S,E,N look swapped), an area
        with no buildings, or tiles of other settings without ``overwrite``.
    """
    t0 = time.perf_counter()
    if (bbox is None) == (bbox_wgs84 is None):
        raise CityGeoError("give the area either as --bbox MINX,MINY,MAXX,MAXY (model CRS) or as "
                           "--bbox-wgs84 W,S,E,N")
    if not (tile > 0 and math.isfinite(tile)):
        raise CityGeoError(f"bad --tile {tile}: the tile size must be a positive number of metres")
    options = (options or GridOptions()).checked()
    preset, margin, terrain, crs = options.preset, float(options.margin), options.terrain, options.crs
    if jobs < 1:
        raise CityGeoError(f"bad --jobs {jobs}: at least one")
    grid = options.grid()
    paths = check_source_files(sources)
    target = parse_crs(crs) if crs is not None else None
    out = check_output_dir(out, TILES_KIND, paths, replace=False)
    spill = out / SPILL_DIR
    read_params = {
        "sources": [{"path": str(p.resolve()), "size": p.stat().st_size, "mtime_ns": p.stat().st_mtime_ns}
                    for p in paths],
        "bbox": list(bbox) if bbox else None, "bbox_wgs84": list(bbox_wgs84) if bbox_wgs84 else None,
        "tile": float(tile), "margin": float(margin), "crs": crs_label(target),
    }
    read_key = json_digest(read_params, 16)
    tile_params = {"read": read_key, "grid": grid.as_dict(), "preset": preset, "terrain": terrain}
    if clip:
        tile_params["clip"] = True
    tile_key = json_digest(tile_params, 16)

    index_path = out / TILES_JSON
    if index_path.is_file():
        old = read_json(index_path)
        if old.get("params", {}).get("tiles") == tile_key and all(
                _tile_done(out / t["name"], tile_key) for t in old.get("tiles", [])):
            return old
        if old.get("params", {}).get("tiles") != tile_key and not overwrite:
            raise CityGeoError(f"{out} holds tiles made from other sources or settings; write to a new folder "
                               "or pass --overwrite")
        if overwrite:  # only tile folders of our own index (a tampered name never points elsewhere)
            for t in old.get("tiles", []):
                name = str(t.get("name", "")) if isinstance(t, dict) else ""
                if fnmatch.fnmatchcase(name, "tile_*_*") and "/" not in name and ".." not in name:
                    shutil.rmtree(out / name, ignore_errors=True)
        index_path.unlink()

    plan_path = spill / PLAN_JSON
    plan = read_json(plan_path) if plan_path.is_file() else None
    if plan is None or plan.get("key") != read_key:
        shutil.rmtree(spill, ignore_errors=True)
        created = not out.exists()
        claim_dir(out, TILES_KIND, paths)
        try:
            spill.mkdir(parents=True)
        except OSError as exc:
            raise CityGeoError(f"{out}: cannot write there ({exc.strerror or exc})") from exc
        try:
            plan = _read_pass(paths, spill, read_key, target, bbox, bbox_wgs84, tile, margin)
        except BaseException:  # an unfinished read pass is redone: drop its spill
            shutil.rmtree(spill, ignore_errors=True)
            if created and {p.name for p in out.iterdir()} <= {MARKER}:  # nothing left behind
                (out / MARKER).unlink(missing_ok=True)
                out.rmdir()
            raise
    crs_obj = CRS.from_wkt(plan["crs_wkt"])
    tg = TileGrid(*plan["grid"]["origin"], plan["grid"]["tile"], plan["grid"]["nx"], plan["grid"]["ny"])
    area = plan.get("area") or (list(bbox) if bbox is not None else list(bbox_from_degrees(bbox_wgs84, crs_obj)))

    jobs_todo = []
    for t in plan["tiles"]:
        if _tile_done(out / t["name"], tile_key):
            continue
        entry = {"name": t["name"], "ix": t["ix"], "iy": t["iy"], "grid": tg.as_dict(), "index": f"../{TILES_JSON}",
                 "params": tile_key}
        jobs_todo.append({"spill": str(spill / f"{t['name']}.pkl"), "out": str(out / t["name"]),
                          "sources": plan["sources"], "crs_wkt": plan["crs_wkt"], "origin": t["origin"],
                          "tile": tg.tile, "grid": {k: v for k, v in grid.as_dict().items() if k != "n_yaw"},
                          "preset": preset, "margin": float(margin), "terrain": terrain, "tile_entry": entry,
                          "pose_area": area if clip else None})
    _run_jobs(jobs_todo, jobs, progress)

    tiles = []
    for t in plan["tiles"]:
        meta = read_json(out / t["name"] / AOI_JSON)
        c = meta["counts"]
        tiles.append({**t, "path": t["name"], "buildings": c["buildings"], "buildings_in_aoi": c["buildings_in_aoi"],
                      "triangles": c["triangles"], "train_poses_valid": c["train_poses_valid"],
                      "test_poses_valid": c["test_poses_valid"]})
    lon_lat = None
    if tiles:
        b = tg.as_dict()["bbox"]
        lon_lat = [float(v) for v in to_wgs84(crs_obj).transform_bounds(*b, densify_pts=21)]
    index = {
        "format": "citygeo-tiles",
        "version": 1,
        "crs": crs_label(crs_obj),
        "crs_wkt": plan["crs_wkt"],
        "bbox": list(bbox) if bbox else None,
        "bbox_wgs84": list(bbox_wgs84) if bbox_wgs84 else None,  # W,S,E,N; the older name of bbox_wsen
        "bbox_wsen": list(bbox_wgs84) if bbox_wgs84 else None,
        "origin": [tg.x0, tg.y0],
        "tile": tg.tile,
        "nx": tg.nx,
        "ny": tg.ny,
        "tiles_bbox": tg.as_dict()["bbox"],
        "tiles_bbox_wgs84": lon_lat,  # W,S,E,N; the older name of tiles_bbox_wsen
        "tiles_bbox_wsen": lon_lat,
        "area": area,
        "clip": bool(clip),
        "margin": float(margin),
        "preset": preset,
        "grid": grid.as_dict(),
        "grid_joins": _divides(grid.step, tile),
        "terrain": terrain,
        "sources": [{k: s[k] for k in ("path", "sha256", "format", "version", "buildings", "counts", "skipped")}
                    for s in plan["sources"]],
        "extent": plan["extent"],
        "tiles": tiles,
        "tiles_margin_only": plan["tiles_margin_only"],
        "tiles_empty": tg.nx * tg.ny - len(tiles) - plan["tiles_margin_only"],
        "counts": {k: int(sum(t[k] for t in tiles)) for k in ("buildings_in_aoi", "train_poses_valid",
                                                                "test_poses_valid")},
        "params": {"read": read_key, "tiles": tile_key},
        "seconds": round(time.perf_counter() - t0, 3),
        "read_seconds": plan["seconds"],
        "peak_rss_mb": peak_memory_mb(),
    }
    write_json(index_path, index)
    shutil.rmtree(spill, ignore_errors=True)
    return index


def _read_pass(paths: list[Path], spill: Path, key: str, crs: CRS | None, bbox: tuple[float, ...] | None,
               bbox_wgs84: tuple[float, ...] | None, tile: float, margin: float) -> dict[str, Any]:
    """Stream the sources into the spill, keep the tiles with buildings inside them, write the plan."""
    t0 = time.perf_counter()
    router = SpillRouter(spill, margin, bbox, bbox_wgs84, tile)
    if crs is not None:
        router.use_crs(crs, "--crs")
    infos = spill_sources(paths, router, crs)
    if router.crs is None:
        raise CRSError(f"{paths[0]}: the sources declare no coordinate reference system; {CRS_HINT}")
    grid = router.grid
    assert grid is not None
    tiles, margin_only = [], 0
    for (ix, iy), (_, inside) in sorted(router.tiles.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        name = TileGrid.name(ix, iy)
        if inside:
            tiles.append({"name": name, "ix": ix, "iy": iy, "origin": list(grid.origin(ix, iy)),
                          "bounds": list(grid.bounds(ix, iy))})
        else:
            margin_only += 1
            (spill / f"{name}.pkl").unlink(missing_ok=True)
    extent = [float(v) for v in router.extent] if math.isfinite(router.extent[0]) else None
    if not tiles:
        b = grid.as_dict()["bbox"]
        where = (f"the data covers [{extent[0]:.0f}, {extent[1]:.0f}, {extent[2]:.0f}, {extent[3]:.0f}]"
                 if extent else "the sources hold no buildings")
        raise CityGeoError(f"no buildings inside the area [{b[0]:.0f}, {b[1]:.0f}, {b[2]:.0f}, {b[3]:.0f}] "
                           f"({crs_label(router.crs)}); {where}{swapped_bbox_note(bbox_wgs84, router.crs, extent)}")
    area = list(bbox) if bbox is not None else list(bbox_from_degrees(bbox_wgs84, router.crs))  # type: ignore[arg-type]
    plan = {"key": key, "crs_wkt": router.crs.to_wkt(), "grid": grid.as_dict(), "sources": infos, "area": area,
            "extent": extent, "tiles": tiles, "tiles_margin_only": margin_only,
            "seconds": round(time.perf_counter() - t0, 3)}
    write_json(spill / PLAN_JSON, plan)
    return plan


def _run_jobs(jobs_todo: list[dict[str, Any]], jobs: int, progress: bool) -> None:
    bar = None
    if progress and jobs_todo:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs_todo), desc="tiles", unit="tile", disable=None)
    try:
        if jobs == 1 or len(jobs_todo) <= 1:
            for job in jobs_todo:
                build_tile(job)
                if bar is not None:
                    bar.update()
        else:
            with ProcessPoolExecutor(max_workers=min(jobs, len(jobs_todo))) as pool:
                for _ in pool.map(build_tile, jobs_todo):
                    if bar is not None:
                        bar.update()
    finally:
        if bar is not None:
            bar.close()


def _tile_done(folder: Path, key: str) -> bool:
    path = folder / AOI_JSON
    if not path.is_file():
        return False
    try:
        return json.loads(path.read_text()).get("tile", {}).get("params") == key
    except (OSError, json.JSONDecodeError):
        return False


def _divides(step: float, tile: float) -> bool:
    r = tile / step
    return abs(r - round(r)) < 1e-9


def read_tiles(path: str | Path) -> dict[str, Any]:
    """Open a finished tiles folder's index (``citygeo tiles``, :func:`make_tiles`).

    Parameters
    ----------
    path : str or Path
        The tiles folder, or its ``tiles.json``.

    Returns
    -------
    dict
        The ``tiles.json`` content, with ``root``: the tiles folder.

    Raises
    ------
    CityGeoError
        No ``tiles.json`` there (an unfinished or foreign folder), or an unreadable one.
    """
    p = Path(path)
    index = p / TILES_JSON if p.is_dir() else p
    if not index.is_file():
        raise CityGeoError(f"{p}: no {TILES_JSON} (build the tiles with `citygeo tiles`, or finish the run)")
    meta = read_json(index)
    if meta.get("format") != "citygeo-tiles":
        raise CityGeoError(f"{index}: not a citygeo tiles index")
    meta["root"] = str(index.parent)
    return meta


def is_tiles_dir(path: str | Path) -> bool:
    return (Path(path) / TILES_JSON).is_file()


__all__ = ["TILES_JSON", "TileGrid", "is_tiles_dir", "make_tiles", "parse_bbox", "read_tiles"]
