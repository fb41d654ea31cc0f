"""Localizing a query dataset: every valid view, its answer, and the outputs of ``citygeo locate``.

:func:`localize_dataset` reads a query dataset (``citygeo render [--poses]``, ``citygeo corrupt``; its
camera by :func:`render.store.dataset_camera`), localizes each valid view with a
:class:`locate.localizer.Localizer` and writes ``predictions.parquet`` (GeoParquet, :data:`PRED_COLUMNS`: the
truth where known, the network's answer ``prior_*``, the answer ``pred_*``, its score and milliseconds; each
position with its WGS84 ``lat, lon``, each yaw with its ``heading_deg``, clockwise from north; a point geometry
at the answer in the AOI's CRS: :func:`citygeo.geoparquet.prediction_frame`) and
``metrics.json`` (:mod:`locate.measures`, plus the search settings, the camera and the timings).
"""

from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from citygeo.errors import CityGeoError
from citygeo.geoparquet import prediction_frame, write_geoparquet
from citygeo.io import OutputKind, check_output_dir, output_dir, read_json, write_json
from learn.data import LeanViews, check_channels, reduction_factor, store_size
from learn.runtime import auto_threads, restores_torch_threads, set_threads
from locate.localizer import Localizer, check_same_aoi
from locate.measures import locate_metrics, paper_metrics
from locate.search import POSE_COLUMNS, Answer, SearchConfig, full_poses
from render.label_sets import ROLES, LabelSet, roles_of
from render.query_images import masks_from_roles, plan_fit
from render.store import DEPTH_MAX, LeanDataset, dataset_camera, open_dataset
from render.verify import verify_chunks

PRED_COLUMNS = ("view", "x", "y", "lat", "lon", "yaw_deg", "heading_deg", "pitch_deg",
                "prior_x", "prior_y", "prior_lat", "prior_lon", "prior_yaw_deg", "prior_heading_deg", "prior_pitch_deg",
                "pred_x", "pred_y", "pred_lat", "pred_lon", "pred_yaw_deg", "pred_heading_deg", "pred_pitch_deg",
                "score", "ms", "geometry")
"""The columns of ``predictions.parquet`` in file order, where the queries' true poses are known (without them
the first group, ``x`` to ``pitch_deg``, is absent; the searched camera columns come before ``geometry``)."""
SEARCHED_COLUMNS = {"z": "pred_z", "roll_deg": "pred_roll_deg", "fov_deg": "pred_fov_deg"}
"""Answer columns added where the search estimated them (``--height``, ``--roll``, ``--fov-range``), each after
the truth's column where the query table has one (``z``, ``roll_deg``, ``fov_deg``)."""
METRICS = "metrics.json"
"""The metrics file of a locate output folder (beside ``predictions.parquet``)."""
LOCATE_FIGURES = tuple(f"locate.{fmt}" for fmt in ("png", "pdf", "svg"))
"""``citygeo locate --plot``'s figure in the output folder (its default place)."""


def valid_queries(poses: pd.DataFrame, root: Path, limit: int | None, where: str = "") -> pd.DataFrame:
    """The valid rendered rows of a query table in view order, at most ``limit`` of them spread evenly over it
    (``where``: the part of the dataset meant, for the error when none is valid)."""
    q = poses[poses["valid"].astype(bool) & (poses["view"] >= 0)].sort_values("view").reset_index(drop=True)
    if len(q) == 0:
        raise CityGeoError(f"{root}: no valid query views{where}")
    if limit is not None:
        if limit < 1:
            raise CityGeoError(f"--limit {limit}: must be at least 1")
        if limit < len(q):
            q = q.iloc[np.unique(np.linspace(0, len(q) - 1, limit).round().astype(np.int64))].reset_index(drop=True)
    return q

def select_queries(ds: LeanDataset, split: str | None, limit: int | None) -> tuple[pd.DataFrame, str | None]:
    """The valid rendered views of a query dataset (and the grid split they come from, if any).

    Parameters
    ----------
    ds : LeanDataset
        The opened query dataset (:func:`render.open_dataset`).
    split : str or None
        For a grid dataset: ``train``, ``test`` (the default) or ``all``; must be None or ``all`` otherwise.
    limit : int or None
        Only this many queries, spread evenly over the valid ones.

    Returns
    -------
    (pandas.DataFrame, str or None)
        The query rows (sorted by view) and the grid split (None for a pose-table dataset).

    Raises
    ------
    CityGeoError
        A bad split or limit, no valid query views, or some pose columns missing or non-finite.
    """
    p = ds.poses
    is_grid = "split" in p.columns and set(p["split"].astype(str).unique()) <= {"train", "test"}
    if is_grid:
        split = split or "test"
        if split not in ("train", "test"):
            raise CityGeoError(f"--split {split!r}: use train or test for a grid dataset")
        p = p[p["split"].astype(str) == split]
    elif split not in (None, "all"):
        raise CityGeoError(f"--split {split}: {ds.root} is not a grid dataset (no train/test split)")
    q = valid_queries(p, ds.root, limit, f" in split {split!r}" if is_grid else "")
    truth = [c for c in ("x", "y", "yaw_deg", "pitch_deg") if c in q.columns]
    if truth and len(truth) < 4:
        raise CityGeoError(f"{ds.root}: the query table has only some pose columns ({', '.join(truth)})")
    for c in truth:
        bad = ~np.isfinite(q[c].to_numpy(np.float64))
        if bad.any():
            raise CityGeoError(f"{ds.root}: {int(bad.sum())} query pose(s) have a missing or non-finite {c}")
    return q, (split if is_grid else None)


@restores_torch_threads
def localize_dataset(run_dir: str | Path, queries_dir: str | Path, out_dir: str | Path | None = None, *,
                     aoi_dir: str | Path | None = None, refine: str = "local", seeds: int | None = None,
                     split: str | None = None, limit: int | None = None, config: SearchConfig | None = None,
                     device: str = "cpu", progress: bool = True, localizer: Localizer | None = None
                     ) -> dict[str, Any]:
    """Localize every valid view of a query dataset: the network's answer and seeds, refined by render and compare.

    Parameters
    ----------
    run_dir : str or Path
        The training run (``citygeo train``).
    queries_dir : str or Path
        The query dataset (``citygeo render``, ``render --poses``, ``citygeo corrupt``).
    out_dir : str or Path, optional
        Where to write ``predictions.parquet`` (GeoParquet) and ``metrics.json`` (built aside and moved into
        place); nothing is written without it.
    aoi_dir : str or Path, optional
        The AOI bundle to search in (default: the run's own).
    refine : {"local", "none"}
        ``local``: render-and-compare search around the seeds; ``none``: the network's answer alone.
    seeds : int, optional
        Retrieval seeds besides the network's answer (default: the search config's).
    split : str, optional
        For a grid dataset: ``train`` or ``test`` (default ``test``, the mid-points).
    limit : int, optional
        Only this many queries, spread over the set.
    config : SearchConfig, optional
        The search schedule (see :func:`locate.search_preset`).
    device : str
        The network's device.
    progress : bool
        Show a progress bar (it switches itself off where stderr is not a terminal).
    localizer : Localizer, optional
        A localizer already built (the network and retrieval database load once across calls).

    Returns
    -------
    dict
        ``metrics`` (``n``, within 1 / 2 / 5 m, median errors, ms per query, ``prior``: the same for the network
        alone, and the paper's measures for a grid split), ``predictions`` (a GeoDataFrame, the table written)
        and ``answers`` (one :class:`locate.search.Answer` per query).

    Raises
    ------
    CityGeoError
        A missing run, AOI or dataset, an AOI other than the run's, no valid queries, a bad split or limit, a
        query table with missing or non-finite poses, or an output folder that is not a locate output.
    """
    inputs = [run_dir, queries_dir, aoi_dir]
    if out_dir is not None:
        _check_out(Path(out_dir), inputs)
    ds = open_dataset(queries_dir)
    camera = dataset_camera(ds)
    config = replace(config or SearchConfig())
    if seeds is not None:
        if seeds < 0:
            raise CityGeoError(f"--seeds {seeds}: must be 0 or more")
        config.seeds = int(seeds)
    if localizer is None:
        localizer = Localizer(run_dir, aoi_dir, camera=camera, refine=refine, config=config, device=device)
    loc = localizer
    check_same_aoi(ds.meta.get("aoi", {}), loc.aoi, f"the query dataset {ds.root}", f"the run {run_dir}")
    queries, grid_split = select_queries(ds, split, limit)
    check_channels(ds, "+".join(loc.channels))
    if loc.refine == "local":
        check_channels(ds, "edges+faces")
    if loc.device.type == "cpu":
        set_threads(auto_threads())
    factor = reduction_factor(store_size(ds), (loc.image_hw[1], loc.image_hw[0]))
    t0 = time.perf_counter()
    views = queries["view"].to_numpy()
    verify_chunks(ds, sorted(set(loc.channels) | ({"edges", "faces"} if loc.refine == "local" else set())), views)
    images = LeanViews(ds, views, None, loc.channels, factor).images(np.arange(len(views)))
    read_s = time.perf_counter() - t0
    db_s = 0.0
    if loc.refine == "local" and loc.config.seeds > 0:
        t = time.perf_counter()
        loc.database()  # the retrieval index: built once, not a per-query cost
        db_s = time.perf_counter() - t
    t1 = time.perf_counter()
    prior = loc.predict(images)
    retrieved = loc.retrieve(images, loc.config.seeds) if loc.refine == "local" else np.zeros((len(views), 0, 4))
    shared_s = time.perf_counter() - t1
    edges = faces = unknown = sky = None
    kind = "labels" if ds.has("labels") else "lean"
    if kind == "labels":  # a label map is the query, as for a photo: its masks, not the stored lean images
        edges, faces, sky, unknown = label_queries(ds, views)
        x = np.concatenate([loc.network_input({"edges": edges[i], "faces": faces[i]}) for i in range(len(views))])
        prior = loc.predict(x)
        retrieved = loc.retrieve(x, loc.config.seeds) if loc.refine == "local" else retrieved
    elif loc.refine == "local":
        edges, faces = ds.read("edges", views), ds.read("faces", views)
        if ds.has("unknown"):
            unknown = ds.read("unknown", views)
        if loc.config.score == "silhouette":
            sky = depth_sky(ds, views, faces)
    answers: list[Answer] = []
    cpu0 = time.process_time()
    bar = None
    if progress:
        bar = tqdm(total=len(views), desc="locate", unit="query", leave=False, disable=None)
    for i in range(len(views)):
        seeds_i = np.concatenate([prior[i:i + 1], retrieved[i]], axis=0)
        if loc.refine == "local":
            answers.append(loc.localize(edges[i], faces[i], seeds_i, unknown=None if unknown is None else unknown[i],
                                        sky=None if sky is None else sky[i]))
        else:
            answers.append(Answer(full_poses(prior[i], loc.camera_height, loc.camera.fov_deg)[0], float("nan"), 0,
                                  0.0, seeds_i))
        if bar is not None:
            bar.update()
    if bar is not None:
        bar.close()
    cpu_s = time.process_time() - cpu0
    ms = np.array([1e3 * (a.seconds + shared_s / len(views)) for a in answers])
    pred_pose = np.stack([a.pose for a in answers])
    pred = {"x": pred_pose[:, 0], "y": pred_pose[:, 1], "yaw_deg": pred_pose[:, 2] % 360.0,
            "pitch_deg": pred_pose[:, 3]}
    prior_d = {"x": prior[:, 0], "y": prior[:, 1], "yaw_deg": prior[:, 2], "pitch_deg": prior[:, 3]}
    rows: dict[str, Any] = {"view": views}
    has_truth = all(c in queries.columns for c in ("x", "y", "yaw_deg", "pitch_deg"))
    if has_truth:
        rows.update({c: queries[c].to_numpy(np.float64) for c in ("x", "y", "yaw_deg", "pitch_deg")})
    rows.update({f"prior_{k}": v for k, v in prior_d.items()})
    rows.update({f"pred_{k}": v for k, v in pred.items()})
    rows.update(score=np.array([a.score for a in answers], np.float64), ms=ms)
    searched = searched_columns(loc.config)
    truth_extra = extra_truth(queries, camera, searched)
    for col in searched:
        if col in truth_extra:
            rows[col] = truth_extra[col]
        rows[SEARCHED_COLUMNS[col]] = pred_pose[:, POSE_COLUMNS.index(col)]
    meta = loc.bundle.meta
    predictions = prediction_frame(pd.DataFrame(rows), meta.get("crs_wkt") or meta.get("crs"))
    prior_ms = np.full(len(views), 1e3 * shared_s / len(views))
    metrics: dict[str, Any]
    if has_truth:
        true = {c: queries[c].to_numpy(np.float64) for c in ("x", "y", "yaw_deg", "pitch_deg")}
        metrics = locate_metrics(true, pred, ms)
        metrics.update(camera_errors(truth_extra, {c: pred_pose[:, POSE_COLUMNS.index(c)] for c in searched}))
        metrics["prior"] = locate_metrics(true, prior_d, prior_ms)
        if grid_split is not None:
            metrics.update(paper_metrics(ds.meta["aoi"], ds.poses, queries, grid_split, pred))
            metrics["prior"].update(paper_metrics(ds.meta["aoi"], ds.poses, queries, grid_split, prior_d))
    else:
        metrics = {"n": len(views), "ms_per_query": float(np.mean(ms)),
                   "prior": {"n": len(views), "ms_per_query": float(np.mean(prior_ms))}}
    metrics.update({
        "refine": loc.refine, "split": grid_split, "queries": str(ds.root), "run": str(loc.run_dir),
        "hypotheses_per_query": float(np.mean([a.hypotheses for a in answers])),
        "refine_cpu_ms_per_query": round(1e3 * cpu_s / len(views), 1),  # all threads: robust to a shared machine
        "load_average": round(os.getloadavg()[0], 2),
        "read_s": round(read_s, 3), "network_and_retrieval_s": round(shared_s, 3), "database_s": round(db_s, 3),
        "camera": [camera.width, camera.height, camera.fov_deg], "search": loc.config.as_dict(),
        "query_kind": kind, "score_mode": loc.config.score or ("silhouette" if kind == "labels" else "lean"),
        "searched": list(searched),
        "corruption": ds.meta.get("corruption"),
    })
    if out_dir is not None:
        write_outputs(out_dir, predictions, metrics, inputs)
    return {"metrics": metrics, "predictions": predictions, "answers": answers}


def searched_columns(config: SearchConfig) -> tuple[str, ...]:
    """The camera columns a search estimates (``z``, ``roll_deg``, ``fov_deg``)."""
    on = {"z": config.height, "roll_deg": config.roll, "fov_deg": config.fov_range is not None}
    return tuple(c for c, v in on.items() if v)


def extra_truth(queries: pd.DataFrame, camera: Any, searched: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The true height, roll and field of view of the queries, where known (a pose table's columns; roll 0
    and the dataset camera's field of view where the table has none)."""
    out: dict[str, np.ndarray] = {}
    n = len(queries)
    for col in searched:
        if col in queries.columns:
            out[col] = queries[col].to_numpy(np.float64)
        elif col == "roll_deg":
            out[col] = np.zeros(n)
        elif col == "fov_deg":
            out[col] = np.full(n, float(camera.fov_deg))
    return out


def camera_errors(true: dict[str, np.ndarray], pred: dict[str, np.ndarray]) -> dict[str, float]:
    """Median absolute errors of the searched camera columns: ``z_err_median_m``, ``roll_err_median_deg``,
    ``fov_err_median_deg``."""
    names = {"z": "z_err_median_m", "roll_deg": "roll_err_median_deg", "fov_deg": "fov_err_median_deg"}
    return {names[c]: float(np.median(np.abs(pred[c] - true[c]))) for c in pred if c in true and len(true[c])}


def label_queries(ds: LeanDataset, views: np.ndarray) -> tuple[np.ndarray, ...]:
    """Edges, faces, sky and unknown (n, h, w) uint8 of a dataset's label maps (``labels`` in the label set its
    render.json names), as a photo's label map gives them (:func:`render.query_images.masks_from_roles`)."""
    table = (ds.meta.get("labels") or {}).get("roles")
    if not isinstance(table, dict):
        raise CityGeoError(f"{ds.root}: the store has label maps but render.json names no label set (labels.roles)")
    ls = LabelSet(str(ds.meta["labels"].get("label_set", "dataset")),
                  {int(i): ROLES.index(r) for r in ROLES for i in table.get(r, [])})
    labels = ds.read("labels", views)
    out = [np.zeros(labels.shape, np.uint8) for _ in range(4)]
    h, w = labels.shape[1:]
    fit = plan_fit((w, h), (w, h))
    for i in range(len(views)):
        m = masks_from_roles(roles_of(labels[i], ls, f"{ds.root} view {views[i]}"), fit)
        out[0][i], out[1][i], out[2][i] = m.edges, m.faces, m.sky
        if m.unknown is not None:
            out[3][i] = m.unknown
    return tuple(out)


def depth_sky(ds: LeanDataset, views: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Sky (n, h, w) uint8 of rendered views: depth at the far value and not a face."""
    if not ds.has("depth"):
        raise CityGeoError(f"{ds.root}: --score silhouette needs the sky: a dataset with depth images or label maps")
    return ((ds.read("depth", views) >= DEPTH_MAX) & (faces == 0)).astype(np.uint8)


def is_locate_output(folder: Path) -> bool:
    """A locate output made before output markers: metrics.json of a localization, and no run config."""
    m = read_json(Path(folder) / "metrics.json", missing_ok=True)
    run_config = (Path(folder) / "config.json").exists()
    return isinstance(m, dict) and {"refine", "queries", "run"} <= set(m) and not run_config


LOCATE_KIND = OutputKind("locate", "a locate output", ("predictions.parquet", "predictions.gpkg", METRICS,
                                                      *LOCATE_FIGURES), legacy=is_locate_output)
"""The output rule's kind of a ``citygeo locate`` folder (:mod:`citygeo.io`)."""


def _check_out(out: Path, inputs: list[Any] | tuple[Any, ...] = ()) -> Path:
    return check_output_dir(out, LOCATE_KIND, inputs)


def write_outputs(out_dir: str | Path, predictions: Any, metrics: dict[str, Any],
                  inputs: list[Any] | tuple[Any, ...] = ()) -> Path:
    """Write a localization's outputs: ``predictions.parquet`` (GeoParquet) and ``metrics.json``.

    Parameters
    ----------
    out_dir : str or Path
        The output folder, replaced whole (built aside and moved into place; the output rule of
        :mod:`citygeo.io`: never onto or around ``inputs``, never a folder that is not a locate output).
    predictions : geopandas.GeoDataFrame
        The prediction table (:func:`citygeo.geoparquet.prediction_frame`'s: points at the answers, lat/lon,
        headings).
    metrics : dict
        The measures (:func:`locate_metrics` and the run's settings).
    inputs : list or tuple
        The paths the outputs must not land on or around (the run, the queries, the AOI).

    Returns
    -------
    Path
        The folder written.

    Raises
    ------
    CityGeoError
        ``out_dir`` is a file, an input, or a folder that is not a locate output.
    """
    out = Path(out_dir)
    with output_dir(out, LOCATE_KIND, inputs) as tmp:
        write_geoparquet(predictions, tmp / "predictions.parquet")
        write_json(tmp / METRICS, metrics)
    return out
