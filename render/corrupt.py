"""``citygeo corrupt``: degrade lean images as a segmentation of a real photograph would degrade them.

Per view, in this order (all deterministic for a seed; a dataset's view ``v`` draws from
``numpy.random.default_rng([seed, v])``, so the result does not depend on chunking or batch size):

1. **occluders** ``K``: ``K`` axis-aligned rectangles (a parked car, a person, a bin) in the lower half of
   the image: width uniform in [10, 35] % of the image width, height uniform in [20, 50] % of its height,
   placed uniformly with the whole rectangle below the middle row. Inside a rectangle faces and edges are
   cleared (the occluder is not a building and hides what is behind it) and the depth is set to
   ``OCCLUDER_DEPTH_M`` (3 m); the rectangle's outline (its border pixels) is drawn as edges.
2. **edge drop** ``P``: every edge pixel is removed with probability ``P`` (holes in the boundaries).
3. **edge add** ``P``: every non-edge pixel becomes an edge pixel with probability ``P`` (spurious
   boundaries, noise).

:func:`corrupt_batch` is the numpy function on (n, h, w) image batches of any numeric dtype (edges > 0 is
an edge; the training augmentation of :mod:`learn.augment` uses it on network inputs);
:func:`corrupt_dataset` writes a corrupted copy of a dataset folder (images re-encoded, ``poses.parquet`` copied,
``render.json`` with a ``corruption`` entry), built in a temporary folder and moved into place whole.
"""

from __future__ import annotations

import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.errors import CityGeoError
from citygeo.io import atomic_dir
from render.store import (
    CHANNELS,
    DEPTH_MAX,
    IMAGES,
    POSES,
    RENDER_JSON,
    create_arrays,
    open_dataset,
    write_render_json,
)
from render.store_attrs import describe_store

OCCLUDER_DEPTH_M = 3.0
OCCLUDER_W = (0.10, 0.35)
OCCLUDER_H = (0.20, 0.50)


@dataclass(frozen=True)
class Corruption:
    """How much to degrade: edge-drop and edge-add probabilities, number of occluders."""

    edge_drop: float = 0.0
    edge_add: float = 0.0
    occluders: int = 0

    def __post_init__(self) -> None:
        for name in ("edge_drop", "edge_add"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= float(v) <= 1.0):
                raise CityGeoError(f"{name.replace('_', '-')} {v}: must be a probability in [0, 1]")
        if not (isinstance(self.occluders, int | np.integer) and 0 <= int(self.occluders) <= 100):
            raise CityGeoError(f"occluders {self.occluders}: must be a whole number in 0..100")

    @property
    def identity(self) -> bool:
        return self.edge_drop == 0 and self.edge_add == 0 and self.occluders == 0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _one(e: np.ndarray, f: np.ndarray | None, d: np.ndarray | None, spec: Corruption, rng: np.random.Generator,
         edge_value: Any, depth_value: Any) -> None:
    """Corrupt one view's (h, w) images in place."""
    h, w = e.shape
    for _ in range(int(spec.occluders)):
        ww = max(2, int(round(rng.uniform(*OCCLUDER_W) * w)))
        hh = max(2, int(round(rng.uniform(*OCCLUDER_H) * h)))
        hh = min(hh, h - h // 2)
        x0 = int(rng.integers(0, max(1, w - ww + 1)))
        y0 = int(rng.integers(h // 2, max(h // 2 + 1, h - hh + 1)))
        x1, y1 = min(w, x0 + ww), min(h, y0 + hh)
        e[y0:y1, x0:x1] = 0
        if f is not None:
            f[y0:y1, x0:x1] = 0
        if d is not None and depth_value is not None:
            d[y0:y1, x0:x1] = depth_value
        e[y0, x0:x1] = edge_value
        e[y1 - 1, x0:x1] = edge_value
        e[y0:y1, x0] = edge_value
        e[y0:y1, x1 - 1] = edge_value
    is_edge = e > 0
    if spec.edge_drop > 0:
        drop = is_edge & (rng.random(e.shape) < spec.edge_drop)
        e[drop] = 0
    if spec.edge_add > 0:
        add = ~is_edge & (rng.random(e.shape) < spec.edge_add)
        e[add] = edge_value


def corrupt_batch(edges: np.ndarray, faces: np.ndarray | None, depth: np.ndarray | None, spec: Corruption,
                  rngs: np.random.Generator | list[np.random.Generator], *, edge_value: Any = 1,
                  depth_value: Any = None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Corrupted copies of (n, h, w) ``edges``, ``faces`` and ``depth`` (either may be None).

    ``rngs``: one generator for the whole batch, or one per view. ``edge_value`` is what an edge pixel holds
    (1 for the stored images and network inputs); ``depth_value`` the depth inside an occluder (None: leave
    the depth alone).
    """
    e = np.array(edges, copy=True)
    f = None if faces is None else np.array(faces, copy=True)
    d = None if depth is None else np.array(depth, copy=True)
    if e.ndim != 3:
        raise ValueError(f"images of shape {e.shape}: expected (n, h, w)")
    per_view = isinstance(rngs, list | tuple)
    if per_view and len(rngs) != len(e):
        raise ValueError("one generator per view")
    if spec.identity:
        return e, f, d
    for i in range(len(e)):
        rng = rngs[i] if per_view else rngs
        _one(e[i], None if f is None else f[i], None if d is None else d[i], spec, rng, edge_value, depth_value)
    return e, f, d


def view_rngs(seed: int, views: np.ndarray) -> list[np.random.Generator]:
    """The generators of dataset views ``views`` (see the module doc)."""
    return [np.random.default_rng([int(seed), int(v)]) for v in views]


def corrupt_dataset(dataset: str | Path, out: str | Path, spec: Corruption, seed: int = 0, progress: bool = True
                    ) -> dict[str, Any]:
    """Write a copy of a dataset with its lean images degraded as a real photo's segmentation would be.

    Parameters
    ----------
    dataset : str or Path
        The dataset folder to read (``citygeo render``).
    out : str or Path
        The corrupted copy to write (not the input; built aside and moved into place).
    spec : Corruption
        Edge pixels dropped and added (probabilities) and occluder rectangles per view.
    seed : int
        The random seed (each view's noise depends on the seed and its view index only).
    progress : bool
        Show a progress bar (it switches itself off where stderr is not a terminal).

    Returns
    -------
    dict
        The copy's ``render.json``: the input's, with ``corruption`` (the spec, seed and source).

    Raises
    ------
    CityGeoError
        ``out`` is the input or a folder that is not a dataset, the input has no edges images, or a bad spec.
    """
    import zarr
    from tqdm import tqdm

    ds = open_dataset(dataset)
    out = Path(out)
    if out.resolve() == ds.root.resolve():
        raise CityGeoError(f"{out}: is the input dataset; write the corrupted copy to another folder")
    if out.exists() and not (out / RENDER_JSON).is_file() and (not out.is_dir() or any(out.iterdir())):
        raise CityGeoError(f"{out}: exists and is not a citygeo dataset; choose a new output folder")
    src = zarr.open_group(ds.root / IMAGES, mode="r")
    names = [c for c in CHANNELS if c in src]
    if "edges" not in names:
        raise CityGeoError(f"{ds.root}: the dataset has no edges images to corrupt")
    first = src["edges"]
    n, h, w = first.shape
    chunk = int(first.chunks[0])
    depth_value = None
    if "depth" in names:
        far = float(ds.meta.get("depth_far", 500.0))
        depth_value = np.uint16(min(DEPTH_MAX, round(OCCLUDER_DEPTH_M / far * DEPTH_MAX)))
    bar = tqdm(total=n, desc="corrupt", unit="view", leave=False, disable=None if progress else True)
    with atomic_dir(out) as tmp:
        group = create_arrays(tmp, n, w, h, chunk_views=chunk, overwrite=True)
        for name in CHANNELS:
            if name not in names:
                del group[name]
        for lo in range(0, n, chunk):
            hi = min(n, lo + chunk)
            block = {c: np.asarray(src[c][lo:hi]) for c in names}
            e, f, d = corrupt_batch(block["edges"], block.get("faces"), block.get("depth"), spec,
                                    view_rngs(seed, np.arange(lo, hi)), depth_value=depth_value)
            group["edges"][lo:hi] = e
            if f is not None:
                group["faces"][lo:hi] = f
            if d is not None:
                group["depth"][lo:hi] = d
            bar.update(hi - lo)
        shutil.copyfile(ds.root / POSES, tmp / POSES)
        describe_store(tmp, float(ds.meta.get("depth_far", 500.0)))
        meta = dict(ds.meta)
        meta["corruption"] = {**spec.as_dict(), "seed": int(seed), "source": str(ds.root.resolve()),
                              "occluder_depth_m": OCCLUDER_DEPTH_M, "source_corruption": ds.meta.get("corruption")}
        write_render_json(tmp, meta)
    bar.close()
    return meta
