"""The dataset store: lean images in a chunked, compressed zarr store beside their poses.

Layout::

    DATASET/images.zarr/   zarr group with arrays ``edges``, ``faces`` (uint8 0/1) and ``depth``
                           (uint16; range = value / 65535 * depth_far), shape (views, h, w),
                           chunked along views, Blosc-LZ4 (byte-shuffled for depth)
    DATASET/poses.parquet  the bundle's poses plus ``view`` (row in the arrays, -1 if not rendered),
                           ``edge_count``, ``sky_top_fraction``, and the updated ``valid`` / ``reason``
    DATASET/render.json    settings, variant, depth_far, views, seconds, views_per_s, peak memory, and a
                           copy of the bundle's aoi.json under ``aoi``

``render.json`` is written last; a folder without it is an unfinished render (resumable), not a dataset.
Its paths (:data:`PATH_KEYS`: ``aoi_dir``, ``poses_file``, ``merged_from``, ``corruption.source``, a tile
mosaic's ``aoi.tiles.index``) are stored relative to the dataset folder, so a dataset moved together with its
AOI bundle (a study folder copied elsewhere) still finds it; :func:`read_render_json` (and
:func:`open_dataset`) gives them back as absolute paths, and older datasets' absolute paths read as they are.

Codec: Blosc-LZ4 compresses the three images of a 160x120 view in about 40 us on one core; Blosc-zstd-3
with bit-shuffle took about 250 us, half of what the trace of the view costs on two cores, for 20% smaller
files; ``depth`` uses 256 KiB Blosc blocks (``DEPTH_BLOCK``). The renderer writes whole chunks itself
(:class:`ChunkWriter`: the array's own codec, a temporary file written in 256 KiB pieces and renamed into
place), so a chunk file is either complete or absent.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.errors import CityGeoError
from citygeo.io import OutputKind, atomic_file, file_mode, read_json, write_json
from citygeo.settings import DEFAULT_FOV_DEG
from render.camera import Camera
from render.store_attrs import DIMS

IMAGES = "images.zarr"
POSES = "poses.parquet"
POSES_GPKG = "poses.gpkg"  # --format gpkg: the pose table as a GeoPackage beside it
RENDER_JSON = "render.json"
STATE_DIR = ".render"
"""An unfinished render's state (render.run)."""
PARTS = ".parts"
DATASETS_JSON = "datasets.json"
"""A distributed job's parts and the index of its datasets (render.distributed)."""
CHANNELS = ("edges", "faces", "depth")
EXTRAS = ("unknown", "labels")
"""Optional arrays of a corrupted dataset (:mod:`render.corrupt`): ``unknown`` (uint8 0/1: pixels to leave out
of a score, e.g. trees) and ``labels`` (a label map of class ids of the label set ``render.json`` names
under ``labels``)."""
DEPTH_DTYPE = np.uint16
DEPTH_MAX = int(np.iinfo(DEPTH_DTYPE).max)
CHUNK_VIEWS = 256
DEPTH_BLOCK = 256 << 10
"""Blosc block of ``depth``: 2.9x smaller than raw instead of 2.5x with Blosc's automatic (small) block, at
the same speed (0.03 ms of CPU per 160x120 view)."""
WRITE_PIECE = 256 << 10
"""Bytes per ``write`` of a chunk file. One multi-megabyte write cost 10 ms of CPU here once dirty pages
piled up (the kernel throttles the writer inside the call), the same bytes in 256 KiB writes 1 ms."""


PATH_KEYS = ("aoi_dir", "poses_file", "merged_from", "corruption.source", "aoi.tiles.index")
"""Keys of render.json holding paths (``a.b``: key ``b`` of table ``a``; a list holds several)."""


def _map_paths(meta: dict[str, Any], fn: Any) -> dict[str, Any]:
    """A copy of ``meta`` with ``fn`` applied to every path of :data:`PATH_KEYS` (None and missing kept)."""
    out = dict(meta)
    for key in PATH_KEYS:
        *tables, last = key.split(".")
        table = out
        for t in tables:  # copy the tables on the way, so ``meta`` is left as it was
            if not isinstance(table.get(t), dict):
                break
            table[t] = dict(table[t])
            table = table[t]
        else:
            v = table.get(last)
            if isinstance(v, str) and v:
                table[last] = fn(v)
            elif isinstance(v, list):
                table[last] = [fn(x) if isinstance(x, str) and x else x for x in v]
    return out


def portable_paths(meta: dict[str, Any], folder: str | Path) -> dict[str, Any]:
    """``meta`` with its paths relative to ``folder`` (POSIX separators; absolute where no relative path
    exists, another drive)."""
    base = Path(folder).resolve()

    def rel(p: str) -> str:
        try:
            return Path(os.path.relpath(Path(p).resolve(), base)).as_posix()
        except ValueError:
            return p
    return _map_paths(meta, rel)


def resolved_paths(meta: dict[str, Any], folder: str | Path) -> dict[str, Any]:
    """``meta`` with its relative paths made absolute against ``folder`` (absolute ones kept as they are)."""
    base = Path(folder).resolve()
    return _map_paths(meta, lambda p: str(p if Path(p).is_absolute() else os.path.normpath(base / p)))


def read_render_json(folder: str | Path, *, missing_ok: bool = False) -> dict[str, Any] | None:
    """The dataset's render.json with absolute paths (None with ``missing_ok`` when it is absent)."""
    meta = read_json(Path(folder) / RENDER_JSON, missing_ok=missing_ok)
    return None if meta is None else resolved_paths(meta, folder)


def write_render_json(folder: str | Path, meta: dict[str, Any]) -> None:
    """Write ``folder/render.json`` (atomically) with its paths relative to ``folder``. A temporary sibling of
    the final folder gives the same relative paths as the final folder (same parent)."""
    write_json(Path(folder) / RENDER_JSON, portable_paths(meta, folder))


def _render_meta(folder: Path) -> dict[str, Any] | None:
    meta = read_json(Path(folder) / RENDER_JSON, missing_ok=True)
    return meta if isinstance(meta, dict) else None


def is_render(folder: Path) -> bool:
    """A dataset folder ``citygeo render`` (or render-merge) made before output markers: its render.json
    (not a corrupted copy's), an unfinished render's state, a distributed job's parts or index."""
    folder = Path(folder)
    meta = _render_meta(folder)
    if meta is not None:
        return "corruption" not in meta
    index = read_json(folder / DATASETS_JSON, missing_ok=True)
    return (folder / STATE_DIR / "state.json").is_file() or (folder / PARTS / "plan.json").is_file() or (
        isinstance(index, dict) and index.get("format") == "citygeo-datasets")


def is_corrupted(folder: Path) -> bool:
    """A dataset folder ``citygeo corrupt`` made before output markers (its render.json names the corruption)."""
    meta = _render_meta(folder)
    return meta is not None and "corruption" in meta


DATASET_KIND = OutputKind("dataset", "a citygeo dataset",
                          (RENDER_JSON, POSES, POSES_GPKG, IMAGES, STATE_DIR, PARTS, DATASETS_JSON), legacy=is_render)
CORRUPT_KIND = OutputKind("corrupt", "a corrupted copy of a dataset", (RENDER_JSON, POSES, POSES_GPKG, IMAGES),
                          legacy=is_corrupted)
"""The output rule's kinds of dataset folders (:mod:`citygeo.io`): a render never replaces a corrupted copy,
nor ``citygeo corrupt`` a render."""


def compressors(name: str | None = None) -> list:
    """The codec of an image array (``depth`` byte-shuffled, the binary images plain LZ4)."""
    import zarr

    if name in (None, "depth"):
        return [zarr.codecs.BloscCodec(cname="lz4", clevel=1, shuffle="shuffle", blocksize=DEPTH_BLOCK)]
    return [zarr.codecs.BloscCodec(cname="lz4", clevel=5, shuffle="noshuffle")]


def create_arrays(root: Path, n_views: int, width: int, height: int, chunk_views: int = CHUNK_VIEWS,
                  overwrite: bool = False) -> Any:  # zarr.Group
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
                           dtype=dtype, compressors=compressors(name), fill_value=0, dimension_names=DIMS)
    return group


SHOWN = 5
"""Damaged chunks named in a message (the count says how many more)."""


def chunk_key(arr: Any, chunk: int) -> str:
    """The store key of chunk ``chunk`` (along views) of a 3D array, relative to the array's folder."""
    ndim = len(arr.shape)
    coords = (int(chunk),) + (0,) * (ndim - 1)
    enc = getattr(arr.metadata, "chunk_key_encoding", None)
    if enc is not None:
        return enc.encode_chunk_key(coords)
    sep = getattr(arr.metadata, "dimension_separator", ".") or "."  # zarr format 2
    return sep.join(map(str, coords))


def damaged_message(root: Path, missing: list[str], corrupt: list[str]) -> str:
    """The one line naming a store's missing and corrupt chunks (``edges/c/3/0/0``)."""
    parts = []
    for what, keys in (("missing", missing), ("corrupt", corrupt)):
        if keys:
            more = f" and {len(keys) - SHOWN} more" if len(keys) > SHOWN else ""
            parts.append(f"{len(keys)} {what} chunk{'s' if len(keys) > 1 else ''} ({', '.join(keys[:SHOWN])}{more})")
    return (f"{Path(root) / IMAGES}: damaged image store: {'; '.join(parts)} holding views this command needs; "
            "render the dataset again")


@dataclass
class LeanDataset:
    """A finished dataset opened for reading; images are read lazily from the zarr store."""

    root: Path
    meta: dict[str, Any]
    poses: Any  # pandas.DataFrame (geometry dropped)

    def array(self, name: str) -> Any:  # zarr.Array
        import zarr

        if name not in CHANNELS + EXTRAS:
            raise CityGeoError(f"unknown lean image type {name!r}; the store has {', '.join(CHANNELS + EXTRAS)}")
        group = zarr.open_group(self.root / IMAGES, mode="r")
        if name not in group:
            raise CityGeoError(f"{self.root}: the store has no {name!r} images")
        return group[name]

    def has(self, name: str) -> bool:
        """Whether the store holds the array ``name``."""
        import zarr

        return name in zarr.open_group(self.root / IMAGES, mode="r")

    def check_present(self, name: str, arr: Any, views: np.ndarray) -> None:
        """Raise :class:`CityGeoError` unless every chunk file of ``arr`` holding one of ``views`` exists
        (the cheap half of :func:`render.verify.verify_chunks`)."""
        if views.size == 0:
            return
        cv, folder = int(arr.chunks[0]), self.root / IMAGES / name
        keys = [chunk_key(arr, c) for c in np.unique(views // cv).tolist()]
        missing = [f"{name}/{k}" for k in keys if not (folder / k).is_file()]
        if missing:
            raise CityGeoError(damaged_message(self.root, missing, []))

    @property
    def depth_far(self) -> float:
        return float(self.meta["depth_far"])

    def read(self, name: str, views: np.ndarray) -> np.ndarray:
        """Images of the given views (any order), reading each touched chunk once; a missing chunk is an
        error (:func:`render.verify.verify_chunks`), never zarr's blank fill value."""
        arr = self.array(name)
        views = np.asarray(views, np.int64)
        self.check_present(name, arr, views)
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
            try:
                block = np.asarray(arr[lo:hi])
            except Exception:  # noqa: BLE001 - Blosc's RuntimeError, zarr's ValueError...: a damaged chunk file
                raise CityGeoError(damaged_message(self.root, [], [f"{name}/{chunk_key(arr, int(lo // chunk))}"])
                                   ) from None
            if block.shape != (hi - lo, *arr.shape[1:]):
                raise CityGeoError(damaged_message(self.root, [], [f"{name}/{chunk_key(arr, int(lo // chunk))}"]))
            out[order[s:e]] = block[sv[s:e] - lo]
        return out


def open_dataset(path: str | Path) -> LeanDataset:
    """Open a finished dataset folder for reading (images lazily from its zarr store).

    Parameters
    ----------
    path : str or Path
        The dataset folder (``citygeo render``, ``render-merge``, ``corrupt``).

    Returns
    -------
    LeanDataset
        ``root``, ``meta`` (its ``render.json``, paths made absolute), ``poses`` (the pose table without its
        geometry) and ``read(channel, views)`` / ``array(channel)`` for the images.

    Raises
    ------
    CityGeoError
        The folder is missing, unfinished (no ``render.json``), or its ``render.json`` or ``poses.parquet`` is
        unreadable.
    """
    import pandas as pd

    root = Path(path)
    if not root.is_dir():
        raise CityGeoError(f"{root}: no such dataset (make one with `citygeo render`)")
    meta_path = root / RENDER_JSON
    if not meta_path.is_file():
        raise CityGeoError(f"{root}: unfinished or not a dataset (no {RENDER_JSON}); "
                           "rerun `citygeo render` to finish it")
    try:
        meta = resolved_paths(json.loads(meta_path.read_text()), root)
    except (OSError, json.JSONDecodeError) as exc:
        raise CityGeoError(f"{meta_path}: unreadable ({exc})") from exc
    try:
        poses = pd.read_parquet(root / POSES)
    except (OSError, ValueError) as exc:  # missing or damaged table (pyarrow's errors are OSError/ValueError)
        raise CityGeoError(f"{root / POSES}: unreadable ({exc}); render the dataset again") from exc
    if "geometry" in poses.columns:
        poses = poses.drop(columns="geometry")
    return LeanDataset(root, meta, poses)


def open_images(dataset: str | Path | LeanDataset) -> Any:
    """A dataset's lean images as an :class:`xarray.Dataset`: depth float32 metres, poses as coordinates.

    Parameters
    ----------
    dataset : str, Path or LeanDataset
        A finished dataset folder (``citygeo render``), or one opened with :func:`open_dataset`.

    Returns
    -------
    xarray.Dataset
        ``edges`` and ``faces`` (uint8 0/1) and ``depth`` (float32 metres, sky = ``depth_far``) on the
        dimensions ``(view, y, x)``, lazily read (dask); the ``view`` coordinate and each view's camera
        (:data:`render.store_attrs.POSE_COORDS`: ``camera_x``, ``camera_y``, ``yaw_deg``, ``heading_deg``, ...)
        as coordinates along ``view``, so ``images.sel(view=3)`` needs no pose-table lookup. A store written
        before the coordinates existed gets them from ``poses.parquet`` in memory.

    Raises
    ------
    CityGeoError
        ``dataset`` is not a finished dataset (see :func:`open_dataset`).
    """
    import xarray as xr

    from render.store_attrs import POSE_COORDS

    ds = dataset if isinstance(dataset, LeanDataset) else open_dataset(dataset)
    images = xr.open_zarr(ds.root / IMAGES)
    if "view" not in images.coords:
        n = images.sizes["view"]
        rows = ds.poses[ds.poses["view"] >= 0].set_index("view").sort_index()
        coords: dict[str, Any] = {"view": np.arange(n)}
        if len(rows) == n:
            coords.update({name: ("view", rows[col].to_numpy()) for name, (col, *_) in POSE_COORDS.items()
                           if col in rows.columns})
        images = images.assign_coords(coords)
    if "depth" in images:
        depth = images["depth"]
        images["depth"] = depth.astype(np.float32).assign_attrs(depth.attrs)
        images["depth"].encoding = depth.encoding
    return images


def dataset_camera(ds: LeanDataset) -> Camera:
    """The camera a dataset was rendered with (``render.json``: ``width``, ``height``, ``fov_deg``).

    Parameters
    ----------
    ds : LeanDataset
        An opened dataset (:func:`open_dataset`).

    Returns
    -------
    Camera
        Its image size and horizontal field of view (the default field of view where an older dataset names none).

    Raises
    ------
    CityGeoError
        ``render.json`` holds no valid camera.
    """
    meta = ds.meta
    try:
        return Camera(int(meta["width"]), int(meta["height"]), float(meta.get("fov_deg", DEFAULT_FOV_DEG)))
    except (KeyError, TypeError, ValueError) as exc:
        raise CityGeoError(f"{ds.root / RENDER_JSON}: no valid camera ({type(exc).__name__}: {exc})") from None


class ChunkWriter:
    """Writes whole chunks of the image arrays of ``root/images.zarr``.

    Each chunk is encoded with the array's own codecs (read from its zarr metadata), padded to the full
    chunk shape at the end of the array as zarr does, written to a temporary file and renamed into place:
    a killed writer leaves either the old chunk or the new one, never half of one. Arrays whose metadata
    is not the plain ``bytes`` + ``blosc`` layout are written through zarr instead.
    """

    def __init__(self, root: Path) -> None:
        import zarr

        self.root = Path(root)
        self.group = zarr.open_group(self.root / IMAGES, mode="r+")
        self._direct: dict[str, tuple[Any, Any, Path]] = {}
        self._arrays: dict[str, Any] = {}  # opened once: each zarr lookup is a round trip through its event loop
        self._made: set[Path] = set()  # chunk folders known to exist
        self._mode = file_mode()  # read once: the umask costs two system calls per chunk otherwise
        for name in CHANNELS:
            if name in self.group:
                arr = self._arrays[name] = self.group[name]
                enc = _direct_encoder(arr)
                if enc is not None:
                    self._direct[name] = (arr, enc, self.root / IMAGES / name)

    def chunk_views(self, name: str = "edges") -> int:
        return int(self.group[name].chunks[0])

    def write(self, name: str, chunk: int, data: np.ndarray) -> None:
        """Write chunk ``chunk`` of array ``name``: ``data`` holds its views (all of them)."""
        arr = self._arrays[name] if name in self._arrays else self.group[name]
        cv, n = arr.chunks[0], arr.shape[0]
        lo = chunk * cv
        rows = min(cv, n - lo)
        data = np.ascontiguousarray(data, dtype=arr.dtype)
        if data.shape != (rows, *arr.shape[1:]):
            raise ValueError(f"{name} chunk {chunk}: got {data.shape}, expected {(rows, *arr.shape[1:])}")
        if name not in self._direct:
            arr[lo:lo + rows] = data
            return
        _, (key_of, encode), folder = self._direct[name]
        if rows < cv:
            full = np.zeros((cv, *arr.shape[1:]), arr.dtype)
            full[:rows] = data
            data = full
        path = folder / key_of(chunk)
        if path.parent not in self._made:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._made.add(path.parent)
        with atomic_file(path, "wb", buffering=0, file_mode=self._mode) as f:
            _write_pieces(f, encode(data))


def _write_pieces(f: Any, data: Any, piece: int = WRITE_PIECE) -> None:
    """Write a buffer in ``piece``-byte writes (see ``WRITE_PIECE``)."""
    view = memoryview(data).cast("B")
    lo = 0
    while lo < len(view):
        lo += f.write(view[lo:lo + piece])  # a raw file may write less than asked


def _direct_encoder(arr: Any) -> tuple[Any, Any] | None:
    """(chunk index -> relative key, encode(ndarray) -> bytes) for a bytes+blosc array, else None."""
    try:
        from numcodecs import Blosc
        from zarr.codecs import BloscCodec, BytesCodec
        from zarr.core.chunk_key_encodings import DefaultChunkKeyEncoding

        meta = arr.metadata
        codecs = tuple(meta.codecs)
        if (arr.metadata.zarr_format != 3 or len(codecs) != 2 or not isinstance(codecs[0], BytesCodec)
                or not isinstance(codecs[1], BloscCodec) or not isinstance(meta.chunk_key_encoding,
                                                                               DefaultChunkKeyEncoding)
                or meta.chunk_key_encoding.separator != "/" or arr.dtype.itemsize > 1
                and str(codecs[0].endian.value) != "little"):
            return None
        b = codecs[1]
        shuffle = {"noshuffle": Blosc.NOSHUFFLE, "shuffle": Blosc.SHUFFLE, "bitshuffle": Blosc.BITSHUFFLE}
        blosc = Blosc(cname=b.cname.value, clevel=b.clevel, shuffle=shuffle[b.shuffle.value],
                      blocksize=b.blocksize, typesize=b.typesize)
        ndim = len(arr.shape)
        enc = meta.chunk_key_encoding

        def key_of(chunk: int) -> str:
            return enc.encode_chunk_key((chunk,) + (0,) * (ndim - 1))

        def encode(data: np.ndarray) -> bytes:
            return bytes(blosc.encode(data))

        return key_of, encode
    except Exception:  # noqa: BLE001 - any surprise in zarr's internals: use zarr's own writes
        return None
