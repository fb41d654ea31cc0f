"""``citygeo index SOURCE... -o INDEX``: a localization index over an area of a city model.

**Layout** (``INDEX/``)::

    index.json           the index (below), written last: a folder without it (or with ``complete`` false)
                         is an unfinished build
    tiles/               ``citygeo tiles`` output: AOI bundles with margins, poses outside the area clipped
    views/               ``citygeo render`` of every tile's grid at the view size, one mosaicked dataset; dropped
                         when every stage of ``VIEW_STAGES`` has run, unless ``keep_views`` (``--keep-views``)
    descriptor/          model.pt (the learned descriptor, :mod:`learn.descriptor`), train_state.pt
    database/            descriptors.npy (n, d) float16 of the valid views, views.parquet (their poses and
                         tiles), faiss.index (an IVF / IVF-PQ index only; an exact one is rebuilt on load)
    calibration/         held-out queries (queries.parquet), their renders (clean/, corrupt/) and located
                         answers (answers.parquet): the confidence's calibration data
    .build/<stage>.json  each finished stage's record (its settings' key, seconds, figures)

**Stages**, each skipped on a rerun when its record's key matches (so a killed build resumes at the stage it
was in, and inside ``tiles`` and ``views`` at their own resume points), each with its progress bar:
``area`` (the bbox, or the sources' extent), ``tiles``, ``views`` (Dask optional: ``--dask local:N`` or
``--scheduler``; the dataset equals the in-process one), ``descriptor`` (InfoNCE on the views with the
``--augment`` corruptions, :mod:`learn.descriptor_train`), ``database`` and ``calibration``.

**index.json**: ``format``, ``version``, ``id``, ``complete``, ``crs``/``crs_wkt``, ``extent`` (``bbox`` in the
model CRS, ``bbox_wgs84``), ``tiles`` (name, bounds, path), ``camera`` (the query camera: width, height,
fov_deg), ``views`` (the database views' size), ``grid``, ``counts``, ``stages`` (seconds and figures of each),
``build_seconds``, ``peak_memory_mb``, ``size_bytes``, ``size_by_part``, ``descriptor``, ``database`` (dtype),
``retrieval`` (backend, nlist, nprobe, pq_m, why: :func:`learn.place_index.choose_retrieval`), ``tile_digests``,
``tile_views``, ``update`` (:mod:`locate.index.follow`), ``confidence`` (the calibrated
model and threshold, :mod:`locate.confidence`), ``sources``, ``settings``, ``preset``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from citygeo.crs import crs_label, parse_crs, to_wgs84
from citygeo.errors import CityGeoError
from citygeo.index_meta import INDEX_FORMAT, INDEX_JSON, TILES_DIR
from citygeo.io import claim_dir, read_json, sha256, write_json
from locate.index.follow import changed_tiles, tile_digests, update_database_stage
from locate.index.settings import INDEX_KIND, Build, IndexSettings, check_out, index_preset, peak_mb, stage_key
from locate.index.stages import (
    VIEW_STAGES,
    VIEWS,
    area_stage,
    calibration_stage,
    database_stage,
    descriptor_stage,
    drop_views,
    tiles_stage,
    views_present,
    views_stage,
)


def build_index(sources: list[str | Path], out: str | Path, *, bbox: tuple[float, float, float, float] | None = None,
                bbox_wgs84: tuple[float, float, float, float] | None = None, crs: str | None = None,
                preset: str = "default", settings: IndexSettings | None = None, dask: str | None = None,
                scheduler: str | None = None, progress: bool = False, keep_views: bool = False,
                descriptor: str | Path | None = None) -> dict[str, Any]:
    """Build (or resume) the index ``out`` over ``sources`` (see the module doc); returns ``index.json``.
    ``keep_views``: keep ``views/`` (by default dropped once every stage that reads them has run);
    ``descriptor``: a trained descriptor (``model.pt``) to use instead of training one. Built again into a
    finished index of the same settings and area, on changed sources, it rebuilds only the tiles whose
    content changed (:mod:`locate.index.follow`)."""
    t0 = time.perf_counter()
    paths = [Path(p) for p in sources]
    if not paths:
        raise CityGeoError("no source files given")
    for p in paths:
        if not p.is_file():
            raise CityGeoError(f"{p}: no such file")
    if bbox is not None and bbox_wgs84 is not None:
        raise CityGeoError("give the area either as --bbox or as --bbox-wgs84, not both")
    s = settings or index_preset(preset)
    out = check_out(Path(out), paths)  # the output rule (citygeo.io): creates nothing
    target = parse_crs(crs) if crs else None
    claim_dir(out, INDEX_KIND)  # the first write: a refused build leaves nothing
    srcs = [{"path": str(p.resolve()), "sha256": sha256(p)} for p in paths]
    if descriptor is not None and not Path(descriptor).is_file():
        raise CityGeoError(f"--descriptor {descriptor}: no such file")
    build = Build(out, progress)
    old = read_json(out / INDEX_JSON, missing_ok=True)
    key0 = stage_key({"sources": srcs, "bbox": bbox, "bbox_wgs84": bbox_wgs84, "crs": crs_label(target)})
    given = {"descriptor": sha256(Path(descriptor)) if descriptor is not None else None}
    # everything but the sources' content: an index built again with the same shape follows its model
    shape = stage_key({"bbox": bbox, "bbox_wgs84": bbox_wgs84, "crs": crs_label(target), "settings": s.as_dict(),
                       **given})
    keys = {"area": key0}
    keys["tiles"] = stage_key([key0, s.tile, s.margin, s.step, s.yaw_step, list(s.pitch), s.camera_height])
    keys["views"] = stage_key([keys["tiles"], s.view_size, s.fov_deg])
    keys["descriptor"] = stage_key([keys["views"], s.steps, s.batch, s.pool, s.dim, s.seed]) if descriptor is None \
        else stage_key(["given", given["descriptor"], s.view_size])
    keys["database"] = stage_key([keys["descriptor"]])
    keys["calibration"] = stage_key([keys["database"], list(s.size), s.calibration_queries,
                                list(s.calibration_corrupt), s.seed])
    request = stage_key([key0, shape])
    p_old = (old or {}).get("params", {})
    same = p_old.get("request") == request if "request" in p_old else p_old.get("calibration") == keys["calibration"]
    if old is not None and old.get("complete") and same and (not keep_views or views_present(out)):
        return old
    previous = _previous(old, shape)  # a finished index of the same shape: follow its changed model
    keys["request"], keys["shape"] = request, shape
    write_json(out / INDEX_JSON, {"format": INDEX_FORMAT, "version": 1, "complete": False, "params": keys,
                                  **({"previous": previous} if previous else {})})
    stages: dict[str, Any] = {}
    stages["area"] = area_stage(build, keys["area"], paths, bbox, bbox_wgs84, target)
    area = stages["area"]
    stages["tiles"] = tiles_stage(build, keys["tiles"], paths, out / TILES_DIR, area, s, crs)
    digests = tile_digests(out / TILES_DIR)
    changed = None
    if previous is not None and previous.get("bbox") == area["bbox"] and not keep_views:
        changed = changed_tiles(previous.get("tile_digests"), digests)
    if changed is not None:  # the model changed in some tiles: only theirs are rebuilt
        keys["descriptor"] = previous["params"]["descriptor"]
        keys["database"] = stage_key([keys["descriptor"], keys["tiles"], "followed"])
        keys["calibration"] = stage_key([keys["database"], list(s.size), s.calibration_queries,
                                         list(s.calibration_corrupt), s.seed])
        keys["followed"] = keys["calibration"]
        stages["descriptor"] = build.done("descriptor", keys["descriptor"]) or {}
        stages["database"] = update_database_stage(build, keys["database"], out, s, changed,
                                                   previous.get("database") or {}, dask, scheduler)
        stages["update"] = stages["database"]["update"]
        stages["views"] = {"seconds": 0.0, "views": int(sum(stages["database"]["tile_views"].values())),
                           "valid_views": stages["database"]["descriptors"], "followed": True}
        drop_views(out)  # stale: the views of the model before
    else:
        needed = any(build.done(st, keys[st]) is None for st in VIEW_STAGES if st in keys) or keep_views
        stages["views"] = views_stage(build, keys["views"], out, s, dask, scheduler, needed=needed)
        stages["descriptor"] = descriptor_stage(build, keys["descriptor"], out, s, descriptor)
        stages["database"] = database_stage(build, keys["database"], out)
    meta = _index_meta(out, keys, stages, s, preset, srcs, t0)
    meta["stage"] = "calibration"
    write_json(out / INDEX_JSON, meta)  # not complete: only the calibration reads the index as it stands
    stages["calibration"] = calibration_stage(build, keys["calibration"], out, s)
    freed = 0 if keep_views else drop_views(out)  # every stage of VIEW_STAGES has run
    if freed:
        build.say("calibration", f"dropped the rendered views ({freed / 1e6:.0f} MB; --keep-views keeps them)")
    meta = _index_meta(out, keys, stages, s, preset, srcs, t0)
    meta["tile_digests"] = digests
    meta["update"] = stages.get("update")
    meta["confidence"] = stages["calibration"]["confidence"]
    meta["stage"] = "done"
    meta["complete"] = True
    write_json(out / INDEX_JSON, meta)
    return meta


def _index_meta(out: Path, keys: dict[str, str], stages: dict[str, Any], s: IndexSettings, preset: str,
                srcs: list[dict[str, Any]], t0: float) -> dict[str, Any]:
    from pyproj import CRS

    tiles = read_json(out / TILES_DIR / "tiles.json")
    area = stages["area"]
    crs = CRS.from_wkt(area["crs_wkt"])
    bb = area["bbox"]
    wgs = [float(v) for v in to_wgs84(crs).transform_bounds(*bb, densify_pts=21)]
    views = stages["views"]
    db = stages["database"]
    stage_rec = {k: {kk: vv for kk, vv in v.items() if kk not in ("key", "confidence", "crs_wkt", "tile_views")}
                 for k, v in stages.items() if k != "update"}
    return {
        "format": INDEX_FORMAT, "version": 1, "id": keys["database"], "complete": False,
        "crs": crs_label(crs), "crs_wkt": area["crs_wkt"],
        "extent": {"bbox": bb, "bbox_wgs84": wgs, "source": area["source"]},
        "tiles": [{"name": t["name"], "bounds": t["bounds"], "path": f"{TILES_DIR}/{t['path']}",
                   "buildings": t["buildings"], "buildings_in_tile": t["buildings_in_aoi"]} for t in tiles["tiles"]],
        "tile": s.tile, "margin": s.margin, "terrain": "flat",
        "camera": {"width": s.size[0], "height": s.size[1], "fov_deg": s.fov_deg},
        "views": {"width": s.view_size[0], "height": s.view_size[1], "fov_deg": s.fov_deg,
                  "dataset": VIEWS if views_present(out) else None, "kept": views_present(out)},
        "grid": {"step": s.step, "yaw_step": s.yaw_step, "pitch": list(s.pitch), "camera_height": s.camera_height},
        "counts": {"tiles": len(tiles["tiles"]), "buildings": _buildings(out, tiles),
                   "views": views["views"], "valid_views": views["valid_views"], "descriptors": db["descriptors"],
                   "positions": db["positions"]},
        "stages": stage_rec,
        "build_seconds": round(sum(float(v.get("seconds", 0)) for v in stages.values()), 3),
        "session_seconds": round(time.perf_counter() - t0, 3),
        "peak_memory_mb": max([peak_mb()] + [float(v.get("peak_memory_mb") or 0) for v in stages.values()]),
        "descriptor": stages["descriptor"].get("descriptor"),
        "retrieval": {**db["retrieval"], "bytes": db["bytes"]},
        "database": {"dtype": db.get("dtype", "float32"), "descriptors": db["descriptors"]},
        "tile_views": db.get("tile_views"),
        "size_bytes": _folder_bytes(out),
        "size_by_part": part_bytes(out),
        "sources": srcs, "settings": s.as_dict(), "preset": preset, "params": keys,
    }


def _previous(old: dict[str, Any] | None, shape: str) -> dict[str, Any] | None:
    """What a rebuild on changed sources needs of the finished index before it (its keys, tile digests, area,
    database record), when it had the same shape; the record survives a killed update (``previous``)."""
    if old is None:
        return None
    if not old.get("complete"):
        return old.get("previous")
    if old.get("params", {}).get("shape") != shape or not old.get("tile_digests"):
        return None
    return {"params": old["params"], "tile_digests": old["tile_digests"], "bbox": old["extent"]["bbox"],
            "database": {"tile_views": old.get("tile_views")}}


def _buildings(out: Path, tiles: dict[str, Any]) -> int:
    """Distinct buildings inside the tiles (a building across a border counts once)."""
    import pandas as pd

    ids: set[str] = set()
    for t in tiles["tiles"]:
        b = pd.read_parquet(out / TILES_DIR / t["path"] / "buildings.parquet", columns=["source", "source_id",
                                                                                        "in_aoi"])
        ids |= set((b["source"].astype(str) + "#" + b["source_id"].astype(str))[b["in_aoi"].astype(bool)])
    return len(ids)


def _folder_bytes(path: Path) -> int:
    return int(sum(p.stat().st_size for p in path.rglob("*") if p.is_file()))


def part_bytes(out: Path) -> dict[str, int]:
    """Bytes on disk of each top-level part of the index (``tiles``, ``database``, ...; files at the top:
    ``files``)."""
    sizes: dict[str, int] = {}
    for p in sorted(Path(out).iterdir()):
        name = p.name if p.is_dir() else "files"
        sizes[name] = sizes.get(name, 0) + (_folder_bytes(p) if p.is_dir() else p.stat().st_size)
    return sizes
