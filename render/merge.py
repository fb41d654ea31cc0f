"""Datasets joined into one: the shards of one render (``citygeo render-merge``) and the tiles of a tiles folder.

:func:`merge_shards`: the shards (``--shard 1/N`` ... ``N/N``) must be finished, from the same AOI bundle (same
mesh and poses files) and the same settings apart from the shard, and all ``N`` of them must be given once.
Their pose-table rows are contiguous slices of the unsharded table and their views are contiguous runs of its
views, so the merge is a concatenation: the result equals what one unsharded run writes (images,
``poses.parquet``); its ``render.json`` sums the shards' render times.

:func:`mosaic`: the tile datasets of a tiles folder (``citygeo tiles``, rendered by :mod:`render.distributed`) in
tile order: poses get global ids and global grid indices, ``aoi`` in ``render.json`` becomes the frame of the
whole tile grid, and the training positions neighbouring tiles share on their borders are kept once (from the
first tile that has them).

Either result is built aside and moved into place.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.crs import to_wgs84
from citygeo.errors import CityGeoError
from citygeo.geoparquet import with_heading, write_geoparquet
from citygeo.io import check_output_dir, output_dir
from render.run import valid_shares
from render.store import (
    CHANNELS,
    DATASET_KIND,
    POSES,
    ChunkWriter,
    create_arrays,
    open_dataset,
    read_render_json,
    write_render_json,
)
from render.store_attrs import describe_store
from render.verify import verify_chunks


def merge_shards(shard_dirs: list[str | Path], out_dir: str | Path, progress: bool = True) -> dict[str, Any]:
    """Merge the finished shards of one render (``--shard 1/N`` ... ``N/N``) into the dataset one run would write.

    Parameters
    ----------
    shard_dirs : list of str or Path
        Every shard's dataset folder, each once (any order), from the same AOI and the same settings.
    out_dir : str or Path
        The merged dataset folder (built aside and moved into place).
    progress : bool
        Show a progress bar (it switches itself off where stderr is not a terminal).

    Returns
    -------
    dict
        The merged ``render.json`` (the render times summed, ``merged_from`` naming the shards).

    Raises
    ------
    CityGeoError
        No shards, an unfinished or foreign folder, shards of other AOIs, settings or splits, or an incomplete set.
    """
    import geopandas as gpd
    import pandas as pd
    import zarr
    from tqdm import tqdm

    if not shard_dirs:
        raise CityGeoError("no shard folders given")
    check_output_dir(out_dir, DATASET_KIND, shard_dirs)
    shards = [open_dataset(p) for p in shard_dirs]
    metas = [s.meta for s in shards]
    _check(shard_dirs, metas)
    for s in shards:  # every chunk whole: the merged chunks are never written from zarr's blank fill value
        verify_chunks(s, CHANNELS, np.arange(int(s.meta["views"])))
    order = sorted(range(len(shards)), key=lambda i: metas[i]["shard"][0])
    shards = [shards[i] for i in order]
    metas = [metas[i] for i in order]
    counts = [int(m["views"]) for m in metas]
    offsets = np.concatenate([[0], np.cumsum(counts)])
    total = int(offsets[-1])
    first = metas[0]
    w, h = first["size"]
    cv = int(first["settings"]["chunk_views"])

    out = Path(out_dir)
    with output_dir(out, DATASET_KIND, shard_dirs) as tmp:
        create_arrays(tmp, total, w, h, chunk_views=cv)
        writer = ChunkWriter(tmp)
        srcs = [zarr.open_group(s.root / "images.zarr", mode="r") for s in shards]
        bar = tqdm(total=total, unit=" views", desc="merge", disable=None if progress else True)
        for c in range(-(-total // cv)):
            lo, hi = c * cv, min((c + 1) * cv, total)
            for name in CHANNELS:
                pieces = []
                for i, g in enumerate(srcs):
                    a, b = max(lo, offsets[i]), min(hi, offsets[i + 1])
                    if a < b:
                        pieces.append(g[name][a - offsets[i]:b - offsets[i]])
                writer.write(name, c, np.concatenate(pieces))
            bar.update(hi - lo)
        bar.close()
        tables = []
        for s, off in zip(shards, offsets[:-1], strict=True):
            t = gpd.read_parquet(s.root / POSES) if _has_geometry(s.root / POSES) else \
                pd.read_parquet(s.root / POSES)
            view = t["view"].to_numpy()
            t["view"] = np.where(view >= 0, view + off, -1).astype(np.int64)
            tables.append(t)
        table = pd.concat(tables, ignore_index=True)
        if hasattr(tables[0], "crs"):
            table = gpd.GeoDataFrame(table, geometry="geometry", crs=tables[0].crs)
        table = with_heading(table)
        if isinstance(table, gpd.GeoDataFrame):
            write_geoparquet(table, tmp / POSES)
        else:
            table.to_parquet(tmp / POSES)
        seconds = float(sum(m.get("seconds") or 0 for m in metas))
        fp = dict(first["fingerprint"])
        fp["shard"], fp["views"] = [0, 1], total
        meta = {
            **first,
            "views": total, "poses": int(len(table)), "valid_views": int(table["valid"].sum()),
            "invalid": _sum_dicts([m.get("invalid", {}) for m in metas]),
            "valid_share": _valid_shares(table, first),
            "seconds": round(seconds, 3), "views_per_s": round(total / seconds, 1) if seconds > 0 else None,
            "total_seconds": round(float(sum(m.get("total_seconds") or 0 for m in metas)), 3),
            "peak_memory_mb": max(m.get("peak_memory_mb") or 0 for m in metas),
            "cpu_seconds": round(float(sum(m.get("cpu_seconds") or 0 for m in metas)), 3),
            "cpu_views": int(sum(m.get("cpu_views") or 0 for m in metas)),
            "shard": [0, 1], "table_rows": [0, int(first["table_size"])],
            "settings": {**first["settings"], "shard": [0, 1]},
            "fingerprint": fp,
            "merged_from": [str(Path(s.root).resolve()) for s in shards],
            "variants": sorted({str(m.get("variant")) for m in metas}),
        }
        describe_store(tmp, float(meta["depth_far"]))
        write_render_json(tmp, meta)
    return meta


def _check(dirs: list[str | Path], metas: list[dict[str, Any]]) -> int:
    """Validate that the shards belong together and are complete; returns N."""
    for d, m in zip(dirs, metas, strict=True):
        if not m.get("shard"):
            raise CityGeoError(f"{d}: not a citygeo render (no shard record); nothing to merge")
    n = int(metas[0]["shard"][1])
    ks = sorted(int(m["shard"][0]) for m in metas)
    if any(int(m["shard"][1]) != n for m in metas):
        raise CityGeoError("the shards come from different --shard K/N splits")
    if ks != list(range(n)):
        missing = sorted(set(range(n)) - set(ks))
        dup = sorted({k for k in ks if ks.count(k) > 1})
        what = []
        if missing:
            what.append("missing " + ", ".join(f"{k + 1}/{n}" for k in missing))
        if dup:
            what.append("given twice " + ", ".join(f"{k + 1}/{n}" for k in dup))
        raise CityGeoError(f"incomplete set of shards: {'; '.join(what)}")

    def base(m: dict[str, Any]) -> dict[str, Any]:
        fp = dict(m.get("fingerprint") or {})
        fp.pop("shard", None)
        fp.pop("views", None)
        return fp

    ref = base(metas[0])
    for d, m in zip(dirs, metas, strict=True):
        if base(m) != ref:
            diff = sorted(k for k in set(ref) | set(base(m)) if ref.get(k) != base(m).get(k))
            raise CityGeoError(f"{d}: rendered from another AOI or with other settings ({', '.join(diff)})")
    rows = sorted((int(m["shard"][0]), m["table_rows"]) for m in metas)
    stop = 0
    for _, (a, b) in rows:
        if a != stop:
            raise CityGeoError("the shards' pose rows do not line up; render them again with the same settings")
        stop = b
    if stop != int(metas[0]["table_size"]):
        raise CityGeoError("the shards do not cover the whole pose table")
    return n


def _has_geometry(path: Path) -> bool:
    import pyarrow.parquet as pq

    return b"geo" in (pq.read_schema(path).metadata or {})


def _sum_dicts(ds: list[dict[str, int]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in ds:
        for k, v in d.items():
            out[k] = out.get(k, 0) + int(v)
    return out


def _valid_shares(table: object, first: dict) -> dict:
    rules = first.get("rules", {})
    return valid_shares(table, int(rules.get("min_edges", 8)), float(rules.get("min_sky_top_fraction", 0.5)))


def views_per_second(views: int, seconds: float) -> float | None:
    """A rate rounded to 0.1 (None for no time)."""
    return round(views / seconds, 1) if seconds > 0 else None


def mosaic(index: dict[str, Any], names: list[str], datasets: list[Path], out: Path, info: dict[str, Any],
           progress: bool = False, t0: float | None = None) -> dict[str, Any]:
    """Join the tile datasets (in tile order) into one dataset in ``out`` (see the module docstring); ``info`` is the
    distributed job's record (``render.json``'s ``distributed``)."""
    import geopandas as gpd
    import pandas as pd
    import zarr
    from pyproj import CRS

    t0 = time.perf_counter() if t0 is None else t0
    metas = [read_render_json(d) for d in datasets]
    first = metas[0]
    for n, m in zip(names, metas, strict=True):
        for key in ("size", "fov_deg", "depth_far", "channels"):
            if m.get(key) != first.get(key):
                raise CityGeoError(f"tile {n}: rendered with another {key} than {names[0]}; render them together")
    grid = first["aoi"]["grid"]
    step = float(grid["step"])
    x0, y0 = (float(v) for v in index["origin"])
    if not index.get("grid_joins", True):
        raise CityGeoError(f"the tiles' pose grids do not join (step {step:g} m does not divide the tile "
                           f"{index['tile']:g} m), so they cannot form one dataset; render each tile on its own")
    w, h = first["size"]
    cv = int(first["settings"]["chunk_views"])

    tables, keeps, tile_info = [], [], []
    taken: set[tuple[int, int]] = set()
    pose_offset = 0
    for name, d, m in zip(names, datasets, metas, strict=True):
        t = pd.read_parquet(d / POSES)
        t = t.drop(columns=[c for c in ("geometry",) if c in t.columns])
        gx = np.floor((t["x"].to_numpy() - x0) / step + 1e-6).astype(np.int64)
        gy = np.floor((t["y"].to_numpy() - y0) / step + 1e-6).astype(np.int64)
        train = t["split"].astype(str).to_numpy() == "train"
        pos = set(zip(gx[train].tolist(), gy[train].tolist(), strict=True))
        dup_pos = pos & taken
        dup = train & np.fromiter(((a, b) in dup_pos for a, b in zip(gx, gy, strict=True)), bool, len(t))
        taken |= pos
        keep = ~dup
        t = t.assign(tile=name, tile_pose=t["pose"].to_numpy(), tile_view=t["view"].to_numpy(),
                     tile_ix=t["ix"].to_numpy(), tile_iy=t["iy"].to_numpy())
        t["pose"] = t["pose"].to_numpy() + pose_offset
        t["ix"], t["iy"] = gx.astype(np.int32), gy.astype(np.int32)
        c = m["aoi"]["counts"]
        pose_offset += int(c["train_poses"]) + int(c["test_poses"])
        t = t[keep].reset_index(drop=True)
        views = t["tile_view"].to_numpy()
        keeps.append(np.sort(views[views >= 0]))
        tables.append(t)
        tile_info.append({"name": name, "views": int((views >= 0).sum()), "poses": len(t),
                          "shared_border_poses_dropped": int(dup.sum()), "seconds": m.get("seconds")})
    offsets = np.concatenate([[0], np.cumsum([len(k) for k in keeps])]).astype(np.int64)
    total = int(offsets[-1])
    for t, k, off in zip(tables, keeps, offsets[:-1], strict=True):
        v = t["tile_view"].to_numpy()
        t["view"] = np.where(v >= 0, np.searchsorted(k, v) + off, -1).astype(np.int64)

    table = pd.concat(tables, ignore_index=True)
    crs = CRS.from_wkt(index["crs_wkt"])
    table = gpd.GeoDataFrame(table, geometry=gpd.points_from_xy(table["x"], table["y"]), crs=crs)
    aoi = _mosaic_aoi(first["aoi"], index, [m["aoi"] for m in metas])
    seconds = float(sum(m.get("seconds") or 0 for m in metas))
    invalid: dict[str, int] = {}
    for r in table.loc[~table["valid"].astype(bool), "reason"].astype(str):
        for part in r.split("+"):
            invalid[part] = invalid.get(part, 0) + 1
    with output_dir(out, DATASET_KIND) as tmp:
        create_arrays(tmp, total, w, h, chunk_views=cv)
        writer = ChunkWriter(tmp)
        srcs = [zarr.open_group(d / "images.zarr", mode="r") for d in datasets]
        for name in CHANNELS:
            buf: list[np.ndarray] = []
            n_buf, chunk = 0, 0
            for g, k in zip(srcs, keeps, strict=True):
                arr = g[name]
                for s in range(0, len(k), cv):
                    sel = k[s:s + cv]
                    block = arr[int(sel[0]):int(sel[-1]) + 1][sel - sel[0]]
                    buf.append(block)
                    n_buf += len(block)
                    while n_buf >= cv:
                        data = np.concatenate(buf)
                        writer.write(name, chunk, data[:cv])
                        chunk += 1
                        buf, n_buf = [data[cv:]], n_buf - cv
            if n_buf:
                writer.write(name, chunk, np.concatenate(buf))
        write_geoparquet(with_heading(table), tmp / POSES)
        meta = {
            **first,
            "aoi_dir": str(Path(index["root"]).resolve()), "aoi": aoi,
            "views": total, "poses": int(len(table)), "valid_views": int(table["valid"].sum()),
            "invalid": invalid, "seconds": round(seconds, 3), "views_per_s": views_per_second(total, seconds),
            "valid_share": _valid_shares(table, first),
            "total_seconds": round(float(sum(m.get("total_seconds") or 0 for m in metas)), 3),
            "peak_memory_mb": max(m.get("peak_memory_mb") or 0 for m in metas),
            "scene": {k: int(sum(m["scene"][k] for m in metas)) for k in first.get("scene", {})},
            "shard": None, "table_rows": [0, int(len(table))], "table_size": int(len(table)),
            "tiles": tile_info,
            "distributed": {**info, "wall_seconds": round(time.perf_counter() - t0, 3),
                            "views_per_s_wall": views_per_second(total, info["render_wall_seconds"])},
        }
        meta.pop("merged_from", None)
        meta["fingerprint"] = {"distributed": info["fingerprint"]}
        describe_store(tmp, float(meta["depth_far"]))
        write_render_json(tmp, meta)
    return meta


def _mosaic_aoi(first: dict[str, Any], index: dict[str, Any], tiles: list[dict[str, Any]]) -> dict[str, Any]:
    """The frame of the whole tile grid, in the form of a bundle's ``aoi.json``."""
    from pyproj import CRS  # with the other geodata libraries, loaded when tiles are joined

    x0, y0 = (float(v) for v in index["origin"])
    size = [float(index["nx"] * index["tile"]), float(index["ny"] * index["tile"])]
    cx, cy = x0 + size[0] / 2, y0 + size[1] / 2
    lon, lat = to_wgs84(CRS.from_wkt(index["crs_wkt"])).transform(cx, cy)
    counts: dict[str, int] = {}
    for t in tiles:
        for k, v in t.get("counts", {}).items():
            counts[k] = counts.get(k, 0) + int(v)
    aoi = {k: v for k, v in first.items() if k not in ("tile", "mesh", "sources", "z_offset", "seconds")}
    aoi.update(origin=[x0, y0], size=size, center=[cx, cy], center_lat_lon=[float(lat), float(lon)],
               center_wgs84=[float(lat), float(lon)], counts=counts,
               mesh=None, sources=index.get("sources", []),
               tiles={"index": str(Path(index["root"]).resolve()), "tile": index["tile"], "nx": index["nx"],
                      "ny": index["ny"], "names": [t["tile"]["name"] for t in tiles if "tile" in t]})
    return aoi
