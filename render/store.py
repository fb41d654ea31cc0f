"""The dataset store: lean images in a chunked, compressed zarr store beside their poses.

Layout::

    DATASET/images.zarr/   zarr group with arrays ``edges``, ``faces`` (uint8 0/1) and ``depth``
                           (uint16; range = value / 65535 * depth_far), shape (views, h, w),
                           chunked along views, Blosc-zstd with bit-shuffle
    DATASET/poses.parquet  the bundle's poses plus ``view`` (row in the arrays, -1 if not rendered),
                           ``edge_count``, ``sky_top_fraction``, and the updated ``valid`` / ``reason``
    DATASET/render.json    settings, variant, depth_far, views, seconds, views_per_s, peak memory, and a
                           copy of the bundle's aoi.json under ``aoi``

``render.json`` is written last; a folder without it is an unfinished render (resumable), not a dataset.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.errors import CityGeoError

IMAGES = "images.zarr"
POSES = "poses.parquet"
RENDER_JSON = "render.json"
CHANNELS = ("edges", "faces", "depth")
DEPTH_DTYPE = np.uint16
DEPTH_MAX = int(np.iinfo(DEPTH_DTYPE).max)
CHUNK_VIEWS = 256


def compressors() -> list:
    import zarr

    return [zarr.codecs.BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")]


def create_arrays(root: Path, n_views: int, width: int, height: int, chunk_views: int = CHUNK_VIEWS,
                  overwrite: bool = False):  # -> zarr.Group
    """Create (or open, when resuming) the three image arrays."""
    import zarr

    group = zarr.open_group(root / IMAGES, mode="w" if overwrite else "a")
    for name in CHANNELS:
        dtype = DEPTH_DTYPE if name == "depth" else np.uint8
        if name in group:
            arr = group[name]
            if arr.shape != (n_views, height, width) or arr.dtype != dtype:
                raise CityGeoError(f"{root / IMAGES}/{name}: existing array has shape {arr.shape} "
                                   f"{arr.dtype}, expected {(n_views, height, width)} {np.dtype(dtype)}; "
                                   "render into a new folder or remove the old one")
            continue
        group.create_array(name, shape=(n_views, height, width), chunks=(chunk_views, height, width),
                           dtype=dtype, compressors=compressors(), fill_value=0)
    return group


@dataclass
class LeanDataset:
    """A finished dataset opened for reading; images are read lazily from the zarr store."""

    root: Path
    meta: dict[str, Any]
    poses: Any  # pandas.DataFrame (geometry dropped)

    def array(self, name: str):  # -> zarr.Array
        import zarr

        if name not in CHANNELS:
            raise CityGeoError(f"unknown lean image type {name!r}; the store has {', '.join(CHANNELS)}")
        group = zarr.open_group(self.root / IMAGES, mode="r")
        if name not in group:
            raise CityGeoError(f"{self.root}: the store has no {name!r} images")
        return group[name]

    @property
    def depth_far(self) -> float:
        return float(self.meta["depth_far"])

    def read(self, name: str, views: np.ndarray) -> np.ndarray:
        """Images of the given views (any order), reading each touched chunk once."""
        arr = self.array(name)
        views = np.asarray(views, np.int64)
        out = np.empty((len(views), *arr.shape[1:]), arr.dtype)
        if len(views) == 0:
            return out
        chunk = arr.chunks[0]
        order = np.argsort(views, kind="stable")
        sv = views[order]
        cids = sv // chunk
        starts = np.flatnonzero(np.r_[True, cids[1:] != cids[:-1]])
        ends = np.r_[starts[1:], len(sv)]
        for s, e in zip(starts, ends, strict=True):
            lo, hi = int(sv[s]), int(sv[e - 1]) + 1
            block = arr[lo:hi]
            out[order[s:e]] = block[sv[s:e] - lo]
        return out


def open_dataset(path: str | Path) -> LeanDataset:
    """Open a finished dataset folder, with a clear error if it is missing or unfinished."""
    import pandas as pd

    root = Path(path)
    if not root.is_dir():
        raise CityGeoError(f"{root}: no such dataset (make one with `citygeo render`)")
    meta_path = root / RENDER_JSON
    if not meta_path.is_file():
        raise CityGeoError(f"{root}: unfinished or not a dataset (no {RENDER_JSON}); "
                           "rerun `citygeo render` to finish it")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CityGeoError(f"{meta_path}: unreadable ({exc})") from exc
    poses = pd.read_parquet(root / POSES)
    if "geometry" in poses.columns:
        poses = poses.drop(columns="geometry")
    return LeanDataset(root, meta, poses)
