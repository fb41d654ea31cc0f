"""Lean images and pose labels for training: view selection, splits, shuffled labels, a torch Dataset.

Views: only valid, rendered views (``valid`` and ``view >= 0``) of one split (``train`` grid poses for
training and tasks A/B, ``test`` mid-points for task C).

Input types: ``edges``, ``faces``, ``depth`` or ``+``-joined stacks such as ``edges+faces`` and
``edges+faces+depth``; each is one input channel, in the order given. Values: edges and faces 0/1,
depth ``v / 65535`` (range relative to the render's ``depth_far``, sky = 1).

Image size: the store's size or an integer reduction of it (``80x60`` from 160x120): edges by max-pooling
(a thin line survives), faces and depth by the block mean.

Reads: :class:`LeanViews` takes a whole batch of indices per ``__getitem__`` (use it with
``DataLoader(..., batch_size=None, sampler=plan)``). With ``cache=True`` every selected view is read once
into memory (uint8 / uint16, so tens of thousands of 160x120 views fit) and batches are gathered from
there. Without, each process (main or loader worker) opens the zarr store itself on first use and keeps a
small LRU of decoded chunks; :func:`batch_plan` with ``chunks`` shuffles blocks of neighbouring chunks so
that every chunk is decoded about once per epoch and worker.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from citygeo.errors import CityGeoError
from render.store import CHANNELS, DEPTH_MAX, IMAGES, LeanDataset
from render.verify import verify_chunks

INPUTS = ("edges", "faces", "depth", "edges+faces", "edges+faces+depth")


def parse_input(input_type: str) -> tuple[str, ...]:
    """``edges+faces`` → ``("edges", "faces")``; a clear error for an unknown channel or a repeat."""
    names = tuple(p.strip() for p in str(input_type).split("+"))
    bad = [n for n in names if n not in CHANNELS]
    if not names or bad or len(set(names)) != len(names):
        raise CityGeoError(f"unknown input type {input_type!r}; use one of {', '.join(INPUTS)} "
                           f"(or another '+'-joined set of {', '.join(CHANNELS)})")
    return names


def store_channels(ds: LeanDataset) -> tuple[str, ...]:
    """The lean image types the store holds (render.json's ``channels`` when it lists them)."""
    import zarr

    try:
        group = zarr.open_group(ds.root / IMAGES, mode="r")
    except Exception as exc:  # noqa: BLE001 - any zarr failure is "no images here"
        raise CityGeoError(f"{ds.root}: cannot open {IMAGES} ({exc})") from exc
    have = tuple(c for c in CHANNELS if c in group)
    listed = ds.meta.get("channels")
    return tuple(c for c in have if c in listed) if listed else have


def check_channels(ds: LeanDataset, input_type: str) -> tuple[str, ...]:
    names = parse_input(input_type)
    have = store_channels(ds)
    missing = [n for n in names if n not in have]
    if missing:
        raise CityGeoError(f"input type {input_type!r} needs {', '.join(repr(m) for m in missing)} images, which "
                           f"the dataset {ds.root} does not have (it has {', '.join(have) or 'none'})")
    return names


def store_size(ds: LeanDataset) -> tuple[int, int]:
    """(width, height) of the stored images."""
    shape = ds.array(store_channels(ds)[0]).shape
    return int(shape[2]), int(shape[1])


def parse_image_size(text: str | Sequence[int] | None) -> tuple[int, int] | None:
    """``"80x60"`` → (80, 60); None keeps the store's size."""
    if text is None or text == "":
        return None
    if not isinstance(text, str):
        w, h = (int(v) for v in text)
        return w, h
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise CityGeoError(f"bad image size {text!r}; use WIDTHxHEIGHT such as 80x60") from None
    return w, h


def reduction_factor(stored: tuple[int, int], wanted: tuple[int, int] | None) -> int:
    if wanted is None or tuple(wanted) == tuple(stored):
        return 1
    (sw, sh), (w, h) = stored, wanted
    if w <= 0 or h <= 0 or sw % w or sh % h or sw // w != sh // h:
        raise CityGeoError(f"image size {w}x{h}: must be the stored {sw}x{sh} divided by one integer "
                           f"(e.g. {sw // 2}x{sh // 2})")
    return sw // w


def select_views(ds: LeanDataset, split: str) -> pd.DataFrame:
    """Valid rendered views of ``split``, sorted by their row in the arrays."""
    p = ds.poses
    if split not in ("train", "test"):
        raise CityGeoError(f"unknown split {split!r}; use train or test")
    mask = (p["split"].astype(str) == split) & p["valid"].astype(bool) & (p["view"] >= 0)
    return p[mask].sort_values("view").reset_index(drop=True)


def validation_mask(n: int, fraction: float, seed: int) -> np.ndarray:
    """A random ``fraction`` of ``n`` views (at least one when fraction > 0 and n > 1), fixed by ``seed``."""
    if not 0 <= fraction < 1:
        raise CityGeoError(f"validation fraction {fraction}: must be in [0, 1)")
    k = min(n - 1, max(1, round(fraction * n))) if fraction > 0 and n > 1 else 0
    mask = np.zeros(n, bool)
    mask[np.random.default_rng(seed).permutation(n)[:k]] = True
    return mask


def shuffled_labels(n: int, seed: int) -> np.ndarray:
    """Task B: view ``i`` gets the pose of view ``perm[i]``; a permutation drawn once from ``seed``."""
    return np.random.default_rng(seed).permutation(n)


def batch_plan(n: int, batch_size: int, seed: int, epoch: int, shuffle: bool = True, drop_last: bool = True,
               chunk_of: np.ndarray | None = None, block_chunks: int = 8) -> list[np.ndarray]:
    """Index batches for one epoch, fixed by (seed, epoch).

    With ``chunk_of`` (each item's store chunk) the order is block-shuffled: chunks are permuted, taken
    ``block_chunks`` at a time, and shuffled within each block, so a batch touches few chunks. The last
    short batch is dropped when ``drop_last`` and there is at least one full batch.
    """
    idx = np.arange(n)
    if shuffle:
        rng = np.random.default_rng([seed, epoch])
        if chunk_of is None:
            idx = rng.permutation(n)
        else:
            chunk_of = np.asarray(chunk_of)
            order = rng.permutation(np.unique(chunk_of))
            parts = []
            for s in range(0, len(order), block_chunks):
                members = np.flatnonzero(np.isin(chunk_of, order[s:s + block_chunks]))
                parts.append(rng.permutation(members))
            idx = np.concatenate(parts) if parts else idx
    batches = [idx[s:s + batch_size] for s in range(0, n, batch_size)]
    if drop_last and len(batches) > 1 and len(batches[-1]) < batch_size:
        batches.pop()
    return batches


def reduce_images(block: np.ndarray, name: str, f: int) -> np.ndarray:
    """Integer reduction of (n, h, w) images: edges max, faces and depth mean (faces → 0..255)."""
    if f == 1:
        return block
    n, h, w = block.shape
    b = block.reshape(n, h // f, f, w // f, f)
    if name == "edges":
        return b.max(axis=(2, 4))
    m = b.mean(axis=(2, 4), dtype=np.float32)
    if name == "faces":
        return np.rint(m * 255).astype(np.uint8)
    return np.rint(m).astype(block.dtype)


def channel_scale(name: str, factor: int) -> float:
    """Multiplier from the stored (or reduced) integer value to the network input."""
    if name == "depth":
        return 1.0 / DEPTH_MAX
    if name == "faces" and factor > 1:
        return 1.0 / 255.0
    return 1.0


@dataclass
class _Spec:
    root: Path
    channels: tuple[str, ...]
    factor: int


class LeanViews:
    """A torch map-style Dataset of lean images and labels, indexed by whole batches.

    ``views`` are rows of the store's arrays, ``labels`` their (n, 6) float32 targets. ``ds[i]`` gives
    one ``(image (C, h, w), label (6,), i)``; ``ds[index_array]`` a batch ``(B, C, h, w)``, ``(B, 6)``,
    ``(B,)`` as torch tensors. Safe in loader workers: nothing open is pickled.
    """

    def __init__(self, ds: LeanDataset, views: np.ndarray, labels: np.ndarray | None, channels: Sequence[str],
                 factor: int = 1, cache: bool = False, lru_chunks: int = 24, progress: bool = False) -> None:
        self.spec = _Spec(Path(ds.root), tuple(channels), int(factor))
        self.views = np.asarray(views, np.int64)
        self.labels = None if labels is None else np.ascontiguousarray(labels, np.float32)
        if self.labels is not None and len(self.labels) != len(self.views):
            raise ValueError("one label per view")
        verify_chunks(ds, self.spec.channels, self.views, decode=False)  # never zarr's blank fill for a lost chunk
        first = ds.array(self.spec.channels[0])
        self.chunk = int(first.chunks[0])
        self.stored_hw = (int(first.shape[1]), int(first.shape[2]))
        self.hw = (self.stored_hw[0] // factor, self.stored_hw[1] // factor)
        self.scales = np.array([channel_scale(c, factor) for c in self.spec.channels], np.float32)
        self.lru_chunks = lru_chunks
        self._pid: int | None = None
        self._arrays: dict[str, Any] = {}
        self._lru: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self.cache: list[np.ndarray] | None = None
        if cache:
            self.cache = self._read_all(progress)

    # -- sizes -------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.views)

    @property
    def in_channels(self) -> int:
        return len(self.spec.channels)

    @property
    def chunk_of(self) -> np.ndarray:
        return self.views // self.chunk

    @staticmethod
    def estimate_bytes(n_views: int, channels: Sequence[str], hw: tuple[int, int]) -> int:
        return int(n_views * hw[0] * hw[1] * sum(2 if c == "depth" else 1 for c in channels))

    # -- reading -----------------------------------------------------------------------------------------
    def _array(self, name: str) -> Any:
        if self._pid != os.getpid():  # first use in this process (e.g. a fresh loader worker)
            import zarr

            self._pid, self._lru = os.getpid(), OrderedDict()
            group = zarr.open_group(self.spec.root / IMAGES, mode="r")
            self._arrays = {c: group[c] for c in self.spec.channels}
        return self._arrays[name]

    def _chunk(self, name: str, c: int) -> np.ndarray:
        key = (name, c)
        hit = self._lru.get(key)
        if hit is not None:
            self._lru.move_to_end(key)
            return hit
        arr = self._array(name)
        block = reduce_images(np.asarray(arr[c * self.chunk:(c + 1) * self.chunk]), name, self.spec.factor)
        self._lru[key] = block
        while len(self._lru) > self.lru_chunks * len(self.spec.channels):
            self._lru.popitem(last=False)
        return block

    def _read_views(self, name: str, views: np.ndarray) -> np.ndarray:
        cid = views // self.chunk
        first = self._chunk(name, int(cid[0]))
        out = np.empty((len(views), *first.shape[1:]), first.dtype)
        for c in np.unique(cid):
            sel = np.flatnonzero(cid == c)
            out[sel] = self._chunk(name, int(c))[views[sel] - c * self.chunk]
        return out

    def _read_all(self, progress: bool) -> list[np.ndarray]:
        out = []
        chunks = np.unique(self.chunk_of)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(chunks) * len(self.spec.channels), desc="caching images", unit="chunk",
                       leave=False, disable=None)
        chunk_of = self.chunk_of
        for name in self.spec.channels:
            parts = []
            arr = self._array(name)
            for c in chunks:
                sel = self.views[chunk_of == c]
                block = np.asarray(arr[c * self.chunk:min((c + 1) * self.chunk, arr.shape[0])])
                parts.append(reduce_images(block[sel - c * self.chunk], name, self.spec.factor))
                if bar is not None:
                    bar.update()
            out.append(np.ascontiguousarray(np.concatenate(parts)) if parts else
                       np.empty((0, *self.hw), np.uint16 if name == "depth" else np.uint8))
        if bar is not None:
            bar.close()
        self._arrays, self._pid = {}, None
        return out

    def images(self, idx: np.ndarray) -> np.ndarray:
        """Float32 network inputs (B, C, h, w) of dataset items ``idx``."""
        idx = np.asarray(idx, np.int64)
        out = np.empty((len(idx), self.in_channels, *self.hw), np.float32)
        for k, name in enumerate(self.spec.channels):
            raw = self.cache[k][idx] if self.cache is not None else self._read_views(name, self.views[idx])
            np.multiply(raw, self.scales[k], out=out[:, k], casting="unsafe")
        return out

    def __getitem__(self, idx: Any) -> tuple[Any, Any, Any]:
        import torch

        single = np.ndim(idx) == 0
        idx = np.atleast_1d(np.asarray(idx, np.int64))
        x = torch.from_numpy(self.images(idx))
        y = torch.from_numpy(self.labels[idx]) if self.labels is not None else torch.zeros(len(idx), 6)
        i = torch.from_numpy(idx)
        return (x[0], y[0], i[0]) if single else (x, y, i)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.update(_pid=None, _arrays={}, _lru=OrderedDict())
        return state


def available_memory() -> int:
    """Bytes of memory available now (Linux), or 4 GiB when unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 4 << 30


def should_cache(mode: str | bool, n_bytes: int) -> bool:
    """``auto``: cache when the images take at most a third of the available memory."""
    if isinstance(mode, bool):
        return mode
    if mode in ("on", "yes", "true"):
        return True
    if mode in ("off", "no", "false"):
        return False
    if mode != "auto":
        raise CityGeoError(f"cache {mode!r}: use auto, on or off")
    return n_bytes <= available_memory() // 3
