"""``citygeo index SOURCE... -o INDEX``: a localization index over an area of a city model.

**Layout** (``INDEX/``)::

    index.json           the index (below), written last: a folder without it (or with ``complete`` false)
                         is an unfinished build
    tiles/               ``citygeo tiles`` output: AOI bundles with margins, poses outside the area clipped
    views/               ``citygeo render`` of every tile's grid at the view size, one mosaicked dataset; dropped
                         when every stage of ``VIEW_STAGES`` has run, unless ``keep_views`` (``--keep-views``)
    skyline/             panoramas.npy (positions, 360) float16: the building/sky boundary's elevation per
                         azimuth at every position (:mod:`learn.skyline`), positions.parquet, skyline.json
    photo/               the photo descriptor (:mod:`learn.descriptor`'s silhouette input, trained with camera
                         randomization and segmenter damage): model.pt, descriptors.npy (float16, the rows of
                         database/views.parquet)
    descriptor/          model.pt (the learned descriptor, :mod:`learn.descriptor`), train_state.pt
    database/            descriptors.npy (n, d) float16 of the valid views, views.parquet (their poses and
                         tiles), faiss.index (an IVF / IVF-PQ index only; an exact one is rebuilt on load)
    calibration/         held-out queries (queries.parquet), their renders (clean/, corrupt/) and located
                         answers (answers.parquet): the confidence's calibration data
    .build/<stage>.json  each finished stage's record (its settings' key, seconds, figures)

**Stages**, each skipped on a rerun when its record's key matches (so a killed build resumes at the stage it
was in, and inside ``tiles`` and ``views`` at their own resume points), each with its progress bar:
``area`` (the bbox, or the sources' extent), ``tiles``, ``views`` (Dask optional: ``--dask local:N`` or
``--scheduler``; the dataset equals the in-process one), ``skyline`` (the panoramas, from the views),
``descriptor``, ``photo`` (the silhouette descriptor; ``--photo-steps 0``: none; ``--photo-descriptor MODEL``: a
trained one) (InfoNCE on the views with the
``--augment`` corruptions, :mod:`learn.descriptor_train`), ``database`` and ``calibration``.

**index.json**: ``format``, ``version``, ``id``, ``complete``, ``crs``/``crs_wkt``, ``extent`` (``bbox`` in the
model CRS, ``bbox_wgs84``), ``tiles`` (name, bounds, path), ``camera`` (the query camera: width, height,
fov_deg), ``views`` (the database views' size), ``grid``, ``counts``, ``stages`` (seconds and figures of each),
``build_seconds``, ``peak_memory_mb``, ``size_bytes``, ``size_by_part``, ``descriptor``, ``database`` (dtype),
``retrieval`` (backend, nlist, nprobe, pq_m, why: :func:`learn.place_index.choose_retrieval`), ``tile_digests``,
``tile_views``, ``update`` (:mod:`locate.index.follow`), ``confidence`` (the calibrated model and threshold,
:mod:`locate.confidence`), ``sources``, ``settings``, ``preset``, ``parts`` (each part's record,
:mod:`citygeo.index_parts`; a stage adds its parts with ``parts=describe_parts(...)`` in its record) and ``digest``
(the seal over the other fields, :func:`citygeo.index_parts.seal`).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from citygeo.areas import check_area, check_degrees_bbox, holds_building, wgs84_area_km2
from citygeo.crs import crs_label, parse_crs, to_wgs84
from citygeo.errors import CityGeoError
from citygeo.index_meta import INDEX_FORMAT, INDEX_JSON, TILES_DIR
from citygeo.index_parts import seal, stamp_parts
from citygeo.io import claim_dir, read_json, sha256, write_json
from citygeo.sources import check_source_files
from locate.index.follow import (
    ChangedViews,
    changed_tiles,
    tile_digests,
    update_database_stage,
    update_photo_stage,
    update_skyline_stage,
)
from locate.index.guard import BuildLock, clean_failed
from locate.index.settings import (
    BUILD_DIR,
    INDEX_KIND,
    Build,
    IndexSettings,
    check_index_output,
    index_preset,
    peak_mb,
    stage_key,
)
from locate.index.stages import (
    VIEW_STAGES,
    VIEWS,
    area_stage,
    calibration_stage,
    database_stage,
    descriptor_stage,
    drop_views,
    given_photo_model,
    photo_stage,
    skyline_stage,
    tiles_stage,
    views_present,
    views_stage,
)

INDEX_VERSION = 2
"""``index.json``'s version: 2 records the parts (:mod:`citygeo.index_parts`)."""


def build_index(sources: list[str | Path], out: str | Path, *, bbox: tuple[float, float, float, float] | None = None,
                bbox_wgs84: tuple[float, float, float, float] | None = None, crs: str | None = None,
                preset: str = "default", settings: IndexSettings | None = None, dask: str | None = None,
                scheduler: str | None = None, progress: bool = False, keep_views: bool = False,
                descriptor: str | Path | None = None, photo_descriptor: str | Path | None = None,
                max_area_km2: float | None = None) -> dict[str, Any]:
    """Build (or resume) the index ``out`` over ``sources`` (see the module doc); returns ``index.json``.

    ``keep_views``: keep ``views/`` (by default dropped once every stage that reads them has run);
    ``descriptor``: a trained descriptor (``model.pt``) to use instead of training one; ``photo_descriptor``:
    likewise a trained photo descriptor (another index's ``photo/model.pt``). Built again into a
    finished index of the same settings and area, on changed sources, it rebuilds only the tiles whose
    content changed (:mod:`locate.index.follow`). The area is checked before anything is written
    (:mod:`citygeo.areas`: WGS84 bounds, at most ``max_area_km2``, default 25 km², at least one building); one
    build at a time holds the folder (:class:`locate.index.guard.BuildLock`); a build that created the folder
    and fails removes it, one interrupted keeps it to resume."""
    t0 = time.perf_counter()
    paths = check_source_files(sources)
    if bbox is not None and bbox_wgs84 is not None:
        raise CityGeoError("give the area either as --bbox or as --bbox-wgs84, not both")
    s = settings or index_preset(preset)
    out = check_index_output(Path(out), paths)  # the output rule (citygeo.io): creates nothing
    target = parse_crs(crs) if crs else None
    check_index_area(paths, bbox, bbox_wgs84, target, max_area_km2)  # before any write: nothing to leave behind
    if descriptor is not None and not Path(descriptor).is_file():
        raise CityGeoError(f"--descriptor {descriptor}: no such file")
    if photo_descriptor is not None and not Path(photo_descriptor).is_file():
        raise CityGeoError(f"--photo-descriptor {photo_descriptor}: no such file")
    if photo_descriptor is not None and s.photo_training_steps == 0:
        raise CityGeoError(f"--photo-descriptor {photo_descriptor} with --photo-steps 0: give one or the other "
                           "(0 builds no photo descriptor)")
    if photo_descriptor is not None:
        given_photo_model(photo_descriptor, s)  # a photo descriptor of the index's views, before any write
    before = sorted(os.listdir(out)) if out.is_dir() else None  # None: this build creates the folder
    claim_dir(out, INDEX_KIND)  # the first write: a refused build leaves nothing
    with BuildLock(out / BUILD_DIR, out):
        try:
            return _build(paths, out, bbox, bbox_wgs84, crs, target, preset, s, dask, scheduler, progress,
                          max_area_km2, t0, keep_views, descriptor, photo_descriptor)
        except BaseException as exc:
            clean_failed(out, before, exc)
            raise


def check_index_area(paths: list[Path], bbox: tuple[float, float, float, float] | None,
                     bbox_wgs84: tuple[float, float, float, float] | None, crs: Any,
                     max_area_km2: float | None) -> None:
    """Refuse an area that is no area, is larger than ``max_area_km2`` or holds no building (before any work)."""
    if bbox_wgs84 is not None:
        check_degrees_bbox(bbox_wgs84)
        check_area(wgs84_area_km2(bbox_wgs84), max_area_km2, f"--bbox-wgs84 {','.join(f'{v:g}' for v in bbox_wgs84)}")
    elif bbox is not None:
        check_area((bbox[2] - bbox[0]) * (bbox[3] - bbox[1]) / 1e6, max_area_km2,
                   f"--bbox {','.join(f'{v:g}' for v in bbox)}")
    else:
        return  # the sources' whole extent: checked by the area stage once it is known
    if not holds_building(paths, bbox, bbox_wgs84, crs):
        flag, box = ("--bbox-wgs84", bbox_wgs84) if bbox_wgs84 is not None else ("--bbox", bbox)
        note = ""
        if bbox_wgs84 is not None:
            w, so, e, n = bbox_wgs84
            if -180 <= so < n <= 180 and -90 <= w < e <= 90 and holds_building(paths, None, (so, w, n, e), crs):
                note = f"; with latitude and longitude the other way round ({flag} {so:g},{w:g},{n:g},{e:g}) it does"
        raise CityGeoError(f"{flag} {','.join(f'{v:g}' for v in box)}: holds no building of "  # type: ignore[union-attr]
                           f"{', '.join(str(p) for p in paths)}; nothing to index{note}")


def _build(paths: list[Path], out: Path, bbox: Any, bbox_wgs84: Any, crs: str | None, target: Any, preset: str,
           s: IndexSettings, dask: str | None, scheduler: str | None, progress: bool, max_area_km2: float | None,
           t0: float, keep_views: bool, descriptor: str | Path | None,
           photo_descriptor: str | Path | None = None) -> dict[str, Any]:
    srcs = [{"path": str(p.resolve()), "sha256": sha256(p)} for p in paths]
    build = Build(out, progress)
    old = read_json(out / INDEX_JSON, missing_ok=True)
    key0 = stage_key({"sources": srcs, "bbox": bbox, "bbox_wgs84": bbox_wgs84, "crs": crs_label(target)})
    given = {"descriptor": sha256(Path(descriptor)) if descriptor is not None else None}
    if photo_descriptor is not None:  # only then: the keys of an index built without one stay as they were
        given["photo_descriptor"] = sha256(Path(photo_descriptor))
    # everything but the sources' content: an index built again with the same shape follows its model
    shape = stage_key({"bbox": bbox, "bbox_wgs84": bbox_wgs84, "crs": crs_label(target), "settings": s.as_dict(),
                       **given})
    keys = {"area": key0}
    keys["tiles"] = stage_key([key0, s.tile, s.margin, s.step, s.yaw_step, list(s.pitch), s.camera_height])
    keys["views"] = stage_key([keys["tiles"], s.view_size, s.fov_deg])
    keys["skyline"] = stage_key([keys["views"], "skyline", 1])
    keys["descriptor"] = stage_key([keys["views"], s.steps, s.batch, s.pool, s.dim, s.seed]) if descriptor is None \
        else stage_key(["given", given["descriptor"], s.view_size])
    # a given descriptor's key holds no views: the database's then does (it describes the views)
    keys["database"] = stage_key([keys["descriptor"]]) if descriptor is None \
        else stage_key([keys["descriptor"], keys["views"]])
    keys["photo"] = stage_key([keys["views"], "photo", 1, s.photo_training_steps, s.batch, s.dim, s.seed]) \
        if photo_descriptor is None else stage_key([keys["views"], "photo", "given", given["photo_descriptor"]])
    keys["calibration"] = stage_key([keys["database"], keys["skyline"], keys["photo"], list(s.size),
                                     s.calibration_queries, list(s.calibration_corrupt), s.seed])
    request = stage_key([key0, shape])
    p_old = (old or {}).get("params", {})
    same = p_old.get("request") == request if "request" in p_old else p_old.get("calibration") == keys["calibration"]
    if old is not None and old.get("complete") and same and old.get("version") == INDEX_VERSION \
            and (not keep_views or views_present(out)):
        return old
    previous = _previous(out, old, shape)  # a finished index of the same shape: follow its changed model
    keys["request"], keys["shape"] = request, shape
    write_json(out / INDEX_JSON, {"format": INDEX_FORMAT, "version": INDEX_VERSION, "complete": False,
                                  "params": keys, **({"previous": previous} if previous else {})})
    stages: dict[str, Any] = {}
    stages["area"] = area_stage(build, keys["area"], paths, bbox, bbox_wgs84, target)
    area = stages["area"]
    ab = area["bbox"]
    check_area((ab[2] - ab[0]) * (ab[3] - ab[1]) / 1e6, max_area_km2, f"{', '.join(map(str, paths))}: the area")
    stages["tiles"] = tiles_stage(build, keys["tiles"], paths, out / TILES_DIR, area, s, crs)
    digests = tile_digests(out / TILES_DIR)
    changed = None
    # Following a changed model renders only the changed tiles and replaces their rows of the database, the
    # skyline and the photo descriptor. Not with --keep-views: an update renders no views/ of the whole new
    # model (only the changed tiles', dropped after), so an index that keeps its views is built afresh.
    if previous is not None and previous.get("bbox") == area["bbox"] and not keep_views:
        changed = changed_tiles(previous.get("tile_digests"), digests)
    if changed is not None:  # the model changed in some tiles: only theirs are rebuilt
        p_prev = previous["params"]
        keys["descriptor"] = p_prev["descriptor"]
        keys["database"] = stage_key([keys["descriptor"], keys["tiles"], "followed"])
        keys["skyline"] = stage_key([p_prev["skyline"], keys["tiles"], "followed"])
        keys["photo"] = stage_key([p_prev["photo"], keys["tiles"], "followed"])
        keys["calibration"] = stage_key([keys["database"], keys["skyline"], keys["photo"], list(s.size),
                                         s.calibration_queries, list(s.calibration_corrupt), s.seed])
        keys["followed"] = keys["calibration"]
        stages["descriptor"] = build.done("descriptor", keys["descriptor"]) or {}
        was = previous.get("database") or {}
        renders = ChangedViews(build, out, s, changed, keys["tiles"], dask, scheduler)
        stages["database"] = update_database_stage(build, keys["database"], out, renders, was)
        stages["skyline"] = update_skyline_stage(build, keys["skyline"], out, renders,
                                                 stages["database"]["tile_views"])
        stages["photo"] = update_photo_stage(build, keys["photo"], out, renders, was)
        renders.close()
        stages["update"] = stages["database"]["update"]
        stages["views"] = {"seconds": 0.0, "views": int(sum(stages["database"]["tile_views"].values())),
                           "valid_views": stages["database"]["descriptors"], "followed": True}
        drop_views(out)  # stale: the views of the model before
    else:
        needed = any(build.done(st, keys[st]) is None for st in VIEW_STAGES if st in keys) or keep_views
        stages["views"] = views_stage(build, keys["views"], out, s, dask, scheduler, needed=needed)
        stages["skyline"] = skyline_stage(build, keys["skyline"], out)
        stages["descriptor"] = descriptor_stage(build, keys["descriptor"], out, s, descriptor)
        stages["database"] = database_stage(build, keys["database"], out)
        stages["photo"] = photo_stage(build, keys["photo"], out, s, photo_descriptor)
    meta = _index_meta(out, keys, stages, s, preset, srcs, t0)
    meta["stage"] = "calibration"
    write_json(out / INDEX_JSON, seal(meta))  # not complete: only the calibration reads the index as it stands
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
    meta = seal(meta)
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
    left_out = ("key", "confidence", "crs_wkt", "parts", "tile_views")
    stage_rec = {k: {kk: vv for kk, vv in v.items() if kk not in left_out} for k, v in stages.items() if k != "update"}
    return {
        "format": INDEX_FORMAT, "version": INDEX_VERSION, "id": keys["database"], "complete": False,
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
        "retrieval": {**(db.get("retrieval") or {k: db.get(k) for k in ("backend", "nlist", "nprobe")}),  # old record
                      "bytes": db["bytes"]},
        "database": {"dtype": db.get("dtype", "float32"), "descriptors": db["descriptors"]},
        "tile_views": db.get("tile_views"),
        "size_bytes": _folder_bytes(out),
        "size_by_part": part_bytes(out),
        "sources": srcs, "settings": s.as_dict(), "preset": preset, "params": keys,
        "parts": stamp_parts([p for v in stages.values() for p in v.get("parts", [])], keys["database"]),
    }


def _previous(out: Path, old: dict[str, Any] | None, shape: str) -> dict[str, Any] | None:
    """What a rebuild on changed sources needs of the finished index before it (its keys, tile digests, area,
    database record: kept views and database rows per tile), when it had the same shape; the record survives a
    killed update (``previous``)."""
    import pandas as pd

    from locate.index.citywide import DATABASE, VIEWS_PARQUET

    if old is None:
        return None
    if not old.get("complete"):
        return old.get("previous")
    params = old.get("params", {})
    if params.get("shape") != shape or not old.get("tile_digests") or old.get("version") != INDEX_VERSION \
            or not all(k in params for k in ("descriptor", "skyline", "photo")):
        return None  # another shape, or an index of an earlier version: built afresh
    if not (out / DATABASE / VIEWS_PARQUET).is_file():
        return None  # a damaged index: built afresh
    tiles = pd.read_parquet(out / DATABASE / VIEWS_PARQUET, columns=["tile"])["tile"].astype(str)
    rows = tiles.value_counts()
    return {"params": old["params"], "tile_digests": old["tile_digests"], "bbox": old["extent"]["bbox"],
            "database": {"tile_views": old.get("tile_views"),
                         "tile_rows": {n: int(rows.get(n, 0)) for n in old["tile_digests"]}}}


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
