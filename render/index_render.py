"""``citygeo render INDEX --poses POSES.parquet -o DATASET``: a pose table's views over a localization index.

Each pose is rendered in the scene of the tile that holds it (:class:`citygeo.index_meta.IndexTiles`; the
index's tiles keep the buildings within their margin, so every view from inside a tile is complete up to
that distance). Poses outside every tile are kept in the table, invalid with reason ``outside_index``;
poses on or inside a footprint are invalid (``inside_building``) as in the AOI form.

**Parts and resume.** The rows of each tile are written to ``OUT/.parts/<tile>/poses.parquet`` and rendered
by :func:`render.run.render_aoi` into ``OUT/.parts/<tile>/views`` (its chunk-level resume: a killed run continues
where it stopped). When every tile is done, the parts are joined into ``OUT`` in the order of the input
table: ``view`` numbers follow the table's row order, every input column is kept (``gps_*`` included), a
``tile`` column names the tile. ``render.json``'s ``aoi`` is the index's frame
(:func:`citygeo.index_meta.index_frame`, with the index's id). The dataset is built aside and moved into
place whole, which also removes ``.parts``. The parts are read into memory to be joined: a query set, not
a city's worth of views.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.checks import renamed_argument
from citygeo.errors import CityGeoError
from citygeo.geoparquet import with_heading, write_geoparquet
from citygeo.index_meta import IndexTiles, index_crs, index_frame, read_index
from citygeo.index_queries import index_bundle
from citygeo.io import atomic_path, check_output_dir, claim_dir, output_dir, read_json, sha256, write_json
from citygeo.queries import footprint_union, inside_footprints, read_pose_table
from render.camera import index_camera
from render.run import render_aoi
from render.store import (
    CHANNELS,
    DATASET_KIND,
    PARTS,
    POSES,
    RENDER_JSON,
    ChunkWriter,
    create_arrays,
    open_dataset,
)
from render.store_attrs import describe_store

logger = logging.getLogger("citygeo")



def render_index_poses(index_dir: str | Path, poses: str | Path, out_dir: str | Path, *,
                       image_size_px: tuple[int, int] | None = None, fov_deg: float | None = None,
                       variant: str | None = None,
                       depth_far: float = 500.0, batch: int | None = None, resume: bool = True,
                       progress: bool = True, horizon_edge: bool = True, calibrating: bool = False,
                       skip_invalid: bool = False, size: tuple[int, int] | None = None) -> dict[str, Any]:
    """Render the poses of ``poses`` over the index ``index_dir`` into ``out_dir`` (see the module doc);
    returns ``render.json``. ``out_dir`` follows the output rule (:mod:`citygeo.io`); rows out of range are an
    error (``skip_invalid``: dropped and counted, :func:`citygeo.queries.read_pose_table`). ``image_size_px``
    (``size``: its older name, deprecated) and ``fov_deg`` default to the index's query camera (``calibrating``:
    the index's own build writes inside it)."""
    t0 = time.perf_counter()
    meta = read_index(index_dir, calibrating=calibrating)
    inputs = {"the pose table": poses} if calibrating else {"the index": index_dir, "the pose table": poses}
    out = check_output_dir(out_dir, DATASET_KIND, inputs, replace=False)  # the output rule: creates nothing
    cam = index_camera(meta)
    size = renamed_argument(image_size_px, size, "image_size_px", "size", "render_index_poses")
    size = size or (cam.width, cam.height)
    fov = float(fov_deg if fov_deg is not None else cam.fov_deg)
    key = {"index": meta["id"], "poses_sha256": sha256(poses) if Path(poses).is_file() else None,
           "size": list(size), "fov_deg": fov, "depth_far": float(depth_far), "horizon_edge": bool(horizon_edge)}
    done = read_json(out / RENDER_JSON, missing_ok=True)
    if done is not None:
        if resume and (done.get("fingerprint") or {}).get("key") == key:
            return done
        if resume:
            raise CityGeoError(f"{out}: holds a finished dataset rendered from other inputs or settings; use "
                               "--no-resume to replace it, or choose another output folder")
    plan = read_json(out / PARTS / "plan.json", missing_ok=True)
    if (out / PARTS).is_dir() and (not resume or (plan or {}).get("key") != key):
        shutil.rmtree(out / PARTS)  # our own unfinished parts, of other inputs or settings
    table = read_pose_table(poses, index_bundle(meta), mark_inside=False, skip_invalid=skip_invalid)
    tiles = IndexTiles(meta)
    tile = tiles.tile_of(table["x"].to_numpy(), table["y"].to_numpy())
    names = np.asarray(tiles.names + [""], object)
    table["tile"] = names[tile]
    table["valid"] = tile >= 0
    table["reason"] = np.where(tile >= 0, "", "outside_index")
    for i in np.unique(tile[tile >= 0]):
        sel = np.flatnonzero(tile == i)
        inside = inside_footprints(footprint_union(tiles.bundle(int(i))), table["x"].to_numpy()[sel],
                                   table["y"].to_numpy()[sel])
        table.loc[sel[inside], "valid"] = False
        table.loc[sel[inside], "reason"] = "inside_building"
    table["_row"] = np.arange(len(table))
    claim_dir(out, DATASET_KIND)  # the first write
    (out / PARTS).mkdir(parents=True, exist_ok=True)
    write_json(out / PARTS / "plan.json", {"key": key})
    parts: dict[int, Path] = {}
    todo = [int(i) for i in np.unique(tile[tile >= 0]) if table["valid"].to_numpy()[tile == i].any()]
    for n_done, i in enumerate(todo):
        part = out / PARTS / tiles.names[i]
        part.mkdir(parents=True, exist_ok=True)
        rows = table[(tile == i) & table["valid"].to_numpy(bool)]
        path = part / POSES
        if not path.is_file():
            with atomic_path(path) as tmp:
                rows.drop(columns=["valid", "reason"]).to_parquet(tmp, index=False)
        if progress and len(todo) > 1:
            logger.info(f"render: tile {tiles.names[i]} ({n_done + 1}/{len(todo)}), {len(rows)} views")
        render_aoi(tiles.bundle(i).root, part / "views", variant=variant, image_size_px=size, fov_deg=fov,
                    depth_far=depth_far, batch=batch, resume=resume, progress=progress, poses=path,
                    horizon_edge=horizon_edge)
        parts[i] = part / "views"
    if not parts:
        raise CityGeoError(f"{poses}: no pose lies in the free space of the index {meta['root']}'s tiles")
    return _join(meta, table, parts, out, Path(poses), key, t0)


def _join(meta: dict[str, Any], table: Any, parts: dict[int, Path], out: Path, poses: Path, key: dict[str, Any],
          t0: float) -> dict[str, Any]:
    """The tiles' parts joined in the input table's order (see the module doc)."""
    import geopandas as gpd

    views = np.full(len(table), -1, np.int64)
    cols: dict[str, np.ndarray] = {}
    images: dict[str, list[np.ndarray]] = {c: [] for c in CHANNELS}
    rows_of: list[np.ndarray] = []
    metas = []
    for _, part in sorted(parts.items()):
        ds = open_dataset(part)
        metas.append(ds.meta)
        p = ds.poses.sort_values("view")
        p = p[p["view"] >= 0]
        rows = p["_row"].to_numpy(np.int64)
        rows_of.append(rows)
        for c in ("edge_count", "sky_top_fraction", "horizon_edge", "valid", "reason"):
            cols.setdefault(c, np.empty(len(table), object))[rows] = p[c].to_numpy()
        for c in CHANNELS:
            images[c].append(ds.read(c, p["view"].to_numpy()))
    rendered = np.concatenate(rows_of)
    order = np.argsort(rendered, kind="stable")
    views[rendered[order]] = np.arange(len(rendered))
    table = table.copy()
    table["view"] = views
    table["edge_count"] = np.where(views >= 0, cols["edge_count"], -1).astype(np.int32)
    table["sky_top_fraction"] = np.where(views >= 0, cols["sky_top_fraction"], np.nan).astype(np.float32)
    table["horizon_edge"] = np.where(views >= 0, cols["horizon_edge"], False).astype(bool)
    table["valid"] = np.where(views >= 0, cols["valid"], False).astype(bool)
    table["reason"] = np.where(views >= 0, cols["reason"], table["reason"].to_numpy()).astype(str)
    table.loc[(views < 0) & (table["reason"] == ""), "reason"] = "invalid_in_bundle"
    table = table.drop(columns="_row")
    first = metas[0]
    w, h = first["size"]
    cv = int(first["settings"]["chunk_views"])
    invalid: dict[str, int] = {}
    for r in table.loc[~table["valid"], "reason"]:
        for part in str(r).split("+"):
            invalid[part] = invalid.get(part, 0) + 1
    frame = index_frame(meta)
    seconds = float(sum(m.get("seconds") or 0 for m in metas))
    render_meta = {
        **{k: v for k, v in first.items() if k not in ("tiles", "table_rows", "table_size", "shard")},
        "aoi_dir": str(Path(meta["root"]).resolve()), "aoi": frame, "index": frame["index"],
        "views": int(len(rendered)), "poses": int(len(table)), "valid_views": int(table["valid"].sum()),
        "invalid": invalid, "seconds": round(seconds, 3),
        "views_per_s": round(len(rendered) / seconds, 1) if seconds > 0 else None,
        "total_seconds": round(time.perf_counter() - t0, 3),
        "peak_memory_mb": max(m.get("peak_memory_mb") or 0 for m in metas),
        "tiles": [{"name": Path(str(m["aoi_dir"])).name, "views": int(m["views"])} for m in metas],
        "poses_file": str(poses.resolve()), "fingerprint": {"key": key, "parts": [m["fingerprint"] for m in metas]},
    }
    with output_dir(out, DATASET_KIND) as tmp:
        create_arrays(tmp, len(rendered), w, h, chunk_views=cv)
        writer = ChunkWriter(tmp)
        for c in CHANNELS:
            data = np.concatenate(images[c])[order]
            for k, lo in enumerate(range(0, len(data), cv)):
                writer.write(c, k, data[lo:lo + cv])
        frame_crs = index_crs(meta)
        geo = gpd.GeoDataFrame(table, geometry=gpd.points_from_xy(table["x"], table["y"]), crs=frame_crs)
        write_geoparquet(with_heading(geo), tmp / POSES)
        describe_store(tmp, float(render_meta["depth_far"]))
        write_json(tmp / RENDER_JSON, render_meta)
    return render_meta
