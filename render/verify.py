"""Check that a dataset's image store holds every chunk its valid views need, whole and decodable.

zarr returns a missing chunk as its fill value: a deleted chunk file would read as blank images and a
training would run on them without a word. So every reader that trains or evaluates on a dataset first
calls :func:`verify_chunks` for the views it will read: each chunk of each channel must exist and decode;
missing and corrupt chunks are reported by name (``edges/c/3/0/0``) in one :class:`CityGeoError`.

A chunk holding a valid view is never all fill value (a valid view has edges, and the sky's depth is the
far value, not 0), so zarr's habit of not writing all-fill chunks never makes a real dataset look damaged.
Decoding costs about 10 ms per 256-view chunk of 160x120 images on one core, a small share of any
training or evaluation that reads the same chunks.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.errors import CityGeoError
from render.store import IMAGES, LeanDataset

SHOWN = 5
"""Damaged chunks named in the message (the count says how many more)."""


def valid_views(ds: LeanDataset) -> np.ndarray:
    """Rows in the arrays of every valid rendered view (both splits)."""
    p = ds.poses
    return p["view"].to_numpy()[p["valid"].to_numpy(bool) & (p["view"].to_numpy() >= 0)]


def chunk_key(arr: Any, chunk: int) -> str:
    """The store key of chunk ``chunk`` (along views) of a 3D array, relative to the array's folder."""
    ndim = len(arr.shape)
    coords = (int(chunk),) + (0,) * (ndim - 1)
    enc = getattr(arr.metadata, "chunk_key_encoding", None)
    if enc is not None:
        return enc.encode_chunk_key(coords)
    sep = getattr(arr.metadata, "dimension_separator", ".") or "."  # zarr format 2
    return sep.join(map(str, coords))


def verify_chunks(ds: LeanDataset, channels: Iterable[str], views: np.ndarray, decode: bool = True) -> int:
    """Raise :class:`CityGeoError` unless every chunk of ``channels`` holding one of ``views`` exists (and,
    with ``decode``, decodes to the array's chunk shape). Returns the number of chunks checked."""
    views = np.asarray(views, np.int64)
    if views.size == 0:
        return 0
    missing: list[str] = []
    corrupt: list[str] = []
    checked = 0
    for name in channels:
        arr = ds.array(name)
        n, cv = int(arr.shape[0]), int(arr.chunks[0])
        if views.min() < 0 or views.max() >= n:
            raise CityGeoError(f"{ds.root}: poses.parquet names view {int(views.max())}, but {IMAGES}/{name} "
                               f"holds {n} views; render the dataset again")
        folder = Path(ds.root) / IMAGES / name
        for c in np.unique(views // cv).tolist():
            key = chunk_key(arr, c)
            checked += 1
            if not (folder / key).is_file():
                missing.append(f"{name}/{key}")
                continue
            if decode:
                lo, hi = c * cv, min(n, (c + 1) * cv)
                try:
                    block = arr[lo:hi]
                    if block.shape != (hi - lo, *arr.shape[1:]):
                        raise ValueError(f"decoded shape {block.shape}")
                except Exception:  # noqa: BLE001 - Blosc's RuntimeError, zarr's ValueError...: a damaged file
                    corrupt.append(f"{name}/{key}")
    if missing or corrupt:
        parts = []
        for what, keys in (("missing", missing), ("corrupt", corrupt)):
            if keys:
                more = f" and {len(keys) - SHOWN} more" if len(keys) > SHOWN else ""
                parts.append(f"{len(keys)} {what} chunk{'s' if len(keys) > 1 else ''} ({', '.join(keys[:SHOWN])}"
                             f"{more})")
        raise CityGeoError(f"{ds.root / IMAGES}: damaged image store: {'; '.join(parts)} holding views this "
                           "command needs; render the dataset again")
    return checked
