"""Localizing unseen views: the ``localization`` extra of a study and the demo's section of the same name.

For one AOI and one network trained with true poses, four query sets of ``n`` random off-grid poses
(:mod:`citygeo.queries`, rendered with ``render --poses``):

- ``clean``: the training camera (size and field of view), the grid's camera height;
- ``height``: the same poses with the camera ``height_offset`` (0.4 m) higher;
- ``fov``: the same poses seen with a ``fov`` of 55° (the training camera's field of view is another, 60° by
  default);
- ``corrupted``: ``clean`` degraded as a photo's segmentation would be (:mod:`render.corrupt`: 20% of edge
  pixels dropped, 1% spurious, one occluder).

Four methods each (:mod:`locate`): the network alone; retrieval alone (the pose of the most similar
training view by the thumbnail descriptor); the network's answer refined by render and compare; and the
refinement seeded by the network and the ``seeds`` best retrievals. Rows report within_1m, within_5m, the
median position and yaw errors and milliseconds per query (the network's and retrieval's share of the set's
time plus the query's own refinement). Everything is kept under ``root`` and reused by a rerun.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from citygeo import checks, queries
from citygeo.bundle import read_bundle
from citygeo.errors import CityGeoError
from citygeo.io import json_digest, read_json, write_json
from learn.data import LeanViews, reduction_factor, store_size
from locate.localizer import Localizer
from locate.measures import locate_metrics
from locate.plots import figure_from_outputs
from locate.run import localize_dataset, select_queries, write_outputs
from locate.search import search_preset
from render import corrupt
from render.run import render_aoi
from render.store import dataset_camera, open_dataset

log = logging.getLogger("citygeo")

QUERY_SETS = {"clean": "clean, off-grid", "height": "camera {height_offset:g} m higher",
              "fov": "field of view {fov:g}° (trained at {train_fov:g}°)",
              "corrupted": "corrupted (edge-drop {edge_drop:g}, edge-add {edge_add:g}, {occluders} occluder(s))"}
METHODS = ("network", "retrieval", "network + refine", "network + retrieval + refine")
COLUMNS = ("within_1m", "within_5m", "xy_err_median_m", "yaw_err_median_deg", "ms_per_query")
RESULT_JSON = "localization.json"
MAX_QUERIES = 100_000
MAX_SEEDS = 64
MAX_HEIGHT_OFFSET_M = 100.0
"""Ranges of ``[extras.localization]`` beyond their types (queries per set, retrieval seeds, the higher set's
offset; the corruption's own ranges are :class:`render.corrupt.Corruption`'s)."""


@dataclass(frozen=True)
class LocalizationOptions:
    """The experiment's settings (``[extras.localization]`` keys)."""

    n: int = 40
    seed: int = 11
    height_offset: float = 0.4
    fov: float = 55.0
    edge_drop: float = 0.2
    edge_add: float = 0.01
    occluders: int = 1
    seeds: int = 4
    search: str = "default"

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LocalizationOptions:
        """The options of a ``[extras.localization]`` table, each checked for its type and range (one error
        naming the key), so that ``citygeo study --dry-run`` refuses what the run would fail on."""
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise CityGeoError(f"extras.localization: unknown key(s) {', '.join(unknown)}; "
                               f"valid: {', '.join(sorted(known))}")
        w = "extras.localization."
        v = {**asdict(cls()), **d}
        if not isinstance(v["search"], str):
            raise CityGeoError(f"{w}search: give a name, got {v['search']!r}")
        try:
            search_preset(v["search"])  # an unknown schedule: one error naming the valid ones
        except CityGeoError as exc:
            raise CityGeoError(f"{w}search: {exc}") from None
        opts = cls(n=checks.integer(v["n"], w + "n", 1, MAX_QUERIES), seed=checks.integer(v["seed"], w + "seed", 0),
                   height_offset=checks.in_range(v["height_offset"], -MAX_HEIGHT_OFFSET_M, MAX_HEIGHT_OFFSET_M,
                                                 w + "height_offset"),
                   fov=checks.in_range(v["fov"], 0, 180, w + "fov", lo_open=True, hi_open=True),
                   edge_drop=checks.in_range(v["edge_drop"], 0, 1, w + "edge_drop"),
                   edge_add=checks.in_range(v["edge_add"], 0, 1, w + "edge_add"),
                   occluders=checks.integer(v["occluders"], w + "occluders", 0, corrupt.MAX_OCCLUDERS),
                   seeds=checks.integer(v["seeds"], w + "seeds", 0, MAX_SEEDS), search=v["search"])
        corrupt.Corruption(opts.edge_drop, opts.edge_add, opts.occluders)
        return opts

    def key(self, *names: str) -> str:
        """A short hash of the named settings: the name of an input made from them (queries, query sets), so
        that changed settings make new inputs and a file made with other settings is never reused."""
        return json_digest({k: getattr(self, k) for k in names})


def query_sets(aoi_dir: Path, dataset_dir: Path, root: Path, opts: LocalizationOptions) -> dict[str, Path]:
    """Render (or reuse) the four query datasets under ``root``; returns their folders by set name."""
    camera = dataset_camera(open_dataset(dataset_dir))
    size, fov = (camera.width, camera.height), camera.fov_deg
    bundle = read_bundle(aoi_dir)
    root.mkdir(parents=True, exist_ok=True)
    draw = ("n", "seed")  # every input is named after the settings that made it
    poses = root / f"queries-{opts.key(*draw)}.parquet"
    if not poses.is_file():
        queries.write_query_poses(aoi_dir, poses, opts.n, seed=opts.seed)
    higher = root / f"queries_higher-{opts.key(*draw, 'height_offset')}.parquet"
    if not higher.is_file():
        table = queries.read_pose_table(poses, bundle)
        table["z"] = table["z"] + opts.height_offset
        queries.write_poses(table[[c for c in table.columns if c in queries.COLUMNS]], bundle, higher)
    sets = {"clean": root / f"clean-{opts.key(*draw)}", "height": root / f"height-{opts.key(*draw, 'height_offset')}",
            "fov": root / f"fov-{opts.key(*draw, 'fov')}",
            "corrupted": root / f"corrupted-{opts.key(*draw, 'edge_drop', 'edge_add', 'occluders')}"}
    for name, pose_file, f in (("clean", poses, fov), ("height", higher, fov), ("fov", poses, opts.fov)):
        if not (sets[name] / "render.json").is_file():
            render_aoi(aoi_dir, sets[name], image_size_px=size, fov_deg=f, poses=pose_file, progress=False)
    if not (sets["corrupted"] / "render.json").is_file():
        spec = corrupt.Corruption(opts.edge_drop, opts.edge_add, int(opts.occluders))
        corrupt.corrupt_dataset(sets["clean"], sets["corrupted"], spec, seed=opts.seed)
    return sets


def _retrieval_only(loc: Localizer, queries_dir: Path) -> dict[str, Any]:
    """The top-1 retrieval's pose as the answer (no network, no refinement)."""
    ds = open_dataset(queries_dir)
    q, _ = select_queries(ds, None, None)
    views = q["view"].to_numpy()
    factor = reduction_factor(store_size(ds), (loc.image_hw[1], loc.image_hw[0]))
    images = LeanViews(ds, views, None, loc.channels, factor).images(np.arange(len(views)))
    loc.database()  # the index is built once, not a per-query cost
    t = time.perf_counter()
    top = loc.retrieve(images, 1)[:, 0]
    ms = np.full(len(views), 1e3 * (time.perf_counter() - t) / max(len(views), 1))
    true = {c: q[c].to_numpy(np.float64) for c in ("x", "y", "yaw_deg", "pitch_deg")}
    pred = {"x": top[:, 0], "y": top[:, 1], "yaw_deg": top[:, 2], "pitch_deg": top[:, 3]}
    return locate_metrics(true, pred, ms)


def run_localization(run_dir: str | Path, aoi_dir: str | Path, dataset_dir: str | Path, root: str | Path,
                     opts: LocalizationOptions | None = None, *, progress: bool = False) -> dict[str, Any]:
    """The experiment (module doc); results in ``root/localization.json``, reused while the settings match."""
    opts = opts or LocalizationOptions()
    run_dir, aoi_dir, dataset_dir, root = Path(run_dir), Path(aoi_dir), Path(dataset_dir), Path(root)
    cached = read_json(root / RESULT_JSON, missing_ok=True)
    if cached and cached.get("options") == asdict(opts) and cached.get("run") == str(run_dir):
        return cached
    t0 = time.perf_counter()
    sets = query_sets(aoi_dir, dataset_dir, root, opts)
    base = search_preset(opts.search)
    train_fov = dataset_camera(open_dataset(dataset_dir)).fov_deg
    rows: dict[str, dict[str, Any]] = {}
    localizers: dict[Any, Localizer] = {}  # one per query camera: the network, scene and retrieval database once
    for name, qdir in sets.items():
        camera = dataset_camera(open_dataset(qdir))
        if camera not in localizers:
            localizers[camera] = Localizer(run_dir, aoi_dir, camera=camera, refine="local",
                                           config=replace(base, seeds=opts.seeds))
        loc = localizers[camera]
        res: dict[str, Any] = {}
        full = localize_dataset(run_dir, qdir, localizer=loc, progress=progress)
        res["network + retrieval + refine"] = full["metrics"]
        res["network"] = full["metrics"]["network"]
        no_retrieval = loc.with_config(replace(base, seeds=0))
        res["network + refine"] = localize_dataset(run_dir, qdir, localizer=no_retrieval,
                                                   progress=progress)["metrics"]
        res["retrieval"] = _retrieval_only(loc, qdir)
        if name == "clean":
            write_outputs(root / "clean_located", full["predictions"], full["metrics"])
        rows[name] = {m: {k: res[m].get(k) for k in (*COLUMNS, "n", "within_2m")} for m in METHODS}
        log.info("localization %s: %s", name, ", ".join(
            f"{m} {rows[name][m]['within_5m']:.2f}" for m in METHODS))
    labels = {k: v.format(**asdict(opts), train_fov=train_fov) for k, v in QUERY_SETS.items()}
    doc = {"options": asdict(opts), "run": str(run_dir), "aoi": str(aoi_dir), "labels": labels, "rows": rows,
           "seconds": round(time.perf_counter() - t0, 1)}
    fig = root / "localization.png"
    try:
        figure_from_outputs(aoi_dir, sets["clean"], root / "clean_located", fig)
        doc["figure"] = str(fig)
    except CityGeoError as exc:  # no valid query: the table says so
        log.warning("localization figure: %s", exc)
    write_json(root / RESULT_JSON, doc)
    return doc


def localization_markdown(doc: dict[str, Any], figure: str | None = None) -> str:
    """The section's text: one table per query set, the methods as rows."""
    o = doc["options"]
    parts = [f"{o['n']} random off-grid poses over the AOI's free space (outside the footprints, yaw uniform, "
             "pitch over the grid's range), rendered; the valid views among them (the grid's rules: n below) are "
             "the queries. The network is the one trained with true poses; refinement "
             "renders hypotheses around the seeds and keeps the best by edge F-score within 1 px plus faces IoU "
             f"({o['seeds']} retrieval seeds for the last row). ms/query: the network's and retrieval's share of "
             "the set plus the query's own search, on this machine."]
    head = "| method | within 1 m | within 5 m | median xy error (m) | median yaw error (°) | ms/query |"
    for name, rows in doc["rows"].items():
        parts.append(f"**{doc['labels'].get(name, name)}** (n = {rows['network'].get('n')})\n\n{head}\n"
                     "|---|---|---|---|---|---|\n" + "\n".join(
                         f"| {m} | " + " | ".join(_fmt(rows[m].get(c), c) for c in COLUMNS) + " |" for m in METHODS))
    if figure:
        parts.append(f"![A query, its best hypothesis and the score over x, y around the truth]({figure})")
    return "\n\n".join(parts) + "\n"


def _fmt(v: Any, key: str) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    if key == "ms_per_query":
        return f"{v:.0f}"
    return f"{v:.2f}"
