"""``citygeo index SOURCE... -o INDEX``: a localization index over an area of a city model.

**Layout** (``INDEX/``)::

    index.json           the index (below), written last: a folder without it (or with ``complete`` false)
                         is an unfinished build
    tiles/               ``citygeo tiles`` output: AOI bundles with margins, poses outside the area clipped
    views/               ``citygeo render`` of every tile's grid at the view size, one mosaicked dataset
    skyline/             panoramas.npy (positions, 360) float16: the building/sky boundary's elevation per
                         azimuth at every position (:mod:`learn.skyline`), positions.parquet, skyline.json
    photo/               the photo descriptor (:mod:`learn.descriptor`'s silhouette input, trained with camera
                         randomization and segmenter damage): model.pt, descriptors.npy (float16, the rows of
                         database/views.parquet)
    descriptor/          model.pt (the learned descriptor, :mod:`learn.descriptor`), train_state.pt
    database/            descriptors.npy (n, d) float32 of the valid views, views.parquet (their poses and
                         tiles), faiss.index (an IVF index only; an exact one is rebuilt on load)
    calibration/         held-out queries (queries.parquet), their renders (clean/, corrupt/) and located
                         answers (answers.parquet): the confidence's calibration data
    .build/<stage>.json  each finished stage's record (its settings' key, seconds, figures)

**Stages**, each skipped on a rerun when its record's key matches (so a killed build resumes at the stage it
was in, and inside ``tiles`` and ``views`` at their own resume points), each with its progress bar:
``area`` (the bbox, or the sources' extent), ``tiles``, ``views`` (Dask optional: ``--dask local:N`` or
``--scheduler``; the dataset equals the in-process one), ``skyline`` (the panoramas, from the views),
``descriptor``, ``photo`` (the silhouette descriptor; ``--photo-steps 0``: none) (InfoNCE on the views with the
``--augment`` corruptions, :mod:`learn.descriptor_train`), ``database`` and ``calibration``.

**index.json**: ``format``, ``version``, ``id``, ``complete``, ``crs``/``crs_wkt``, ``extent`` (``bbox`` in the
model CRS, ``bbox_wgs84``), ``tiles`` (name, bounds, path), ``camera`` (the query camera: width, height,
fov_deg), ``views`` (the database views' size), ``grid``, ``counts``, ``stages`` (seconds and figures of each),
``build_seconds``, ``peak_memory_mb``, ``descriptor``, ``retrieval`` (backend), ``confidence`` (the calibrated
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
from locate.index.settings import INDEX_KIND, Build, IndexSettings, check_out, index_preset, peak_mb, stage_key
from locate.index.stages import (
    area_stage,
    calibration_stage,
    database_stage,
    descriptor_stage,
    photo_stage,
    skyline_stage,
    tiles_stage,
    views_stage,
)


def build_index(sources: list[str | Path], out: str | Path, *, bbox: tuple[float, float, float, float] | None = None,
                bbox_wgs84: tuple[float, float, float, float] | None = None, crs: str | None = None,
                preset: str = "default", settings: IndexSettings | None = None, dask: str | None = None,
                scheduler: str | None = None, progress: bool = False) -> dict[str, Any]:
    """Build (or resume) the index ``out`` over ``sources`` (see the module doc); returns ``index.json``."""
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
    build = Build(out, progress)
    old = read_json(out / INDEX_JSON, missing_ok=True)
    key0 = stage_key({"sources": srcs, "bbox": bbox, "bbox_wgs84": bbox_wgs84, "crs": crs_label(target)})
    keys = {"area": key0}
    keys["tiles"] = stage_key([key0, s.tile, s.margin, s.step, s.yaw_step, list(s.pitch), s.camera_height])
    keys["views"] = stage_key([keys["tiles"], s.view_size, s.fov_deg])
    keys["skyline"] = stage_key([keys["views"], "skyline", 1])
    keys["descriptor"] = stage_key([keys["views"], s.steps, s.batch, s.pool, s.dim, s.seed])
    keys["database"] = stage_key([keys["descriptor"]])
    keys["photo"] = stage_key([keys["views"], "photo", 1, s.photo_training_steps, s.batch, s.dim, s.seed])
    keys["calibration"] = stage_key([keys["database"], keys["skyline"], keys["photo"], list(s.size),
                                     s.calibration_queries, list(s.calibration_corrupt), s.seed])
    if old is not None and old.get("complete") and old.get("params", {}).get("calibration") == keys["calibration"]:
        return old
    write_json(out / INDEX_JSON, {"format": INDEX_FORMAT, "version": 1, "complete": False, "params": keys})
    stages: dict[str, Any] = {}
    stages["area"] = area_stage(build, keys["area"], paths, bbox, bbox_wgs84, target)
    area = stages["area"]
    stages["tiles"] = tiles_stage(build, keys["tiles"], paths, out / TILES_DIR, area, s, crs)
    stages["views"] = views_stage(build, keys["views"], out, s, dask, scheduler)
    stages["skyline"] = skyline_stage(build, keys["skyline"], out)
    stages["descriptor"] = descriptor_stage(build, keys["descriptor"], out, s)
    stages["database"] = database_stage(build, keys["database"], out)
    stages["photo"] = photo_stage(build, keys["photo"], out, s)
    meta = _index_meta(out, keys, stages, s, preset, srcs, t0)
    meta["stage"] = "calibration"
    write_json(out / INDEX_JSON, meta)  # not complete: only the calibration reads the index as it stands
    stages["calibration"] = calibration_stage(build, keys["calibration"], out, s)
    meta = _index_meta(out, keys, stages, s, preset, srcs, t0)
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
    stage_rec = {k: {kk: vv for kk, vv in v.items() if kk not in ("key", "confidence", "crs_wkt")}
                 for k, v in stages.items()}
    return {
        "format": INDEX_FORMAT, "version": 1, "id": keys["database"], "complete": False,
        "crs": crs_label(crs), "crs_wkt": area["crs_wkt"],
        "extent": {"bbox": bb, "bbox_wgs84": wgs, "source": area["source"]},
        "tiles": [{"name": t["name"], "bounds": t["bounds"], "path": f"{TILES_DIR}/{t['path']}",
                   "buildings": t["buildings"], "buildings_in_tile": t["buildings_in_aoi"]} for t in tiles["tiles"]],
        "tile": s.tile, "margin": s.margin, "terrain": "flat",
        "camera": {"width": s.size[0], "height": s.size[1], "fov_deg": s.fov_deg},
        "views": {"width": s.view_size[0], "height": s.view_size[1], "fov_deg": s.fov_deg, "dataset": "views"},
        "grid": {"step": s.step, "yaw_step": s.yaw_step, "pitch": list(s.pitch), "camera_height": s.camera_height},
        "counts": {"tiles": len(tiles["tiles"]), "buildings": _buildings(out, tiles),
                   "views": views["views"], "valid_views": views["valid_views"], "descriptors": db["descriptors"],
                   "positions": db["positions"]},
        "stages": stage_rec,
        "build_seconds": round(sum(float(v.get("seconds", 0)) for v in stages.values()), 3),
        "session_seconds": round(time.perf_counter() - t0, 3),
        "peak_memory_mb": max([peak_mb()] + [float(v.get("peak_memory_mb") or 0) for v in stages.values()]),
        "descriptor": stages["descriptor"].get("descriptor"),
        "retrieval": {"backend": db["backend"], "nlist": db.get("nlist"), "nprobe": db.get("nprobe", 16),
                      "bytes": db["bytes"]},
        "size_bytes": _folder_bytes(out),
        "sources": srcs, "settings": s.as_dict(), "preset": preset, "params": keys,
    }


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
