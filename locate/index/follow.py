"""An index that follows its city model: ``citygeo index`` run again on a changed model into the same index.

Each tile's content is keyed by a digest (:func:`tile_digest`: its mesh arrays, which hold the buildings of
the tile and of its margin, and its pose grid with the in-building flags). When a finished index is built
again with the same settings and area but changed sources, :mod:`locate.index.build` re-tiles (one cheap
pass), compares the digests with those stored in ``index.json`` (``tile_digests``) and renders only the
changed tiles' grids (:class:`ChangedViews`, into ``INDEX/.update``). From those renders three stages replace
the rows the changed tiles own, keeping every other row as it is:

* :func:`update_database_stage`: the database rows, described with the index's trained descriptor;
* :func:`update_skyline_stage`: the skyline panoramas of the changed tiles' positions (from all their views,
  as :func:`locate.index.stages.skyline_stage` does);
* :func:`update_photo_stage`: the photo descriptor's rows, described with the index's photo model.

The rows end as a fresh build's with the same models would have them: in tile order, each tile's border
positions owned by the first tile (in order) whose grid has them (the rule of :func:`render.merge.mosaic`), the
``view`` numbers of the mosaic (kept views counted per tile, ``tile_views``), the skyline positions in the
order of their first view, and the photo rows in the database's row order.

The descriptors are not trained again (they are a property of the city's look, not of one building); a
fresh build that should equal the update is given the same models (``citygeo index --descriptor MODEL
--photo-descriptor PHOTO_MODEL``). The calibration runs again over the new index.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.errors import CityGeoError
from citygeo.index_parts import describe_parts
from citygeo.io import atomic_path, read_json, write_json
from locate.index.settings import Build, IndexSettings, peak_mb, remove_ours

UPDATE_DIR = ".update"
"""Where an update renders the changed tiles' grids (removed when it finishes)."""
DB_COLUMNS = ["view", "x", "y", "yaw_deg", "pitch_deg", "tile", "ix", "iy", "iyaw", "ipitch"]
CHUNK = 8192
"""Views read and described at a time."""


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


def tile_blocks(tiles: list[str], per_tile: dict[str, int]) -> dict[str, slice]:
    """Each tile's rows of a table whose rows run tile by tile (in ``tiles`` order, ``per_tile`` rows each)."""
    ends = np.cumsum([int(per_tile.get(n, 0)) for n in tiles]).tolist()
    return {n: slice(e - int(per_tile.get(n, 0)), e) for n, e in zip(tiles, ends, strict=True)}


class ChangedViews:
    """The changed tiles' grids rendered into ``INDEX/.update`` on first use (a resumed update reuses them),
    and each tile's views as the mosaic of a fresh build keeps them (:meth:`tile`)."""

    def __init__(self, build: Build, out: Path, s: IndexSettings, changed: list[str], key: str,
                 dask: str | None, scheduler: str | None) -> None:
        self.build, self.out, self.s, self.changed, self.key = build, out, s, list(changed), key
        self.dask, self.scheduler = dask, scheduler
        self.index = read_json(out / "tiles" / "tiles.json")
        self.order = [t["name"] for t in self.index["tiles"]]
        self.paths = {t["name"]: out / "tiles" / t["path"] for t in self.index["tiles"]}
        self.work = out / UPDATE_DIR
        self._dropped: dict[str, set[tuple[int, int]]] | None = None

    def _render(self) -> None:
        from render.distributed import render_distributed

        if self._dropped is not None:
            return
        mark = self.work / "update.json"
        if (read_json(mark, missing_ok=True) or {}).get("key") != self.key:
            remove_ours(self.work)  # the renders of another change
        self.work.mkdir(parents=True, exist_ok=True)
        write_json(mark, {"key": self.key, "tiles": self.changed})
        if self.changed:  # its finished parts reused (resume)
            render_distributed([self.paths[n] for n in self.changed], self.work / "views", dask=self.dask,
                               scheduler=self.scheduler, progress=self.build.progress, image_size_px=self.s.view_size,
                               fov_deg=self.s.fov_deg, split="train")
        self._dropped = _owned(self.out / "tiles", self.index, self.s.step)

    def tile(self, name: str) -> tuple[Any, Any]:
        """The render dataset of the changed tile ``name`` and its kept views' pose rows (those of border
        positions an earlier tile owns dropped), in view order, with the index grid's ``ix``, ``iy``, the
        ``tile`` and ``local`` (the view's number among the tile's kept views)."""
        from render.store import open_dataset

        self._render()
        assert self._dropped is not None
        one = len(self.changed) == 1  # one bundle: the dataset is the folder itself
        ds = open_dataset(self.work / "views" if one else self.work / "views" / self.paths[name].resolve().name)
        p = ds.poses
        gx, gy = _grid_cells(p["x"].to_numpy(), p["y"].to_numpy(), self.index["origin"], self.s.step)
        train = p["split"].astype(str).to_numpy() == "train"
        gone = self._dropped[name]
        dup = train & np.fromiter(((a, b) in gone for a, b in zip(gx, gy, strict=True)), bool, len(p))
        p = p.assign(ix=gx.astype(np.int32), iy=gy.astype(np.int32), tile=name)[~dup]
        p = p[p["view"].to_numpy() >= 0].sort_values("view").reset_index(drop=True)
        return ds, p.assign(local=np.arange(len(p), dtype=np.int64))

    def close(self) -> None:
        """Remove the renders (every update stage has run)."""
        remove_ours(self.work)


def _valid(p: Any) -> Any:
    return p[p["valid"].astype(bool).to_numpy()].reset_index(drop=True)


def _describe(model: Any, ds: Any, views: np.ndarray, inputs: Any) -> list[np.ndarray]:
    from learn.descriptor import describe

    return [describe(model, inputs(ds, views[lo:lo + CHUNK])) for lo in range(0, len(views), CHUNK)]


def update_database_stage(build: Build, key: str, out: Path, views: ChangedViews,
                          previous: dict[str, Any]) -> dict[str, Any]:
    """Describe the changed tiles' views with the index's descriptor and replace the database rows they own
    (the module doc); the database stage's record, with ``update`` figures."""
    import pandas as pd

    from citygeo.geoparquet import write_points
    from learn.descriptor import descriptor_input, load_descriptor
    from learn.place_index import load_descriptors, store_descriptors
    from locate.index.citywide import DATABASE, DESCRIPTORS_NPY, VIEWS_PARQUET
    from locate.index.stages import finish_database

    done = build.done("database", key)
    if done is not None:
        return done
    t0 = time.perf_counter()
    order, changed = views.order, views.changed
    folder = out / DATABASE
    rows = pd.read_parquet(folder / VIEWS_PARQUET)
    desc = load_descriptors(folder / DESCRIPTORS_NPY)
    old_counts = {n: int(v) for n, v in (previous.get("tile_views") or {}).items()}
    build.say("database", f"the model changed in {len(changed)} of {len(order)} tiles: rendering and describing "
                          "their views again")
    new_parts: dict[str, tuple[Any, np.ndarray]] = {}
    counts = dict(old_counts)
    if changed:
        model, _ = load_descriptor(out / "descriptor" / "model.pt")

        def lean(ds: Any, v: np.ndarray) -> Any:
            return descriptor_input(ds.read("edges", v), ds.read("faces", v), model.spec.hw)

        for name in changed:
            ds, kept = views.tile(name)
            counts[name] = len(kept)
            p = _valid(kept)
            parts = _describe(model, ds, p["view"].to_numpy(), lean)
            d = np.concatenate(parts).astype(np.float32) if parts else np.zeros((0, desc.shape[1]), np.float32)
            table = pd.DataFrame({"view": p["local"].to_numpy(np.int64),  # the tile's own; offset below
                                  **{c: p[c].to_numpy() for c in ("x", "y", "yaw_deg", "pitch_deg")},
                                  "tile": name, **{c: p[c].to_numpy() for c in ("ix", "iy", "iyaw", "ipitch")}})
            new_parts[name] = (table, d)
    offsets = {n: b.start for n, b in tile_blocks(order, counts).items()}
    old_offsets = {n: b.start for n, b in tile_blocks(order, old_counts).items()}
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
    store_descriptors(folder / DESCRIPTORS_NPY, new_desc)
    tiles_json = views.index
    write_points(new_rows, folder / VIEWS_PARQUET, tiles_json.get("crs_wkt") or tiles_json["crs"])  # GeoParquet
    update = {"tiles": len(order), "tiles_rebuilt": len(changed), "rebuilt": list(changed),
              "rows_removed": removed, "rows_added": added, "seconds": round(time.perf_counter() - t0, 3)}
    build.say("database", f"rebuilt {len(changed)} of {len(order)} tiles: {removed} rows replaced by {added}")
    return finish_database(build, key, t0, folder, new_desc, new_rows, tile_views=counts, update=update)


def update_skyline_stage(build: Build, key: str, out: Path, views: ChangedViews,
                         tile_views: dict[str, int]) -> dict[str, Any]:
    """Replace the skyline panoramas of the changed tiles' positions (from all their kept views, valid or not)
    and keep the others; positions in tile order, each tile's in the order of their first view, as a fresh
    build's (:func:`locate.index.stages.skyline_stage`)."""
    import pandas as pd

    from learn.skyline import (
        PANORAMAS_NPY,
        POSITIONS_PARQUET,
        SKYLINE_DIR,
        SKYLINE_JSON,
        panoramas_from_views,
        save_skyline,
    )

    done = build.done("skyline", key)
    if done is not None:
        return done
    t0 = time.perf_counter()
    folder = out / SKYLINE_DIR
    meta = read_json(folder / SKYLINE_JSON, missing_ok=True)
    if meta is None:
        raise CityGeoError(f"{out}: the index has no skyline panoramas to update; build it afresh")
    pano = np.load(folder / PANORAMAS_NPY)
    positions = pd.read_parquet(folder / POSITIONS_PARQUET)
    cols = list(positions.columns)
    tile_of = positions["tile"].astype(str).to_numpy()
    build.say("skyline", f"the panoramas of the positions of {len(views.changed)} changed tiles")
    panos, tables = [], []
    for name in views.order:
        if name in views.changed:
            ds, p = views.tile(name)
            v = p["view"].to_numpy()
            chunks = (ds.read("faces", v[lo:lo + CHUNK]) for lo in range(0, len(v), CHUNK))
            pa, pos, _ = panoramas_from_views(chunks, p, int(ds.meta["width"]), int(ds.meta["height"]),
                                              float(ds.meta["fov_deg"]))
            pos = pos[cols].astype(positions.dtypes.to_dict())
        else:
            sel = tile_of == name
            pa, pos = pano[sel], positions[sel]
        panos.append(np.asarray(pa, np.float16))
        tables.append(pos)
    new_pano = np.concatenate(panos) if panos else pano[:0]
    new_pos = pd.concat(tables, ignore_index=True)
    n_views = int(sum(int(tile_views.get(n, 0)) for n in views.order))
    save_skyline(folder, new_pano, new_pos, float(meta["top_deg"]), {"views": n_views})
    return build.record("skyline", key, t0, positions=int(len(new_pano)), top_deg=round(float(meta["top_deg"]), 3),
                        bytes=int(new_pano.nbytes), peak_memory_mb=peak_mb(), followed=True,
                        rebuilt=list(views.changed), parts=describe_parts(out, SKYLINE_DIR))


def update_photo_stage(build: Build, key: str, out: Path, views: ChangedViews,
                       previous: dict[str, Any]) -> dict[str, Any]:
    """Describe the changed tiles' valid views with the index's photo model and replace the photo rows they own
    (the rows of the database before the update, ``previous``'s ``tile_rows``), in the database's row order."""
    from learn.descriptor import load_descriptor, silhouette_input
    from locate.index.stages import PHOTO

    done = build.done(PHOTO, key)
    if done is not None:
        return done
    t0 = time.perf_counter()
    folder = out / PHOTO
    if not (folder / "model.pt").is_file():  # built without one (--photo-steps 0)
        remove_ours(folder)
        return build.record(PHOTO, key, t0, trained=False)
    model, extra = load_descriptor(folder / "model.pt")
    old = np.load(folder / "descriptors.npy")
    old_rows = {n: int(v) for n, v in (previous.get("tile_rows") or {}).items()}
    if sum(old_rows.values()) != len(old):
        raise CityGeoError(f"{folder / 'descriptors.npy'}: {len(old)} rows, the database before the update had "
                           f"{sum(old_rows.values())}; build the index afresh")
    blocks = tile_blocks(views.order, old_rows)
    build.say(PHOTO, f"describing the views of {len(views.changed)} changed tiles with the photo descriptor")
    hw = tuple(model.spec.hw)

    def silhouette(ds: Any, v: np.ndarray) -> Any:
        return silhouette_input(ds.read("faces", v), None, hw)

    parts = []
    for name in views.order:
        if name in views.changed:
            ds, p = views.tile(name)
            d = _describe(model, ds, _valid(p)["view"].to_numpy(), silhouette)
            parts.append(np.concatenate(d).astype(np.float16) if d else np.zeros((0, old.shape[1]), np.float16))
        else:
            parts.append(old[blocks[name]])
    desc = np.concatenate(parts) if parts else old[:0]
    with atomic_path(folder / "descriptors.npy") as tmp, open(tmp, "wb") as f:
        np.save(f, desc.astype(np.float16))
    return build.record(PHOTO, key, t0, trained=False, followed=True, rebuilt=list(views.changed),
                        descriptors=int(len(desc)),
                        descriptor={"arch": "PlaceNet", **model.spec.as_dict(), **(extra.get("record") or {})},
                        peak_memory_mb=peak_mb(),
                        parts=describe_parts(out, f"{PHOTO}/model.pt", f"{PHOTO}/descriptors.npy"))
