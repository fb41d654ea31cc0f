"""Check that a dataset's image store holds every chunk its valid views need, whole and decodable.

zarr returns a missing chunk as its fill value: a deleted chunk file would read as blank images and a
training would run on them without a word. So every consumer of a store checks it first: the readers that
train, evaluate, retrieve or locate call :func:`verify_chunks` for the views they will read (each chunk of
each channel must exist and decode; missing and corrupt chunks are reported by name, ``edges/c/3/0/0``, in
one :class:`CityGeoError`); :meth:`render.store.LeanDataset.read` and :class:`learn.data.LeanViews` check
that the chunks they read exist (:func:`verify_chunks` with ``decode=False``: one ``stat`` per chunk); and
the commands that copy a store (``corrupt``, ``render-merge``) read each chunk whole with
:func:`read_chunk`, so they never write a chunk they did not read.

A chunk holding a valid view is never all fill value (a valid view has edges, and the sky's depth is the
far value, not 0), so zarr's habit of not writing all-fill chunks never makes a real dataset look damaged.
Decoding costs about 10 ms per 256-view chunk of 160x120 images on one core, a small share of any
training or evaluation that reads the same chunks.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from citygeo.errors import CityGeoError
from render.store import IMAGES, LeanDataset, chunk_key, damaged_message


def valid_views(ds: LeanDataset) -> np.ndarray:
    """Rows in the arrays of every valid rendered view (both splits)."""
    p = ds.poses
    return p["view"].to_numpy()[p["valid"].to_numpy(bool) & (p["view"].to_numpy() >= 0)]


def rendered_views(ds: LeanDataset) -> np.ndarray:
    """Rows in the arrays of every rendered view, valid or not (what a copy of the store reads)."""
    v = ds.poses["view"].to_numpy()
    return np.unique(v[v >= 0])


def read_chunk(ds: LeanDataset, name: str, chunk: int) -> np.ndarray:
    """Chunk ``chunk`` (along views) of array ``name``, read whole: a missing or undecodable chunk file is one
    :class:`CityGeoError` naming it (zarr would return its fill value for a missing one)."""
    arr = ds.array(name)
    n, cv = int(arr.shape[0]), int(arr.chunks[0])
    lo, hi = chunk * cv, min(n, (chunk + 1) * cv)
    key = chunk_key(arr, chunk)
    where = f"{ds.root / IMAGES}: damaged image store: {name}/{key}"
    if not (Path(ds.root) / IMAGES / name / key).is_file():
        raise CityGeoError(f"{where} is missing; render the dataset again")
    try:
        block = np.asarray(arr[lo:hi])
    except Exception:  # noqa: BLE001 - Blosc's RuntimeError, zarr's ValueError...: a damaged file
        raise CityGeoError(f"{where} does not decode; render the dataset again") from None
    if block.shape != (hi - lo, *arr.shape[1:]):
        raise CityGeoError(f"{where} decodes to shape {block.shape}; render the dataset again")
    return block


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
        raise CityGeoError(damaged_message(ds.root, missing, corrupt))
    return checked
