"""``citygeo render-merge``: shards of one render (``--shard 1/N`` ... ``N/N``) joined into one dataset.

The shards must be finished, from the same AOI bundle (same mesh and poses files) and the same settings
apart from the shard, and all ``N`` of them must be given once. Their pose-table rows are contiguous
slices of the unsharded table and their views are contiguous runs of its views, so the merge is a
concatenation: the result equals what one unsharded run writes (images, ``poses.parquet``); its
``render.json`` sums the shards' render times. The merged folder is built aside and moved into place.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from citygeo.errors import CityGeoError
from citygeo.geoparquet import with_heading, write_geoparquet
from citygeo.io import atomic_dir
from render.store import CHANNELS, POSES, ChunkWriter, create_arrays, open_dataset, write_render_json
from render.store_attrs import describe_store


def merge(shard_dirs: list[str | Path], out_dir: str | Path, progress: bool = True) -> dict[str, Any]:
    """Merge finished shard datasets into ``out_dir``; returns the merged ``render.json``."""
    import geopandas as gpd
    import pandas as pd
    import zarr
    from tqdm import tqdm

    if not shard_dirs:
        raise CityGeoError("no shard folders given")
    shards = [open_dataset(p) for p in shard_dirs]
    metas = [s.meta for s in shards]
    _check(shard_dirs, metas)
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
    with atomic_dir(out) as tmp:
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
    from render.run import valid_shares

    rules = first.get("rules", {})
    return valid_shares(table, int(rules.get("min_edges", 8)), float(rules.get("min_sky_top_fraction", 0.5)))
