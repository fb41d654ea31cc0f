"""``citygeo render``: the lean images of an AOI bundle's poses, streamed into a dataset folder.

Stage function :func:`render_aoi` (``aoi_dir`` in, ``out_dir`` out; see :mod:`render.store` for the layout):

* **Selection**: the bundle's poses of ``split`` (``train``, ``test`` or ``all``), in bundle order. Poses
  the bundle already marks invalid (camera inside a building) are kept in ``poses.parquet`` with
  ``view = -1`` and are not rendered. ``limit`` keeps only that many renderable poses, evenly spread over
  the selection (for quick looks; the other rows are left out of the table).
* **Shards**: ``shard=(k, n)`` renders the ``k``-th of ``n`` contiguous, disjoint parts of the selection
  (equal numbers of views; the table rows between them go with the part that follows). :func:`merge`
  joins the ``n`` finished shard datasets into the dataset one unsharded run would have written.
* **Resume**: work is done in chunks of the image store. Each finished chunk leaves a small record in
  ``OUT/.render/`` *after* its images are written (chunk files are renamed into place whole); a rerun
  with the same settings skips the recorded chunks, so a killed render continues where it stopped and
  a chunk that was being written is simply rendered again. ``render.json`` is written last, so
  :func:`render.store.open_dataset` never accepts an unfinished folder.
* **Pipeline**: the tracer and the lean-image kernels run in Dr.Jit (the GIL released); a writer thread
  compresses and writes the previous launch's chunk meanwhile, behind a queue of two items, so memory
  stays flat however many views there are. The trace and the lean-image kernels use the whole thread
  pool, which :mod:`render.threads` sizes once per process: the lean kernels used to run on the calling
  thread alone (a pool resize before and after each launch), and a resize can hang Dr.Jit 1.5 for ever
  (``docs/threads.md``).

Size: the resumable render loop with its state file, chunk writer thread and fingerprint is one protocol;
splitting it would scatter the resume rules.
"""

from __future__ import annotations

import json
import logging
import queue
import shutil
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.bundle import MESH_NPZ, POSES, Bundle, read_bundle
from citygeo.checks import check_memory, renamed_argument
from citygeo.errors import CityGeoError
from citygeo.geoparquet import with_heading, write_geoparquet
from citygeo.io import atomic_file, atomic_path, check_output_dir, claim_dir, read_json, sha256, write_json
from citygeo.memory import peak_memory_mb
from citygeo.queries import ground_height, read_pose_table
from citygeo.settings import DEFAULT_FOV_DEG, DEFAULT_IMAGE_SIZE, GRID_PRESETS
from render import lean
from render.camera import Camera, CameraPoses
from render.scene import AovTracer, CityScene, WavefrontTracer, as_views
from render.store import (
    CHANNELS,
    CHUNK_VIEWS,
    DATASET_KIND,
    IMAGES,
    POSES_GPKG,
    RENDER_JSON,
    STATE_DIR,
    ChunkWriter,
    create_arrays,
    read_render_json,
    write_render_json,
)
from render.store import POSES as DS_POSES
from render.store_attrs import describe_store
from render.threads import pool_size
from render.variant import setup_variant

logger = logging.getLogger("citygeo")

STATE_JSON = "state.json"
SPLITS = ("train", "test", "all")
DEFAULT_DEPTH_FAR = 500.0
SCALAR_BATCH = 16
TRACE_BYTES_PER_PIXEL = 48
"""A lower bound of the bytes one view in flight takes per pixel (rays, hits, lean images): a size whose
buffers cannot fit in the available memory is refused before anything is written."""


@dataclass(frozen=True)
class Settings:
    """Everything that decides the rendered images (the resume fingerprint holds all of it)."""

    size: tuple[int, int] = DEFAULT_IMAGE_SIZE
    fov_deg: float = DEFAULT_FOV_DEG
    depth_far: float = DEFAULT_DEPTH_FAR
    split: str = "all"
    limit: int | None = None
    shard: tuple[int, int] = (0, 1)
    chunk_views: int = CHUNK_VIEWS
    min_pixels: int = lean.MIN_PIXELS
    min_edges: int = lean.MIN_EDGES
    min_sky_top: float = lean.MIN_SKY_TOP
    horizon_edge: bool = True  # the ground/sky pair counts in the edge rule (see render.lean)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["size"], d["shard"] = list(self.size), list(self.shard)
        return d


@dataclass
class Selection:
    """The rows of the dataset's pose table and which of them are rendered, in view order."""

    table: Any  # GeoDataFrame, index reset
    render_rows: np.ndarray  # positions in ``table`` of the rendered views
    table_rows: tuple[int, int]  # this shard's rows within the unsharded table
    table_size: int


@dataclass
class _Chunk:
    index: int
    views: np.ndarray  # view numbers
    parts: list[lean.LeanBatch] = field(default_factory=list)


def default_camera(bundle: Bundle) -> tuple[tuple[int, int], float]:
    """Image size and field of view of the bundle's preset (160x120 and 60 deg if it names none)."""
    pre = GRID_PRESETS.get(str(bundle.meta.get("preset")))
    if pre is None:  # an unknown or missing preset: the defaults
        return DEFAULT_IMAGE_SIZE, DEFAULT_FOV_DEG
    return tuple(pre.image_size), float(pre.fov_deg)  # type: ignore[return-value]


def select(poses: Any, settings: Settings, need: set[str] | None = None) -> Selection:
    """Apply split, validity, limit and shard to the bundle's pose table (or a ``--poses`` table: ``need``)."""
    need = need or {"pose", "split", "x", "y", "z", "yaw_deg", "pitch_deg", "valid"}
    missing = sorted(need - set(poses.columns))
    if missing:
        raise CityGeoError(f"the bundle's poses table lacks {', '.join(missing)} (rebuild it with `citygeo aoi`)")
    if settings.split not in SPLITS:
        raise CityGeoError(f"unknown split {settings.split!r}; use train, test or all")
    table = poses
    if settings.split != "all":
        table = table[(table["split"] == settings.split).to_numpy(bool)]
    table = table.reset_index(drop=True)
    ok = np.flatnonzero(table["valid"].to_numpy(bool))
    if len(ok) == 0:
        what = "" if settings.split == "all" else f" in split {settings.split!r}"
        raise CityGeoError(f"no valid poses to render{what}: all {len(table)} are marked invalid in the bundle "
                           "(cameras inside buildings?); check the AOI and its grid")
    if settings.limit is not None:
        if settings.limit < 1:
            raise CityGeoError(f"--limit {settings.limit}: must be at least 1")
        if settings.limit < len(ok):
            ok = ok[np.unique(np.linspace(0, len(ok) - 1, settings.limit).round().astype(np.int64))]
        table = table.iloc[ok].reset_index(drop=True)
        ok = np.arange(len(table))
    k, n = settings.shard
    if len(ok) < n:
        raise CityGeoError(f"--shard {k + 1}/{n}: only {len(ok)} poses to render, fewer than {n} shards")
    bounds = np.linspace(0, len(ok), n + 1).round().astype(np.int64)
    start_row = 0 if k == 0 else int(ok[bounds[k]])
    stop_row = len(table) if k == n - 1 else int(ok[bounds[k + 1]])
    part = table.iloc[start_row:stop_row].reset_index(drop=True)
    rows = ok[bounds[k]:bounds[k + 1]] - start_row
    return Selection(part, rows.astype(np.int64), (start_row, stop_row), len(table))


def read_poses(bundle: Bundle) -> Any:
    """The bundle's pose table as a DataFrame, without building point geometries (rebuilt when written)."""
    import pyarrow.parquet as pq

    path = bundle.root / POSES
    try:
        schema = pq.read_schema(path)
        geo = json.loads((schema.metadata or {}).get(b"geo", b"{}")).get("primary_column")
        cols = [c for c in schema.names if c != geo and not c.startswith("__index")]
        return pq.read_table(path, columns=cols).to_pandas()
    except Exception as exc:  # noqa: BLE001 - a damaged parquet file
        raise CityGeoError(f"{path}: unreadable ({exc}); rebuild the bundle with `citygeo aoi`") from exc


def parse_shard(text: str | None) -> tuple[int, int]:
    """``K/N`` (1-based K) to a 0-based (k, n)."""
    if text is None:
        return (0, 1)
    try:
        k, n = (int(p) for p in str(text).split("/"))
        if not 1 <= k <= n:
            raise ValueError
    except ValueError:
        raise CityGeoError(f"bad shard {text!r}: use K/N with 1 <= K <= N, e.g. 2/4") from None
    return (k - 1, n)


def _fingerprint(bundle: Bundle, settings: Settings, n_views: int, poses: Path | None = None) -> dict[str, Any]:
    return {"mesh_sha256": sha256(bundle.root / MESH_NPZ),
            "poses_sha256": sha256(poses if poses is not None else bundle.root / POSES),
            "views": int(n_views), **settings.as_dict()}


def _prepare_out(out: Path, fingerprint: dict[str, Any], resume: bool) -> dict[str, Any] | None:
    """Make ``out`` ready; returns the finished dataset's render.json when there is nothing to do."""
    ours = (RENDER_JSON, DS_POSES, POSES_GPKG, IMAGES, STATE_DIR)
    if out.is_dir():  # a dataset of ours or empty (the output rule, checked by main)
        done = read_render_json(out, missing_ok=True)
        state = read_json(out / STATE_DIR / STATE_JSON, missing_ok=True)
        if resume and done is not None:
            if done.get("fingerprint") == fingerprint:
                return done
            raise CityGeoError(f"{out}: holds a finished dataset rendered from other inputs or settings; "
                               "use --no-resume to replace it, or choose another output folder")
        if resume and state is not None and state.get("fingerprint") != fingerprint:
            raise CityGeoError(f"{out}: holds an unfinished render with other inputs or settings; use "
                               "--no-resume to start over, or choose another output folder")
        if not resume or (state is None and done is None):
            for name in ours:
                p = out / name
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
    claim_dir(out, DATASET_KIND)
    try:
        (out / STATE_DIR).mkdir(parents=True, exist_ok=True)
        write_json(out / STATE_DIR / STATE_JSON, {"fingerprint": fingerprint})
    except OSError as exc:
        raise CityGeoError(f"{out}: cannot write there ({exc.strerror or exc})") from exc
    return None


def _part_path(out: Path, chunk: int) -> Path:
    return out / STATE_DIR / f"chunk_{chunk:06d}.npz"


def _load_part(out: Path, chunk: int) -> dict[str, np.ndarray] | None:
    try:
        with np.load(_part_path(out, chunk)) as z:
            return {k: z[k] for k in ("edge_count", "sky_top_fraction", "horizon", "seconds")}
    except (OSError, ValueError, KeyError):
        return None


def _save_part(out: Path, chunk: int, lb: lean.LeanBatch, seconds: float) -> None:
    path = _part_path(out, chunk)
    horizon = lb.horizon if lb.horizon is not None else np.zeros(len(lb), bool)
    with atomic_file(path, "wb") as f:
        np.savez(f, edge_count=lb.edge_count, sky_top_fraction=lb.sky_top_fraction, horizon=horizon,
                 seconds=seconds)


class _Writer(threading.Thread):
    """Writes finished chunks (images, then the chunk record) off the tracing thread."""

    def __init__(self, out: Path, writer: ChunkWriter) -> None:
        super().__init__(name="citygeo-render-writer", daemon=True)
        self.out, self.writer = out, writer
        self.queue: queue.Queue = queue.Queue(maxsize=2)
        self.error: BaseException | None = None
        self.written = 0
        self.cpu_seconds = 0.0  # this thread's CPU time (codecs, file writes)
        self._last = time.perf_counter()

    def run(self) -> None:
        c0 = time.thread_time()
        while True:
            item = self.queue.get()
            if item is None:
                self.cpu_seconds = time.thread_time() - c0
                return
            if self.error is not None:
                continue
            chunk, lb = item
            try:
                self.writer.write("edges", chunk, lb.edges)
                self.writer.write("faces", chunk, lb.faces)
                self.writer.write("depth", chunk, lb.depth.astype(np.uint16, copy=False))
                now = time.perf_counter()
                _save_part(self.out, chunk, lb, now - self._last)
                self._last = now
                self.written += len(lb)
            except BaseException as exc:  # noqa: BLE001 - handed to the main thread
                self.error = exc

    def put(self, item: tuple[int, lean.LeanBatch]) -> None:
        self.check()
        self.queue.put(item)

    def check(self) -> None:
        if isinstance(self.error, OSError):  # disk full, folder removed, permissions: a user-facing message
            raise CityGeoError(f"{self.out}: writing the images failed ({self.error.strerror or self.error}); "
                               "free space or fix the folder, then rerun to resume") from self.error
        if self.error is not None:
            raise self.error

    def close(self) -> None:
        self.queue.put(None)
        self.join()


def _concat(parts: list[lean.LeanBatch]) -> lean.LeanBatch:
    if len(parts) == 1:
        return parts[0]
    horizon = (None if any(p.horizon is None for p in parts) else np.concatenate([p.horizon for p in parts]))
    return lean.LeanBatch(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                         ("edges", "faces", "depth", "edge_count", "sky_top_fraction")), horizon)


def _slice(lb: lean.LeanBatch, lo: int, hi: int) -> lean.LeanBatch:
    return lean.LeanBatch(lb.edges[lo:hi], lb.faces[lo:hi], lb.depth[lo:hi], lb.edge_count[lo:hi],
                       lb.sky_top_fraction[lo:hi], None if lb.horizon is None else lb.horizon[lo:hi])


class Renderer:
    """Scene, tracer and lean-image computation for one AOI and camera; ``render(o, R) -> LeanBatch``."""

    def __init__(self, mesh: Any, camera: Camera, depth_far: float, min_pixels: int = lean.MIN_PIXELS,
                 variant: str | None = None) -> None:
        self.variant = setup_variant(variant)
        self.camera, self.depth_far, self.min_pixels = camera, float(depth_far), int(min_pixels)
        self.scene = CityScene(mesh)
        self.ground_id = getattr(mesh, "ground_facet", None)  # the horizon is the ground/sky boundary
        if self.variant.jit:
            self.tracer_name = "wavefront"
            self._wave = WavefrontTracer(self.scene, camera, depth_far)
            self._lean = lean.JitLean(camera, self.scene.sky_id, min_pixels, ground_id=self.ground_id)
        else:
            self.tracer_name = "aov"
            self._aov = AovTracer(self.scene, camera, batch=SCALAR_BATCH)

    def render(self, views: CameraPoses | np.ndarray, rot: np.ndarray | None = None,
               on_traced: Callable[[], None] | None = None) -> lean.LeanBatch:
        """Lean images of the views (:class:`render.camera.CameraPoses`, or origins and rotations);
        ``on_traced`` is called once their trace is done (or launched, where the lean kernels share the
        pool)."""
        views = as_views(views, rot)
        if self.variant.jit:
            code, q = self._wave.trace(views)
            if on_traced is not None:
                on_traced()
            return self._lean(code, q, len(views))
        if on_traced is not None:
            on_traced()
        parts = []
        for lo in range(0, len(views), SCALAR_BATCH):
            ids, rng = self._aov.trace_numpy(views.take(slice(lo, lo + SCALAR_BATCH)))
            parts.append(lean.lean_numpy(ids, rng, self.scene.face_of_id, self.scene.sky_id, self.depth_far,
                                      self.min_pixels, self.ground_id))
        return _concat(parts)


def table_camera_inputs(table: Any, origin: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Local camera origins (n, 3) and rotations (n, 3, 3; with ``roll_deg`` where the table has it) of the
    pose rows (``z`` is the local camera height)."""
    v = CameraPoses.from_table(table, origin)
    return v.origins, v.rotations


def render_aoi(aoi_dir: str | Path, out_dir: str | Path, *, variant: str | None = None,
         image_size_px: tuple[int, int] | None = None, fov_deg: float | None = None,
         depth_far: float = DEFAULT_DEPTH_FAR, batch: int | None = None, split: str = "all",
         limit: int | None = None, shard: tuple[int, int] = (0, 1), resume: bool = True,
         progress: bool = True, chunk_views: int | None = None,
         on_chunk: Callable[[int], None] | None = None, poses: str | Path | None = None,
         horizon_edge: bool = True, skip_invalid: bool = False, size: tuple[int, int] | None = None
         ) -> dict[str, Any]:
    """Render the lean images (edges, faces, depth) of an AOI bundle's poses into a dataset folder.

    Parameters
    ----------
    aoi_dir : str or Path
        The AOI bundle (``citygeo aoi``, :func:`citygeo.build_aoi`).
    out_dir : str or Path
        The dataset folder to write: ``images.zarr``, ``poses.parquet`` and ``render.json`` (written last);
        an interrupted render in it is resumed.
    variant : str, optional
        The Mitsuba variant (default: ``cuda_ad_rgb`` with a GPU, else ``llvm_ad_rgb``, else ``scalar_rgb``).
    image_size_px : (int, int), optional
        Image width and height in pixels (default: the bundle's preset's, 160x120 for ``paper``).
    fov_deg : float, optional
        The horizontal field of view in degrees (default: the preset's, 60).
    depth_far : float
        The depth normalization range in metres; sky and farther hits store as ``depth_far``.
    batch : int, optional
        Views per launch (default: one store chunk, 256 views at 160x120).
    split : {"all", "train", "test"}
        The grid poses to render: the training grid, the mid-points or both.
    limit : int, optional
        Render only this many poses, spread over the selection (quick looks).
    shard : (int, int)
        ``(k, n)``: the k-th (0-based) of n disjoint parts (join them with :func:`render.merge_shards`).
    resume : bool
        Continue an interrupted render in ``out_dir`` (else start over).
    progress : bool
        Show a progress bar (it switches itself off where stderr is not a terminal).
    chunk_views : int, optional
        Views per zarr chunk (default 256 at 160x120 and below, fewer for larger images).
    on_chunk : callable, optional
        Called with the chunk index after each chunk is handed to the writer (tests interrupt a run with it).
    poses : str or Path, optional
        Render this pose table (``citygeo queries``: ``x``, ``y``, ``yaw_deg``, ``pitch_deg``, optional ``z``
        above the ground, ``roll_deg``, ``fov_deg``, ``k1``) instead of the bundle's grid; its rows keep their
        columns, and a per-view ``fov_deg`` overrides ``fov_deg`` (which stays the dataset's default camera).
    horizon_edge : bool
        Count the horizon (ground/sky boundary) as one of the edges a valid view needs.
    skip_invalid : bool
        With ``poses``: drop (and count, ``skipped_poses``) the rows outside the documented ranges instead of
        refusing the table.
    size : (int, int), optional
        Deprecated name of ``image_size_px`` (a :class:`DeprecationWarning`).

    Returns
    -------
    dict
        The dataset's ``render.json``: ``views``, ``valid_views``, ``invalid`` (counts per reason),
        ``valid_share`` (per rule and split), ``seconds``, ``views_per_s``, the camera (``width``, ``height``,
        ``fov_deg``), ``depth_far``, ``variant``, the AOI's ``aoi.json`` and the settings.

    Raises
    ------
    CityGeoError
        A missing or unfinished bundle or pose table, bad settings, an output folder that is not a dataset,
        too little memory for a batch, or a Mitsuba variant that cannot run here.
    """
    t_start = time.perf_counter()
    size = renamed_argument(image_size_px, size, "image_size_px", "size", "render_aoi")
    out = check_output_dir(out_dir, DATASET_KIND, [aoi_dir, poses], replace=False)
    bundle = read_bundle(aoi_dir)
    d_size, d_fov = default_camera(bundle)
    w, h = size or d_size
    try:
        camera = Camera(int(w), int(h), float(fov_deg if fov_deg is not None else d_fov))
    except ValueError as exc:
        raise CityGeoError(str(exc)) from None
    if not depth_far > 0:
        raise CityGeoError(f"--depth-far {depth_far}: must be positive")
    if batch is not None and batch < 1:
        raise CityGeoError(f"--batch {batch}: must be at least 1")
    k, n = shard
    if not (0 <= k < n):
        raise CityGeoError(f"bad shard {k + 1}/{n}")
    cv = int(chunk_views or max(8, min(CHUNK_VIEWS, CHUNK_VIEWS * 160 * 120 // camera.pixels)))
    check_memory(camera.pixels * (TRACE_BYTES_PER_PIXEL * min(batch or cv, cv) + 4 * cv), f"image size {w}x{h}")
    settings = Settings((camera.width, camera.height), camera.fov_deg, float(depth_far), split, limit,
                        (k, n), cv, horizon_edge=bool(horizon_edge))
    logger.debug("render: %s -> %s: %s", aoi_dir, out, settings.as_dict())
    if poses is not None:
        if split != "all":
            raise CityGeoError("--split applies to the bundle's grid, not to a --poses table")
        table = read_pose_table(poses, bundle, skip_invalid=skip_invalid)
        skipped = dict(table.attrs.get("skipped", {}))
        if skipped:
            logger.warning(f"render: {poses}: skipped {sum(skipped.values())} pose(s) out of range ("
                           + "; ".join(f"{k}: {v}" for k, v in skipped.items()) + ")")
        sel = select(table, settings, need={"x", "y", "z", "yaw_deg", "pitch_deg", "valid"})
    else:
        skipped = {}
        sel = select(read_poses(bundle), settings)
    n_views = len(sel.render_rows)
    rows = sel.table.iloc[sel.render_rows]
    ground: float | np.ndarray = 0.0
    if poses is not None:  # heights above the ground
        ground = ground_height(bundle, rows["x"].to_numpy(np.float64), rows["y"].to_numpy(np.float64))
    views = CameraPoses.from_table(rows, bundle.origin, ground)
    try:
        views.check_lens(camera)
    except ValueError as exc:
        raise CityGeoError(f"{poses}: {exc}") from None
    fingerprint = _fingerprint(bundle, settings, n_views, None if poses is None else Path(poses))
    if skip_invalid and poses is not None:
        fingerprint["skip_invalid"] = True
    finished = _prepare_out(out, fingerprint, resume)
    if finished is not None:
        if progress:
            logger.info(f"render: {out} is already rendered with these settings ({finished.get('views')} views)")
        return finished

    create_arrays(out, n_views, camera.width, camera.height, chunk_views=cv)
    n_chunks = -(-n_views // cv)
    parts = {c: _load_part(out, c) for c in range(n_chunks)}
    todo = [c for c in range(n_chunks) if parts[c] is None]

    info: dict[str, Any] = {"variant": None, "tracer": None, "setup_seconds": 0.0}
    session_seconds = 0.0
    if todo:
        t0 = time.perf_counter()
        renderer = Renderer(bundle.mesh(), camera, depth_far, settings.min_pixels, variant)
        info = {"variant": renderer.variant.name, "variant_info": renderer.variant.as_dict(),
                "tracer": renderer.tracer_name,
                "threads": pool_size() if renderer.variant.jit else 1,
                "setup_seconds": round(time.perf_counter() - t0, 3)}
        write_json(out / STATE_DIR / STATE_JSON, {"fingerprint": fingerprint, "info": info})
        c0 = time.process_time()
        session_seconds, writer_cpu = _render_chunks(renderer, out, todo, cv, n_views, views, batch, progress,
                                                     on_chunk)
        info["cpu_seconds"] = round(time.process_time() - c0, 3)  # all threads; this session's chunks
        info["writer_cpu_seconds"] = round(writer_cpu, 3)  # codecs and file writes
        info["cpu_views"] = int(sum(min(cv, n_views - c * cv) for c in todo))
        parts = {c: _load_part(out, c) for c in range(n_chunks)}
        lost = [c for c, p in parts.items() if p is None]
        if lost:
            raise CityGeoError(f"{out}: chunks {lost[:5]} were not recorded; rerun to finish the render")
    else:
        prev = read_json(out / STATE_DIR / STATE_JSON, missing_ok=True) or {}
        info = prev.get("info", info)

    if poses is not None:
        info["poses_file"] = str(Path(poses).resolve())
        info["skipped_poses"] = skipped
        # the table's own camera columns: each view rendered with its roll, field of view, distortion
        info["camera_columns"] = [c for c in ("roll_deg", "fov_deg", "k1") if c in sel.table.columns]
    return _finish(out, bundle, sel, settings, fingerprint, parts, n_views, info, session_seconds,
                   time.perf_counter() - t_start)


def _render_chunks(renderer: Renderer, out: Path, todo: list[int], cv: int, n_views: int, cameras: CameraPoses,
                   batch: int | None, progress: bool, on_chunk: Callable[[int], None] | None) -> tuple[float, float]:
    """Trace, compute and write the chunks in ``todo``; returns the wall time and the writer's CPU time."""
    from tqdm import tqdm

    batch = int(batch or cv)
    per_launch = max(1, batch // cv)  # whole chunks per launch
    sub = min(batch, cv)  # views per launch within a chunk
    writer = _Writer(out, ChunkWriter(out))
    done = n_views - sum(min(cv, n_views - c * cv) for c in todo)
    bar = tqdm(total=n_views, initial=done, unit=" views", desc="render", disable=None if progress else True,
               dynamic_ncols=True, file=sys.stderr, smoothing=0.05)
    t0 = time.perf_counter()
    pending: list[tuple[int, lean.LeanBatch]] = []

    def hand_over() -> None:
        """Give the finished chunks to the writer: called once the next trace is done, so the writer works
        beside the (serial) lean-image kernels rather than against the trace."""
        while pending:
            item = pending.pop(0)
            writer.put(item)
            if on_chunk is not None:
                on_chunk(item[0])

    writer.start()
    try:
        for g in range(0, len(todo), per_launch):
            chunks = [_Chunk(c, np.arange(c * cv, min((c + 1) * cv, n_views))) for c in todo[g:g + per_launch]]
            if per_launch > 1 or len(chunks[0].views) <= sub:
                views = np.concatenate([c.views for c in chunks])
                lb = renderer.render(cameras.take(views), on_traced=hand_over)
                lo = 0
                for c in chunks:
                    pending.append((c.index, _slice(lb, lo, lo + len(c.views))))
                    lo += len(c.views)
                bar.update(len(views))
            else:
                c = chunks[0]
                for lo in range(0, len(c.views), sub):
                    v = c.views[lo:lo + sub]
                    c.parts.append(renderer.render(cameras.take(v), on_traced=hand_over))
                    bar.update(len(v))
                pending.append((c.index, _concat(c.parts)))
        hand_over()
        writer.close()
        writer.check()
    except BaseException:
        if writer.is_alive():
            writer.close()
        raise
    finally:
        bar.close()
    return time.perf_counter() - t0, writer.cpu_seconds


def _finish(out: Path, bundle: Bundle, sel: Selection, settings: Settings, fingerprint: dict[str, Any],
            parts: dict[int, dict[str, np.ndarray] | None], n_views: int, info: dict[str, Any],
            session_seconds: float, total_seconds: float) -> dict[str, Any]:
    table = sel.table.copy()
    ec = np.concatenate([parts[c]["edge_count"] for c in sorted(parts)]).astype(np.int32)  # type: ignore[index]
    sky = np.concatenate([parts[c]["sky_top_fraction"] for c in sorted(parts)]).astype(np.float32)  # type: ignore[index]
    hz = np.concatenate([parts[c]["horizon"] for c in sorted(parts)]).astype(bool)  # type: ignore[index]
    render_seconds = float(sum(float(parts[c]["seconds"]) for c in parts))  # type: ignore[index]
    ok, why = lean.validity(ec, sky, settings.min_edges, settings.min_sky_top, hz, settings.horizon_edge)
    view = np.full(len(table), -1, np.int64)
    view[sel.render_rows] = np.arange(n_views)
    edge_count = np.full(len(table), -1, np.int32)
    edge_count[sel.render_rows] = ec
    sky_top = np.full(len(table), np.nan, np.float32)
    sky_top[sel.render_rows] = sky
    valid = np.zeros(len(table), bool)
    valid[sel.render_rows] = ok
    reason = table["reason"].astype(object).to_numpy().copy() if "reason" in table else \
        np.full(len(table), "", object)
    reason[sel.render_rows] = why
    reason[view < 0] = np.where(reason[view < 0] == "", "invalid_in_bundle", reason[view < 0])
    horizon = np.zeros(len(table), bool)
    horizon[sel.render_rows] = hz
    table["view"], table["edge_count"], table["sky_top_fraction"] = view, edge_count, sky_top
    table["horizon_edge"] = horizon
    table["valid"], table["reason"] = valid, reason.astype(str)
    _atomic_parquet(_with_geometry(table, bundle), out / DS_POSES)

    counts: dict[str, int] = {}
    for r in reason[~valid]:
        for part in str(r).split("+"):
            counts[part] = counts.get(part, 0) + 1
    seconds = render_seconds if render_seconds > 0 else session_seconds
    meta: dict[str, Any] = {
        "format": "citygeo-dataset", "version": 1,
        "aoi_dir": str(bundle.root.resolve()), "aoi": bundle.meta,
        **info,
        "size": list(settings.size), "width": settings.size[0], "height": settings.size[1],
        "fov_deg": settings.fov_deg, "depth_far": settings.depth_far, "depth_dtype": "uint16",
        "depth_max": lean.DEPTH_MAX, "depth": "range along the ray = value / depth_max * depth_far; sky = depth_max",
        "channels": list(CHANNELS),
        "rules": {"edge": lean.EDGE_RULE, "min_pixels": settings.min_pixels, "min_edges": settings.min_edges,
                  "min_sky_top_fraction": settings.min_sky_top, "horizon_edge": settings.horizon_edge},
        "settings": settings.as_dict(),
        "views": int(n_views), "poses": int(len(table)), "valid_views": int(valid.sum()),
        "invalid": counts,
        "valid_share": valid_shares(table, settings.min_edges, settings.min_sky_top),
        "seconds": round(seconds, 3), "views_per_s": round(n_views / seconds, 1) if seconds > 0 else None,
        "total_seconds": round(total_seconds, 3),
        "peak_memory_mb": peak_memory_mb(),
        "scene": _scene_counts(bundle),
        "shard": list(settings.shard),
        "table_rows": list(sel.table_rows), "table_size": sel.table_size,
        "fingerprint": fingerprint,
        "versions": _versions(),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    describe_store(out, settings.depth_far)
    write_render_json(out, meta)
    shutil.rmtree(out / STATE_DIR, ignore_errors=True)
    return meta


SHARE_RULES = ("inside_building", "few_edges", "little_sky")


def valid_shares(table: Any, min_edges: int = lean.MIN_EDGES, min_sky_top: float = lean.MIN_SKY_TOP) -> dict[str, Any]:
    """The valid share of the poses and the share each rule rejects, for all poses and per split.

    Shares are of the split's poses in the table; a view may fail both image rules (few edges, little
    sky), and poses inside a building are not rendered (so no image rule is known for them).
    ``valid_horizon_counted`` / ``valid_horizon_not_counted``: the valid share under either choice of the
    ``horizon_edge`` setting, from the same images (column ``horizon_edge``: the horizon was counted).
    """
    reason = table["reason"].astype(str).to_numpy()
    valid = table["valid"].to_numpy(bool)
    rendered = table["view"].to_numpy() >= 0
    ec = table["edge_count"].to_numpy(np.int64)
    sky_ok = np.nan_to_num(table["sky_top_fraction"].to_numpy(np.float64), nan=-1.0) >= min_sky_top
    hz = table["horizon_edge"].to_numpy(bool) if "horizon_edge" in table else np.zeros(len(table), bool)
    alt = {"valid_horizon_counted": rendered & sky_ok & (ec >= min_edges),
           "valid_horizon_not_counted": rendered & sky_ok & (ec - hz >= min_edges)}
    splits = table["split"].astype(str).to_numpy() if "split" in table else np.full(len(table), "all")
    out: dict[str, Any] = {}
    for name in ("all", *sorted(set(splits))):
        m = np.ones(len(table), bool) if name == "all" else splits == name
        n = int(m.sum())
        if n == 0:
            continue
        row: dict[str, Any] = {"poses": n, "valid": int(valid[m].sum()),
                               "valid_share": round(float(valid[m].mean()), 4)}
        for rule in SHARE_RULES:
            row[rule] = round(float(np.mean([rule in r for r in reason[m]])), 4)
        row.update({k: round(float(v[m].mean()), 4) for k, v in alt.items()})
        out[name] = row
    return out


def share_line(shares: dict[str, Any], split: str = "all") -> str:
    """One line for the terminal: the valid share and the share each rule rejects."""
    s = shares.get(split) or shares.get("all")
    if not s:
        return "valid share: no poses"
    return (f"valid share ({split}): {s['valid_share']:.1%} of {s['poses']} poses valid; rejected by rule: inside "
            f"building {s['inside_building']:.1%}, few edges {s['few_edges']:.1%}, little sky {s['little_sky']:.1%}"
            f" (valid with the horizon counted as an edge {s['valid_horizon_counted']:.1%}, not counted "
            f"{s['valid_horizon_not_counted']:.1%})")


def _with_geometry(table: Any, bundle: Bundle) -> Any:
    """GeoParquet-ready: camera positions as points in the bundle's CRS."""
    import geopandas as gpd
    import shapely

    crs = bundle.meta.get("crs_wkt") or bundle.meta.get("crs")
    points = shapely.points(table["x"].to_numpy(), table["y"].to_numpy())
    return gpd.GeoDataFrame(with_heading(table), geometry=points, crs=crs)


def _scene_counts(bundle: Bundle) -> dict[str, int]:
    counts = bundle.meta.get("counts", {})
    if "triangles" in counts and "facets" in counts:
        return {"triangles": int(counts["triangles"]), "facets": int(counts["facets"])}
    mesh = bundle.mesh()
    return {"triangles": len(mesh.triangles), "facets": mesh.n_facets}


def _versions() -> dict[str, str]:
    out = {}
    for pkg in ("mitsuba", "drjit", "zarr", "citygeo"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def _atomic_parquet(table: Any, path: Path) -> None:
    with atomic_path(path) as tmp:
        write_geoparquet(table, tmp)
