"""Localizing a query dataset over an index: ``citygeo locate INDEX QUERIES -o OUT``.

Every valid view of QUERIES (rendered over the same index: ``citygeo render INDEX --poses``, or
``citygeo corrupt`` of it) is located by :class:`locate.index.citywide.CityLocalizer`, with the priors of
:mod:`locate.priors` (flags for all, else the table's ``gps_*`` columns, unless ``no_prior``). Outputs:

* ``OUT/predictions.parquet``: GeoParquet, one row per query, the point geometry of the answer in the
  index's CRS (:data:`PRED_COLUMNS`): the truth where known (``x, y, yaw_deg, pitch_deg``), the answer
  (``pred_x, pred_y, pred_yaw_deg, pred_heading_deg, pred_pitch_deg, pred_lat, pred_lon``), ``tile``,
  ``score``, ``confidence``, ``localized``, the features of the confidence, the errors, ``ms``,
  ``prior_used`` and the query's ``gps_*`` columns as given;
* ``OUT/metrics.json``: :func:`locate.measures.locate_metrics` plus ``localized_share``, ``precision_5m``
  (within 5 m among the localized answers), ``wrong_confident_share`` (answers more than 5 m off that
  were localized anyway: the worst outcome), ``recall_at`` (the retrieval's recall@1/5/25 within 5 m),
  the search settings, the load average and timings.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from citygeo.angles import angle_diff_deg, heading_from_yaw
from citygeo.crs import to_wgs84
from citygeo.errors import CityGeoError
from citygeo.geoparquet import write_geoparquet
from citygeo.index_meta import index_crs, same_index
from citygeo.io import check_output_dir, output_dir, write_json
from learn.place_index import recall_at_k
from locate.confidence import FEATURES
from locate.index.citywide import CityAnswer, CityConfig, CityLocalizer
from locate.measures import locate_metrics
from locate.priors import GPS_COLUMNS, Prior, column_priors
from locate.run import LOCATE_KIND, valid_queries
from render.store import LeanDataset, dataset_camera, open_dataset

PRED_COLUMNS = ("view", "x", "y", "yaw_deg", "pitch_deg", "pred_x", "pred_y", "pred_yaw_deg", "pred_heading_deg",
                "pred_pitch_deg", "pred_lat", "pred_lon", "tile", "score", "confidence", "localized", "xy_err_m",
                "yaw_err_deg", "ms", "prior_used", *FEATURES)


def query_images(ds: LeanDataset, limit: int | None) -> tuple[pd.DataFrame, np.ndarray, np.ndarray]:
    """The valid views of a query dataset (at most ``limit``, spread over it), their edges and faces."""
    q = valid_queries(ds.poses, ds.root, limit)
    v = q["view"].to_numpy()
    return q, ds.read("edges", v), ds.read("faces", v)


def answers_frame(q: pd.DataFrame, answers: list[CityAnswer], loc: CityLocalizer) -> pd.DataFrame:
    """The predictions table of answers to the queries ``q`` (see the module doc)."""
    pose = np.stack([a.pose for a in answers]) if answers else np.zeros((0, 5))
    crs = index_crs(loc.meta)
    ok = np.isfinite(pose[:, 0])
    lon, lat = np.full(len(pose), np.nan), np.full(len(pose), np.nan)
    if ok.any():
        lon[ok], lat[ok] = to_wgs84(crs).transform(pose[ok, 0], pose[ok, 1])
    yaw = pose[:, 2] % 360.0
    rows: dict[str, Any] = {"view": q["view"].to_numpy()}
    truth = all(c in q.columns for c in ("x", "y", "yaw_deg", "pitch_deg"))
    if truth:
        rows.update({c: q[c].to_numpy(np.float64) for c in ("x", "y", "yaw_deg", "pitch_deg")})
    rows.update(pred_x=pose[:, 0], pred_y=pose[:, 1], pred_yaw_deg=yaw, pred_heading_deg=heading_from_yaw(yaw),
                pred_pitch_deg=pose[:, 3], pred_lat=lat, pred_lon=lon, tile=[a.tile for a in answers],
                score=[a.score for a in answers], confidence=np.array([a.confidence for a in answers], np.float64),
                localized=np.array([a.localized for a in answers], bool))
    if truth:
        rows["xy_err_m"] = np.hypot(pose[:, 0] - rows["x"], pose[:, 1] - rows["y"])
        rows["yaw_err_deg"] = angle_diff_deg(yaw, rows["yaw_deg"])
    rows.update(ms=[1e3 * a.seconds for a in answers], hypotheses=[a.hypotheses for a in answers],
                prior_used=[a.prior is not None for a in answers])
    for k in FEATURES:
        rows[k] = [a.features.get(k, np.nan) for a in answers]
    out = pd.DataFrame(rows)
    for c in GPS_COLUMNS:
        if c in q.columns:
            out[c] = q[c].to_numpy()
    return out


def recall_of(q: pd.DataFrame, answers: list[CityAnswer]) -> dict[str, float]:
    """recall@1/5/25 within 5 m of the retrieval stage (candidate views of each query)."""
    k = 25
    db = np.full((len(answers), k, 3), np.nan)
    for i, a in enumerate(answers):
        c = a.candidates[:k, :3]
        db[i, :len(c)] = c
    flat = db.reshape(-1, 3)
    rows = np.where(np.isfinite(flat[:, 0]), np.arange(len(flat)), -1).reshape(len(answers), k)
    return recall_at_k(rows, np.nan_to_num(flat[:, :2]), np.nan_to_num(flat[:, 2]),
                       q[["x", "y"]].to_numpy(np.float64), q["yaw_deg"].to_numpy(np.float64))


def localize_index_dataset(index_dir: str | Path, queries_dir: str | Path, out_dir: str | Path | None = None, *,
                           prior: Prior | None = None, radius: float | None = None, no_prior: bool = False,
                           limit: int | None = None, config: CityConfig | None = None, progress: bool = False,
                           localizer: CityLocalizer | None = None) -> dict[str, Any]:
    """Locate every valid view of ``queries_dir`` over the index (see the module doc); returns
    ``{"metrics", "predictions", "answers"}`` and writes them to ``out_dir`` when given."""
    if out_dir is not None:
        check_locate_output(Path(out_dir), [Path(index_dir), Path(queries_dir)])
    ds = open_dataset(queries_dir)
    loc = localizer or CityLocalizer(index_dir, camera=dataset_camera(ds), config=config)
    frame = ds.meta.get("aoi", {})
    if not same_index(frame, loc.meta):
        from pyproj import CRS

        theirs = frame.get("crs_wkt") or frame.get("crs")
        if theirs and not CRS.from_user_input(theirs).equals(index_crs(loc.meta)):
            raise CityGeoError(f"{ds.root}: its views are in {CRS.from_user_input(theirs).name}, the index {index_dir} "
                               f"is in {index_crs(loc.meta).name}; render the queries over this index")
        raise CityGeoError(f"{ds.root}: was not rendered over the index {index_dir}; render the queries with "
                           f"`citygeo render {index_dir} --poses ...`")
    q, edges, faces = query_images(ds, limit)
    if prior is not None:
        priors: list[Prior | None] = [prior] * len(q)
    elif no_prior:
        priors = [None] * len(q)
    else:
        priors = column_priors(loc.meta, q, radius)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(q), desc="locate", unit="query", leave=False, disable=None)
    t0 = time.perf_counter()
    c0 = time.process_time()
    try:
        answers = loc.localize(edges, faces, priors, progress=bar)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    pred = answers_frame(q, answers, loc)
    metrics = index_metrics(q, pred, answers)
    metrics.update({"queries": str(ds.root), "index": str(index_dir), "n_with_prior": int(pred["prior_used"].sum()),
                    "wall_s": round(wall, 3), "cpu_ms_per_query": round(1e3 * (time.process_time() - c0) / len(q), 1),
                    "load_average": round(os.getloadavg()[0], 2), "search": loc.config.as_dict(),
                    "threshold": loc.calibration.threshold, "calibrated": loc.calibration.fitted,
                    "corruption": ds.meta.get("corruption"),
                    "camera": [loc.camera.width, loc.camera.height, loc.camera.fov_deg]})
    if out_dir is not None:
        write_outputs(out_dir, pred, metrics, index_crs(loc.meta))
    return {"metrics": metrics, "predictions": pred, "answers": answers}


def index_metrics(q: pd.DataFrame, pred: pd.DataFrame, answers: list[CityAnswer]) -> dict[str, Any]:
    """The measures of ``metrics.json`` (see the module doc)."""
    loc = pred["localized"].to_numpy(bool)
    ms = pred["ms"].to_numpy(np.float64)
    out: dict[str, Any] = {"n": int(len(pred)), "localized_share": float(loc.mean()) if len(pred) else None,
                           "ms_per_query": float(ms.mean()) if len(pred) else None,
                           "hypotheses_per_query": float(pred["hypotheses"].mean()) if len(pred) else None}
    if "xy_err_m" in pred.columns:
        true = {c: q[c].to_numpy(np.float64) for c in ("x", "y", "yaw_deg", "pitch_deg")}
        p = {"x": pred["pred_x"].to_numpy(), "y": pred["pred_y"].to_numpy(), "yaw_deg": pred["pred_yaw_deg"].to_numpy(),
             "pitch_deg": pred["pred_pitch_deg"].to_numpy()}
        good = np.isfinite(p["x"])
        for k in p:
            p[k] = np.where(good, p[k], 1e9 if k in ("x", "y") else 0.0)
        out.update(locate_metrics(true, p, ms))
        near = pred["xy_err_m"].to_numpy() < 5.0
        out["localized_share"] = float(loc.mean())
        out["precision_5m"] = float(near[loc].mean()) if loc.any() else None
        out["wrong_confident_share"] = float((loc & ~near).mean())
        out["wrong_high_confidence_share"] = float(((pred["confidence"] >= 0.9) & ~near).mean())
        out["recall_at"] = recall_of(q, answers)
    return out


def check_locate_output(out: Path, inputs: list[Path]) -> Path:
    """``out`` is new, empty or a locate output (the output rule of :mod:`citygeo.io`: never an input, a folder
    holding one, a file or ``/``). Creates nothing."""
    return check_output_dir(out, LOCATE_KIND, inputs)


def write_outputs(out_dir: str | Path, pred: pd.DataFrame, metrics: dict[str, Any], crs: Any) -> Path:
    """``predictions.parquet`` (GeoParquet: the answers' points) and ``metrics.json``, the folder replaced whole."""
    import geopandas as gpd

    out = Path(out_dir)
    geo = gpd.GeoDataFrame(pred, geometry=gpd.points_from_xy(pred["pred_x"], pred["pred_y"]), crs=crs)
    with output_dir(out, LOCATE_KIND) as tmp:
        write_geoparquet(geo, tmp / "predictions.parquet")
        write_json(tmp / "metrics.json", metrics)
    return out
