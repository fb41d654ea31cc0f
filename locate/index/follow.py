"""An index that follows its city model: ``citygeo index`` run again on a changed model into the same index.

Each tile's content is keyed by a digest (:func:`tile_digest`: its mesh arrays, which hold the buildings of
the tile and of its margin, and its pose grid with the in-building flags). When a finished index is built
again with the same settings and area but changed sources, :mod:`locate.index.build` re-tiles (one cheap
pass), compares the digests with those stored in ``index.json`` (``tile_digests``) and, in
:func:`update_database_stage`, renders only the changed tiles' grids, describes their views with the index's
trained descriptor, and replaces the database rows those tiles own; every other row is kept as it is. The
rows end as a fresh build's with the same descriptor would have them: in tile order, each tile's border
positions owned by the first tile (in order) whose grid has them (the rule of :func:`render.merge.mosaic`), and
the ``view`` numbers of the mosaic (kept views counted per tile, ``tile_views``).

The descriptor is not trained again (it is a property of the city's look, not of one building); a fresh
build that should equal the update is given the same model (``citygeo index --descriptor MODEL``). The
calibration runs again over the new database.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.io import read_json
from locate.index.settings import Build, IndexSettings, remove_ours

UPDATE_DIR = ".update"
"""Where an update renders the changed tiles' grids (removed when it finishes)."""
DB_COLUMNS = ["view", "x", "y", "yaw_deg", "pitch_deg", "tile", "ix", "iy", "iyaw", "ipitch"]


def tile_digest(bundle: Path) -> str:
    """A digest of a tile bundle's content: its mesh arrays and its pose grid (positions, angles, validity)."""
    import pandas as pd

    h = hashlib.sha256()
    with np.load(bundle / "mesh.npz") as mesh:
        for name in sorted(mesh.files):
            a = np.ascontiguousarray(mesh[name])
            h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
            h.update(a.tobytes())
    cols = ["split", "ix", "iy", "iyaw", "ipitch", "x", "y", "z", "yaw_deg", "pitch_deg", "valid"]
    poses = pd.read_parquet(bundle / "poses.parquet", columns=cols)
    for c in cols:
        a = poses[c].astype(str).to_numpy() if c == "split" else np.ascontiguousarray(poses[c].to_numpy())
        h.update(c.encode())
        h.update(a.tobytes() if a.dtype != object else "\n".join(a).encode())
    return h.hexdigest()[:16]


def tile_digests(tiles_dir: Path) -> dict[str, str]:
    """``{tile name: digest}`` of every tile of a ``citygeo tiles`` folder."""
    index = read_json(tiles_dir / "tiles.json")
    return {t["name"]: tile_digest(tiles_dir / t["path"]) for t in index["tiles"]}


def changed_tiles(old: dict[str, str] | None, new: dict[str, str]) -> list[str] | None:
    """The tiles whose digest changed, in tile order; None when the two cannot be compared (no stored
    digests, or another set of tiles: then the index is built afresh)."""
    if not old or list(old) != list(new):
        return None
    return [n for n in new if old[n] != new[n]]


def _grid_cells(x: np.ndarray, y: np.ndarray, origin: tuple[float, float], step: float) -> tuple[np.ndarray, ...]:
    gx = np.floor((x - origin[0]) / step + 1e-6).astype(np.int64)
    gy = np.floor((y - origin[1]) / step + 1e-6).astype(np.int64)
    return gx, gy


def _owned(tiles_dir: Path, index: dict[str, Any], step: float) -> dict[str, set[tuple[int, int]]]:
    """Each tile's train positions that are already another (earlier) tile's: the mosaic drops them."""
    import pandas as pd

    taken: set[tuple[int, int]] = set()
    dropped: dict[str, set[tuple[int, int]]] = {}
    for t in index["tiles"]:
        p = pd.read_parquet(tiles_dir / t["path"] / "poses.parquet", columns=["split", "x", "y"])
        p = p[p["split"].astype(str) == "train"]
        gx, gy = _grid_cells(p["x"].to_numpy(), p["y"].to_numpy(), index["origin"], step)
        pos = set(zip(gx.tolist(), gy.tolist(), strict=True))
        dropped[t["name"]] = pos & taken
        taken |= pos
    return dropped


def update_database_stage(build: Build, key: str, out: Path, s: IndexSettings, changed: list[str],
                          previous: dict[str, Any], dask: str | None, scheduler: str | None) -> dict[str, Any]:
    """Render the ``changed`` tiles' grids, describe their views with the index's descriptor and replace the
    database rows they own (the module doc); the database stage's record, with ``update`` figures."""
    import pandas as pd

    from learn.descriptor import describe, descriptor_input, load_descriptor
    from learn.place_index import load_descriptors, store_descriptors
    from locate.index.citywide import DATABASE, DESCRIPTORS_NPY, VIEWS_PARQUET
    from locate.index.stages import _finish_database
    from render.distributed import render_distributed
    from render.store import open_dataset

    done = build.done("database", key)
    if done is not None:
        return done
    t0 = time.perf_counter()
    tiles_dir = out / "tiles"
    index = read_json(tiles_dir / "tiles.json")
    order = [t["name"] for t in index["tiles"]]
    paths = {t["name"]: tiles_dir / t["path"] for t in index["tiles"]}
    folder = out / DATABASE
    rows = pd.read_parquet(folder / VIEWS_PARQUET)
    desc = load_descriptors(folder / DESCRIPTORS_NPY)
    old_counts = {n: int(v) for n, v in (previous.get("tile_views") or {}).items()}
    build.say("database", f"the model changed in {len(changed)} of {len(order)} tiles: rendering and describing "
                          "their views again")
    work = out / UPDATE_DIR
    remove_ours(work)
    new_parts: dict[str, tuple[Any, np.ndarray]] = {}
    counts = dict(old_counts)
    if changed:
        render_distributed([paths[n] for n in changed], work, dask=dask, scheduler=scheduler, progress=build.progress,
                           image_size_px=s.view_size, fov_deg=s.fov_deg, split="train")
        model, _ = load_descriptor(out / "descriptor" / "model.pt")
        dropped = _owned(tiles_dir, index, s.step)
        for name in changed:
            ds = open_dataset(work if len(changed) == 1 else work / paths[name].resolve().name)  # one: OUT itself
            p = ds.poses
            gx, gy = _grid_cells(p["x"].to_numpy(), p["y"].to_numpy(), index["origin"], s.step)
            train = p["split"].astype(str).to_numpy() == "train"
            gone = dropped[name]
            dup = train & np.fromiter(((a, b) in gone for a, b in zip(gx, gy, strict=True)), bool, len(p))
            p = p.assign(ix=gx.astype(np.int32), iy=gy.astype(np.int32))[~dup]
            kept = np.sort(p["view"].to_numpy()[p["view"].to_numpy() >= 0])
            counts[name] = len(kept)
            p = p[p["valid"].astype(bool) & (p["view"] >= 0)].sort_values("view").reset_index(drop=True)
            v = p["view"].to_numpy()
            parts = [describe(model, descriptor_input(ds.read("edges", v[lo:lo + 8192]),
                                                      ds.read("faces", v[lo:lo + 8192]), model.spec.hw))
                     for lo in range(0, len(v), 8192)]
            d = np.concatenate(parts).astype(np.float32) if parts else np.zeros((0, desc.shape[1]), np.float32)
            table = pd.DataFrame({"view": np.searchsorted(kept, v).astype(np.int64),  # local; offset below
                                  **{c: p[c].to_numpy() for c in ("x", "y", "yaw_deg", "pitch_deg")},
                                  "tile": name, **{c: p[c].to_numpy() for c in ("ix", "iy", "iyaw", "ipitch")}})
            new_parts[name] = (table, d)
    offsets = dict(zip(order, np.concatenate([[0], np.cumsum([counts.get(n, 0) for n in order])])[:-1].tolist(),
                       strict=True))
    old_offsets = dict(zip(order, np.concatenate([[0], np.cumsum([old_counts.get(n, 0) for n in order])])[:-1]
                           .tolist(), strict=True))
    tables, descs = [], []
    tile_of = rows["tile"].astype(str).to_numpy()
    for i, name in enumerate(order):
        if name in new_parts:
            table, d = new_parts[name]
            table = table.assign(view=table["view"].to_numpy(np.int64) + offsets[name])
        else:
            sel = tile_of == name
            table = rows.loc[sel, DB_COLUMNS].copy()
            table["view"] = table["view"].to_numpy(np.int64) - old_offsets[name] + offsets[name]
            d = desc[sel]
        table["tile_index"] = np.int64(i)
        tables.append(table)
        descs.append(d)
    removed = int(np.isin(tile_of, changed).sum())
    added = int(sum(len(new_parts[n][0]) for n in new_parts))
    new_rows = pd.concat(tables, ignore_index=True)
    for c in ("ix", "iy", "iyaw", "ipitch"):
        new_rows[c] = new_rows[c].astype(rows[c].dtype)
    new_rows["tile_index"] = new_rows["tile_index"].astype(np.int64)
    new_desc = np.concatenate(descs)
    from citygeo.io import atomic_path

    store_descriptors(folder / DESCRIPTORS_NPY, new_desc)
    with atomic_path(folder / VIEWS_PARQUET) as tmp:
        new_rows.to_parquet(tmp, index=False)
    remove_ours(work)
    update = {"tiles": len(order), "tiles_rebuilt": len(changed), "rebuilt": list(changed),
              "rows_removed": removed, "rows_added": added, "seconds": round(time.perf_counter() - t0, 3)}
    build.say("database", f"rebuilt {len(changed)} of {len(order)} tiles: {removed} rows replaced by {added}")
    return _finish_database(build, key, t0, folder, new_desc, new_rows, tile_views=counts, update=update)
