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

The photo-like steps (:mod:`render.degrade`) come first, from a second generator per view
(``default_rng([seed, v, 1])``, so the three above give what they gave before):

0. **distortion** ``K``: radial distortion with ``k1`` uniform in ``[-K, K]`` per view (the view's ``k1`` is
   kept in ``poses.parquet``); pixels whose ray left the rendered view are unknown. Then **trees** ``T``
   (that many trees, unknown), **windows** ``W`` (with probability ``W`` a view's facades get window-grid
   clutter) and **vertical-drop** ``V`` (each vertical edge run is removed with probability ``V``).

``--label-set S`` also writes a label map (``labels``, class ids of ``S``; :mod:`render.label_sets`): faces
are building, sky (depth at the far value, not a face) sky, the rest ground, trees vegetation and occluders
cars (both unknown). Where any pixel is unknown an ``unknown`` array is written (uint8 0/1). Recipes
(:data:`RECIPES`, ``--recipe``) name settings: ``photo-like`` is distortion 0.1, 2 trees, windows 1,
vertical-drop 0.3, one occluder, edge-drop 0.1, edge-add 0.002; its camera half (roll ±5°, field of view
50-75°, height ±0.5 m) is drawn by ``citygeo queries --recipe photo-like`` and rendered by ``render --poses``.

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
from citygeo.geoparquet import write_geoparquet
from citygeo.io import check_output_dir, output_dir
from citygeo.settings import DEFAULT_FOV_DEG
from render import degrade
from render.label_sets import BUILDING, GROUND, ROLES, SKY, UNKNOWN, WRITE_KINDS, encode_roles, label_set
from render.store import (
    CHANNELS,
    CORRUPT_KIND,
    DEPTH_MAX,
    IMAGES,
    POSES,
    ChunkWriter,
    compressors,
    create_arrays,
    dataset_camera,
    open_dataset,
    write_render_json,
)
from render.store_attrs import DIMS, describe_store
from render.verify import read_chunk, verify_chunks

OCCLUDER_DEPTH_M = 3.0
MAX_OCCLUDERS = 100
OCCLUDER_W = (0.10, 0.35)
OCCLUDER_H = (0.20, 0.50)


RECIPES: dict[str, dict[str, Any]] = {
    "photo-like": {"distortion": 0.1, "trees": 2, "windows": 1.0, "vertical_drop": 0.3, "occluders": 1,
                   "edge_drop": 0.1, "edge_add": 0.002},
}
"""Named corruption settings (``citygeo corrupt --recipe``); flags given beside a recipe override it."""
MAX_DISTORTION = 0.3


@dataclass(frozen=True)
class Corruption:
    """How much to degrade: edge-drop and edge-add probabilities, number of occluders, and the photo-like
    steps (largest ``|k1|``, trees, window probability, vertical-edge drop probability)."""

    edge_drop: float = 0.0
    edge_add: float = 0.0
    occluders: int = 0
    distortion: float = 0.0
    trees: int = 0
    windows: float = 0.0
    vertical_drop: float = 0.0

    def __post_init__(self) -> None:
        for name in ("edge_drop", "edge_add", "windows", "vertical_drop"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= float(v) <= 1.0):
                raise CityGeoError(f"{name.replace('_', '-')} {v}: must be a probability in [0, 1]")
        if not (isinstance(self.occluders, int | np.integer) and 0 <= int(self.occluders) <= MAX_OCCLUDERS):
            raise CityGeoError(f"occluders {self.occluders}: must be a whole number in 0..{MAX_OCCLUDERS}")
        if not (isinstance(self.trees, int | np.integer) and 0 <= int(self.trees) <= 100):
            raise CityGeoError(f"trees {self.trees}: must be a whole number in 0..100")
        if not (isinstance(self.distortion, int | float) and 0.0 <= float(self.distortion) <= MAX_DISTORTION):
            raise CityGeoError(f"distortion {self.distortion}: the largest |k1|, in [0, {MAX_DISTORTION}]")

    @property
    def identity(self) -> bool:
        return all(getattr(self, k) == 0 for k in self.__dataclass_fields__)

    @property
    def photo_steps(self) -> bool:
        return any(getattr(self, k) for k in ("distortion", "trees", "windows", "vertical_drop"))

    @classmethod
    def recipe(cls, name: str | None, **overrides: Any) -> Corruption:
        """The settings of recipe ``name`` (None: none), with the ``overrides`` that are not None."""
        if name is not None and name not in RECIPES:
            raise CityGeoError(f"--recipe {name!r}: use {', '.join(RECIPES)}")
        base = dict(RECIPES[name]) if name else {}
        return cls(**{**base, **{k: v for k, v in overrides.items() if v is not None}})

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


KIND_TREE, KIND_CAR = WRITE_KINDS.index("tree"), WRITE_KINDS.index("car")


def _one(e: np.ndarray, f: np.ndarray | None, d: np.ndarray | None, spec: Corruption, rng: np.random.Generator,
         edge_value: Any, depth_value: Any, kinds: np.ndarray | None = None) -> None:
    """Corrupt one view's (h, w) images in place (occluders, edge drop, edge add); ``kinds`` marks the
    occluders' pixels as cars."""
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
        if kinds is not None:
            kinds[y0:y1, x0:x1] = KIND_CAR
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


@dataclass
class Corrupted:
    """Corrupted (n, h, w) images, the unknown pixels and pixel kinds (:data:`render.label_sets.WRITE_KINDS`
    index, 0 where nothing was drawn), and each view's ``k1``."""

    edges: np.ndarray
    faces: np.ndarray | None
    depth: np.ndarray | None
    unknown: np.ndarray
    kinds: np.ndarray
    k1: np.ndarray


def corrupt_views(edges: np.ndarray, faces: np.ndarray | None, depth: np.ndarray | None, spec: Corruption,
                  seed: int, views: np.ndarray, *, fov_deg: float = DEFAULT_FOV_DEG, edge_value: Any = 1,
                  depth_value: Any = None, tree_depth: Any = None) -> Corrupted:
    """Every step of the module doc on (n, h, w) images of dataset views ``views`` (the generators of
    :func:`view_rngs` and :func:`photo_rngs`); ``fov_deg``: the views' horizontal field of view (for the
    distortion)."""
    e = np.array(edges, copy=True)
    f = None if faces is None else np.array(faces, copy=True)
    d = None if depth is None else np.array(depth, copy=True)
    n = len(e)
    unknown = np.zeros(e.shape, np.uint8)
    kinds = np.zeros(e.shape, np.uint8)
    k1 = np.zeros(n)
    first, second = view_rngs(seed, views), photo_rngs(seed, views)
    for i in range(n):
        r2 = second[i]
        if spec.distortion > 0:
            k1[i] = r2.uniform(-spec.distortion, spec.distortion)
            imgs, outside = degrade.distort([e[i], None if f is None else f[i], None if d is None else d[i]],
                                            fov_deg, float(k1[i]))
            e[i] = imgs[0]
            if f is not None:
                f[i] = imgs[1]
            if d is not None:
                d[i] = imgs[2]
            e[i][outside] = 0
            if f is not None:
                f[i][outside] = 0
            unknown[i][outside] = 1
        for _ in range(int(spec.trees)):
            degrade.add_tree(e[i], None if f is None else f[i], None if d is None else d[i], unknown[i], kinds[i],
                             r2, edge_value, tree_depth, KIND_TREE)
        if spec.windows > 0 and f is not None and r2.random() < spec.windows:
            degrade.add_windows(e[i], f[i], r2, edge_value)
        if spec.vertical_drop > 0:
            degrade.drop_vertical(e[i], spec.vertical_drop, r2)
        _one(e[i], None if f is None else f[i], None if d is None else d[i], spec, first[i], edge_value, depth_value,
             kinds[i])
    return Corrupted(e, f, d, unknown, kinds, k1)


def corrupt_batch(edges: np.ndarray, faces: np.ndarray | None, depth: np.ndarray | None, spec: Corruption,
                  rngs: np.random.Generator | list[np.random.Generator], *, edge_value: Any = 1,
                  depth_value: Any = None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Corrupted copies of (n, h, w) ``edges``, ``faces`` and ``depth`` (either may be None): occluders, edge
    drop and edge add (the training augmentation's steps; the photo-like ones: :func:`corrupt_views`).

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


def photo_rngs(seed: int, views: np.ndarray) -> list[np.random.Generator]:
    """The generators of the photo-like steps of dataset views ``views``."""
    return [np.random.default_rng([int(seed), int(v), 1]) for v in views]


def label_roles(faces: np.ndarray, depth: np.ndarray, unknown: np.ndarray, kinds: np.ndarray) -> np.ndarray:
    """Role codes (:data:`render.label_sets.ROLES`) of corrupted views: faces building, far depth sky, the
    rest ground; unknown pixels, trees and cars unknown."""
    roles = np.full(faces.shape, GROUND, np.uint8)
    roles[(depth >= DEPTH_MAX) & (faces == 0)] = SKY
    roles[faces > 0] = BUILDING
    roles[(unknown > 0) | (kinds > 0)] = UNKNOWN
    return roles


LABEL_PNGS = "labels"
"""``citygeo corrupt --label-pngs N``: the first ``N`` valid views' label maps as ``DATASET2/labels/<i>.png``."""


def _label_pngs(root: Path, poses: Any, k: int) -> list[dict[str, Any]]:
    """The first ``k`` valid views' label maps as PNG files in ``root/labels`` (the view and pose of each)."""
    import zarr
    from PIL import Image

    arr = zarr.open_group(root / IMAGES, mode="r")["labels"]
    ok = poses[poses["valid"].astype(bool) & (poses["view"] >= 0)].sort_values("view").head(k)
    (root / LABEL_PNGS).mkdir()
    out = []
    for i, (_, row) in enumerate(ok.iterrows()):
        Image.fromarray(np.asarray(arr[int(row["view"])])).save(root / LABEL_PNGS / f"{i}.png")
        out.append({"file": f"{LABEL_PNGS}/{i}.png", "view": int(row["view"]),
                    **{c: float(row[c]) for c in ("x", "y", "yaw_deg", "pitch_deg") if c in row}})
    return out


def corrupt_dataset(dataset: str | Path, out: str | Path, spec: Corruption, seed: int = 0, progress: bool = True,
                    label_set_name: str | None = None, label_pngs: int = 0) -> dict[str, Any]:
    """Write a copy of a dataset with its lean images degraded as a real photo's segmentation would be.

    ``out`` follows the output rule (:mod:`citygeo.io`: new, empty or a corrupted copy of ours, never the
    input or a folder around it); every chunk is read whole (:func:`render.verify.read_chunk`: a missing or
    damaged chunk is an error) before its corrupted copy is written, so damage is never hidden.

    Parameters
    ----------
    dataset : str or Path
        The dataset folder to read (``citygeo render``).
    out : str or Path
        The corrupted copy to write (built aside and moved into place).
    spec : Corruption
        The degradations (:meth:`Corruption.recipe`): edge pixels dropped and added, occluders, lens
        distortion, trees, window clutter, missing vertical edges.
    seed : int
        The random seed (each view's noise depends on the seed and its view index only).
    progress : bool
        Show a progress bar (it switches itself off where stderr is not a terminal).
    label_set_name : str, optional
        Also write the label map a segmenter would give, in this label set (``cityscapes``, ``ade20k``, ...).
    label_pngs : int
        The first this many valid views' label maps also as PNG files (``DATASET2/labels/<i>.png``).

    Returns
    -------
    dict
        The copy's ``render.json``: the input's, with ``corruption`` (the spec, seed and source) and
        ``labels`` (with a label set).

    Raises
    ------
    CityGeoError
        ``out`` is the input, around it or a folder that is not ours, a damaged input chunk, an unknown label
        set, or a bad spec.
    """
    import pandas as pd
    import zarr
    from tqdm import tqdm

    ds = open_dataset(dataset)
    check_output_dir(out, CORRUPT_KIND, {"the input dataset": ds.root})
    ls = label_set(label_set_name) if label_set_name is not None else None
    if label_pngs and ls is None:
        raise CityGeoError("--label-pngs writes label maps: give --label-set too")
    src = zarr.open_group(ds.root / IMAGES, mode="r")
    names = [c for c in CHANNELS if c in src]
    if "edges" not in names:
        raise CityGeoError(f"{ds.root}: the dataset has no edges images to corrupt")
    if ls is not None and not {"faces", "depth"} <= set(names):
        raise CityGeoError(f"{ds.root}: a label map needs the faces and depth images (sky is where depth is far)")
    first = src["edges"]
    n, h, w = first.shape
    chunk = int(first.chunks[0])
    verify_chunks(ds, names, np.arange(n), decode=False)  # every chunk present, before anything is written
    fov = dataset_camera(ds).fov_deg
    depth_value = tree_depth = None
    if "depth" in names:
        far = float(ds.meta.get("depth_far", 500.0))
        depth_value = np.uint16(min(DEPTH_MAX, round(OCCLUDER_DEPTH_M / far * DEPTH_MAX)))
        tree_depth = np.uint16(min(DEPTH_MAX, round(degrade.TREE_DEPTH_M / far * DEPTH_MAX)))
    poses = pd.read_parquet(ds.root / POSES)
    k1_all = np.zeros(n)
    any_unknown = False
    bar = tqdm(total=n, desc="corrupt", unit="view", leave=False, disable=None if progress else True)
    with output_dir(out, CORRUPT_KIND, {"the input dataset": ds.root}) as tmp:
        group = create_arrays(tmp, n, w, h, chunk_views=chunk, overwrite=True)
        for name in CHANNELS:
            if name not in names:
                del group[name]
        extra_arrays = {}
        if spec.photo_steps or ls is not None:
            extra_arrays["unknown"] = np.uint8
        if ls is not None:
            extra_arrays["labels"] = np.uint8 if max(ls.roles) <= 255 else np.uint16
        for name, dtype in extra_arrays.items():
            group.create_array(name, shape=(n, h, w), chunks=(chunk, h, w), dtype=dtype, compressors=compressors(name),
                               fill_value=0, dimension_names=DIMS)
        writer = ChunkWriter(tmp)
        for c, lo in enumerate(range(0, n, chunk)):
            hi = min(n, lo + chunk)
            block = {name: read_chunk(ds, name, c) for name in names}
            res = corrupt_views(block["edges"], block.get("faces"), block.get("depth"), spec, seed,
                                np.arange(lo, hi), fov_deg=fov, depth_value=depth_value, tree_depth=tree_depth)
            writer.write("edges", c, res.edges)
            if res.faces is not None:
                writer.write("faces", c, res.faces)
            if res.depth is not None:
                writer.write("depth", c, res.depth)
            k1_all[lo:hi] = res.k1
            unknown = res.unknown | (res.kinds > 0).astype(np.uint8) if ls is not None else res.unknown
            if "unknown" in extra_arrays:
                writer.write("unknown", c, res.unknown)
                any_unknown |= bool(res.unknown.any())
            if ls is not None:
                roles = label_roles(res.faces, res.depth, unknown, res.kinds)
                writer.write("labels", c, encode_roles(roles, ls, res.kinds))
            bar.update(hi - lo)
        if spec.distortion > 0 and "view" in poses.columns:
            v = poses["view"].to_numpy()
            poses["k1"] = np.where(v >= 0, k1_all[np.clip(v, 0, n - 1)], 0.0)
            if "geometry" in poses.columns:  # the table stays GeoParquet (its CRS, points)
                import geopandas as gpd

                geo = gpd.read_parquet(ds.root / POSES)
                poses = gpd.GeoDataFrame(poses.drop(columns="geometry"), geometry=geo.geometry, crs=geo.crs)
                write_geoparquet(poses, tmp / POSES)
            else:
                poses.to_parquet(tmp / POSES)
        else:
            shutil.copyfile(ds.root / POSES, tmp / POSES)
        meta = dict(ds.meta)
        meta["corruption"] = {**spec.as_dict(), "seed": int(seed), "source": str(ds.root.resolve()),
                              "occluder_depth_m": OCCLUDER_DEPTH_M, "source_corruption": ds.meta.get("corruption")}
        if ls is not None:
            meta["labels"] = {"label_set": ls.name, "source": ls.source,
                              "roles": {role: ls.ids(role) for role in ROLES}}
            if label_pngs:
                meta["labels"]["pngs"] = _label_pngs(tmp, poses, label_pngs)
        describe_store(tmp, float(ds.meta.get("depth_far", 500.0)))
        write_render_json(tmp, meta)
    bar.close()
    return meta
