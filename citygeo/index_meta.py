"""The localization index as the lowest layers see it: ``INDEX/index.json`` and its tile bundles.

``citygeo index`` (:mod:`locate.index.build`) builds the index; ``citygeo queries INDEX`` and ``citygeo render INDEX
--poses`` only need its frame, so this small reader lives here, below every layer that reads it:

* :func:`read_index` opens a finished index (``index.json``, format ``citygeo-index``): its fields checked by
  type and range (:mod:`citygeo.index_schema`), its parts by count, shape, dtype, index id and (under
  64 MB) digest (:mod:`citygeo.index_parts`), and the tile bundles it names there (a missing or broken part
  is one clear error naming it and the index);
* :class:`IndexTiles` finds the tile of a position (the square ``bounds`` of its bundle, half-open
  ``[x0, x1) x [y0, y1)`` but closed on the grid's last column and row, so each position has one tile)
  and opens the bundles;
* :func:`index_frame` is the frame of the whole index in the form of a bundle's ``aoi.json`` (CRS,
  origin, size, grid), for the datasets rendered over it.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.bundle import AOI_JSON, Bundle, read_bundle
from citygeo.errors import CityGeoError
from citygeo.index_parts import check_parts, part_files, seal_problem
from citygeo.index_schema import check_index_meta
from citygeo.io import read_json

INDEX_JSON = "index.json"
INDEX_FORMAT = "citygeo-index"
TILES_DIR = "tiles"
"""The index's ``citygeo tiles`` folder (one AOI bundle per tile)."""


def is_index_dir(path: str | Path) -> bool:
    """Whether ``path`` is a folder with an ``index.json`` (finished or not: :func:`read_index` checks)."""
    return (Path(path) / INDEX_JSON).is_file()


def read_index_json(root: Path) -> dict[str, Any]:
    """``root/index.json`` as it is, unchecked beyond being an index's (its ``format``); a clear error when the
    folder holds no index."""
    if not (root / INDEX_JSON).is_file():
        raise CityGeoError(f"{root}: not a citygeo index (no {INDEX_JSON}; build one with `citygeo index`)")
    meta = read_json(root / INDEX_JSON)
    if not isinstance(meta, dict) or meta.get("format") != INDEX_FORMAT:
        raise CityGeoError(f"{root / INDEX_JSON}: not a citygeo index")
    return meta


def read_index(path: str | Path, check_tiles: bool = True, calibrating: bool = False) -> dict[str, Any]:
    """A finished index's ``index.json`` (with ``root`` added); a clear error when it is not one, when its
    build is unfinished, when a field is missing or wrong, when a part is missing, from another index or
    changed since the build (:func:`open_problems`), or (``check_tiles``) when a tile bundle it names is
    missing. ``calibrating``: also an index whose build has reached its last stage (the calibration, which
    locates views over it)."""
    root = Path(path)
    meta = read_index_json(root)
    if not (meta.get("complete") is True or (calibrating and meta.get("stage") == "calibration")):
        raise CityGeoError(f"{root}: the index build did not finish; rerun `citygeo index` with the same "
                           "arguments to resume it")
    check_index_meta(meta, root / INDEX_JSON, complete=meta.get("complete") is True)
    meta["root"] = str(root)
    if check_tiles:
        for t in meta["tiles"]:
            if not (root / t["path"] / AOI_JSON).is_file():
                raise CityGeoError(f"{root}: tile {t['name']} is missing ({root / t['path']}); rebuild the index")
    problems = open_problems(root, meta)
    if problems:
        raise CityGeoError(f"{root}: refused, a broken part: {problems[0]}"
                           + (f" (and {len(problems) - 1} more; `citygeo check {root}` lists them)"
                              if len(problems) > 1 else "") + "; rebuild the index")
    return meta


_OPENED: dict[tuple[str, ...], list[str]] = {}
"""Parts checked in this process, by the stat of every file they hold (a changed file is checked again)."""


def _stat_key(root: Path, meta: dict[str, Any]) -> tuple[str, ...] | None:
    key = [str(root.resolve()), str(meta.get("id")), repr(meta.get("parts"))]
    try:
        for rec in meta.get("parts") or []:
            base = root / str(rec.get("path"))
            for f in part_files(base) if base.exists() else []:
                st = (base / f if f else base).stat()
                key.append(f"{f}:{st.st_size}:{st.st_mtime_ns}:{st.st_ino}")
    except (OSError, AttributeError, TypeError, ValueError):
        return None
    return tuple(key)


def open_problems(root: str | Path, meta: dict[str, Any]) -> list[str]:
    """The open-level problems of the index's parts (:func:`citygeo.index_parts.check_parts`), and of the
    shapes that must agree: the descriptors (``counts.descriptors`` rows of ``descriptor.dim``), the views
    table (one row per descriptor); each checked once per process while its files stay as they are."""
    root = Path(root)
    key = _stat_key(root, meta)
    if key is not None and key in _OPENED:
        return _OPENED[key]
    sealed = seal_problem(meta)
    problems = check_parts(root, meta) + agreement_problems(meta) + ([sealed] if sealed else [])
    if not problems:
        problems = views_problems(root, meta)
    if key is not None:
        _OPENED[key] = problems
    return problems


def agreement_problems(meta: dict[str, Any]) -> list[str]:
    """Where the recorded parts disagree with ``index.json``'s counts and descriptor (one line each)."""
    from citygeo.index_parts import part

    out = []
    n, dim = meta["counts"]["descriptors"], meta["descriptor"]["dim"]
    desc = part(meta, "database/descriptors.npy")
    shape = desc.get("shape")
    if desc and shape != [n, dim]:
        out.append(f"database/descriptors.npy: shape {shape}, index.json counts {n} descriptors of {dim} values")
    if desc and desc.get("finite") is not True:
        out.append("database/descriptors.npy: holds values that are not finite (NaN or infinite descriptors)")
    if desc and desc.get("dtype") not in ("float32", "float16"):
        out.append(f"database/descriptors.npy: dtype {desc.get('dtype')}, must be float32 or float16")
    views = part(meta, "database/views.parquet")
    if views and views.get("rows") != n:
        out.append(f"database/views.parquet: {views.get('rows')} rows, index.json counts {n} descriptors")
    lacking = sorted(set(VIEW_COLUMNS) - set(views.get("columns") or [])) if views else []
    if lacking:
        out.append(f"database/views.parquet: lacks the columns {', '.join(lacking)}")
    if views and views.get("finite") is not True:
        out.append("database/views.parquet: holds values that are not finite")
    return out


VIEW_COLUMNS = ("x", "y", "yaw_deg", "pitch_deg", "tile_index")
"""The columns of the views table the localizer reads."""


def views_problems(root: Path, meta: dict[str, Any]) -> list[str]:
    """Where the views table's values cannot be the index's: a view outside every tile, or of a tile that is not
    the index's (read whole: a few MB for the largest index)."""
    import pyarrow.parquet as pq

    try:
        t = pq.read_table(root / "database/views.parquet", columns=list(VIEW_COLUMNS))
        tile = t.column("tile_index").to_numpy(zero_copy_only=False)
        xy = np.column_stack([t.column("x").to_numpy(zero_copy_only=False),
                              t.column("y").to_numpy(zero_copy_only=False)]).astype(np.float64)
    except Exception as exc:  # noqa: BLE001 - pyarrow's errors on a damaged table
        return [f"database/views.parquet: unreadable ({type(exc).__name__}: {str(exc)[:100]})"]
    if tile.dtype.kind not in "iu" or len(tile) and (tile.min() < 0 or tile.max() >= len(meta["tiles"])):
        return [f"database/views.parquet: tile_index values outside the index's {len(meta['tiles'])} tiles"]
    x0, y0, x1, y1 = meta["extent"]["bbox"]
    margin = meta.get("margin")
    ok = isinstance(margin, int | float) and not isinstance(margin, bool) and np.isfinite(margin) and margin >= 0
    slack = (float(margin) if ok else 0.0) + float(meta["grid"]["step"])
    if len(xy) and not ((xy[:, 0] >= x0 - slack).all() and (xy[:, 0] <= x1 + slack).all()
                        and (xy[:, 1] >= y0 - slack).all() and (xy[:, 1] <= y1 + slack).all()):
        return ["database/views.parquet: views outside the index's extent"]
    return []


def index_crs(meta: dict[str, Any]) -> Any:
    """The index's CRS (a pyproj CRS)."""
    from pyproj import CRS

    return CRS.from_user_input(meta.get("crs_wkt") or meta["crs"])


class IndexTiles:
    """The tiles of an index: which tile holds a position, and their bundles (opened once each)."""

    def __init__(self, meta: dict[str, Any]) -> None:
        self.meta = meta
        self.root = Path(meta["root"])
        self.tiles = list(meta["tiles"])
        self.names = [t["name"] for t in self.tiles]
        b = np.asarray([t["bounds"] for t in self.tiles], np.float64).reshape(-1, 4)
        self.bounds = b
        self._bundles: dict[str, Bundle] = {}

    @cached_property
    def _closed(self) -> tuple[float, float]:
        return float(self.bounds[:, 2].max()), float(self.bounds[:, 3].max())

    def tile_of(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The tile number (row of ``tiles``) holding each position, -1 outside every tile."""
        x, y = np.atleast_1d(np.asarray(x, np.float64)), np.atleast_1d(np.asarray(y, np.float64))
        out = np.full(len(x), -1, np.int64)
        xmax, ymax = self._closed
        for i, (x0, y0, x1, y1) in enumerate(self.bounds):
            inx = (x >= x0) & ((x < x1) | ((x1 >= xmax) & (x <= x1)))
            iny = (y >= y0) & ((y < y1) | ((y1 >= ymax) & (y <= y1)))
            out[(out < 0) & inx & iny] = i
        return out

    def bundle(self, i: int) -> Bundle:
        """The AOI bundle of tile ``i``."""
        name = self.names[i]
        if name not in self._bundles:
            path = self.root / self.tiles[i]["path"]
            if not (path / AOI_JSON).is_file():
                raise CityGeoError(f"{self.root}: tile {name} is missing ({path}); rebuild the index")
            self._bundles[name] = read_bundle(path)
        return self._bundles[name]


def index_frame(meta: dict[str, Any]) -> dict[str, Any]:
    """The index's frame in the form of a bundle's ``aoi.json`` (for datasets rendered over the index):
    CRS, origin and size of the index's area, its grid and terrain, and ``index`` (its id and folder)."""
    x0, y0, x1, y1 = (float(v) for v in meta["extent"]["bbox"])
    grid = dict(meta["grid"])
    return {"format": "citygeo-aoi", "version": 1, "crs": meta["crs"], "crs_wkt": meta.get("crs_wkt"),
            "origin": [x0, y0], "size": [x1 - x0, y1 - y0], "center": [(x0 + x1) / 2, (y0 + y1) / 2],
            "terrain": meta.get("terrain", "flat"), "preset": meta.get("preset"), "grid": grid, "mesh": None,
            "index": {"id": meta["id"], "root": str(Path(meta["root"]).resolve())}}


def same_index(frame: dict[str, Any], meta: dict[str, Any]) -> bool:
    """Whether a dataset's ``aoi`` frame was rendered over the index ``meta``."""
    return (frame.get("index") or {}).get("id") == meta.get("id")


__all__ = ["INDEX_FORMAT", "INDEX_JSON", "TILES_DIR", "IndexTiles", "agreement_problems", "index_crs", "index_frame",
           "is_index_dir", "open_problems", "read_index", "same_index"]
