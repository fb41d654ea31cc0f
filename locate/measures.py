"""The measures of localization answers against the truth (``metrics.json`` of ``citygeo locate``).

:func:`locate_metrics`: n, within_1m / within_2m / within_5m (share of queries with a position error below
1, 2, 5 m), xy_err_median_m, xy_err_mean_m, yaw_err_median_deg, pitch_err_median_deg, ms_per_query (wall
time per query: the network and retrieval of the whole set divided by n, plus the query's own refinement);
:mod:`locate.run` adds ``network``, the same for an AOI run's network alone. For a grid dataset's split
(:func:`paper_metrics`; train: tasks A/B's 1nn and 3nn; test: task C's D<1 / D<3 in 2D and 4D, see
:mod:`learn.metrics`) those measures too, for both.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pandas as pd

from learn.metrics import Grid, NearestGridPose, per_view, pose_errors, summarize

METRIC_KEYS = ("n", "within_1m", "within_2m", "within_5m", "xy_err_median_m", "xy_err_mean_m",
               "yaw_err_median_deg", "pitch_err_median_deg", "ms_per_query")
PAPER_KEYS = ("1nn", "3nn", "D<1_2d", "D<3_2d", "D<1_4d", "D<3_4d")
SUMMARY_KEYS = ("n", "within_1m", "within_5m", "xy_err_median_m", "yaw_err_median_deg", "localized_share",
                "precision_5m", "ms_per_query")
"""The measures of the one line ``citygeo locate`` prints (:func:`summary_line`)."""


def locate_metrics(true: dict[str, np.ndarray], pred: dict[str, np.ndarray], ms: np.ndarray) -> dict[str, Any]:
    """The localization measures of answers against the truth: shares within 1, 2, 5 m, errors, time.

    Parameters
    ----------
    true : dict of str to numpy.ndarray
        The true ``x``, ``y``, ``yaw_deg``, ``pitch_deg`` of each query.
    pred : dict of str to numpy.ndarray
        The answers, same keys.
    ms : numpy.ndarray
        The wall time per query in milliseconds.

    Returns
    -------
    dict
        ``n``, ``within_1m``, ``within_2m``, ``within_5m``, ``xy_err_median_m``, ``xy_err_mean_m``,
        ``yaw_err_median_deg``, ``pitch_err_median_deg`` and ``ms_per_query``.
    """
    n = len(true["x"])
    if n == 0:
        return {k: None for k in METRIC_KEYS} | {"n": 0}
    e = pose_errors(true, pred)
    xy = e["xy_m"]
    return {"n": int(n), "within_1m": float(np.mean(xy < 1)), "within_2m": float(np.mean(xy < 2)),
            "within_5m": float(np.mean(xy < 5)), "xy_err_median_m": float(np.median(xy)),
            "xy_err_mean_m": float(np.mean(xy)), "yaw_err_median_deg": float(np.median(e["yaw_deg"])),
            "pitch_err_median_deg": float(np.median(e["pitch_deg"])), "ms_per_query": float(np.mean(ms))}


def paper_metrics(aoi: dict[str, Any], poses: pd.DataFrame, queries: pd.DataFrame, split: str,
                  pred: dict[str, np.ndarray]) -> dict[str, Any]:
    """The paper's measures of answers to grid queries of ``split`` (``poses``: the grid dataset's table)."""
    grid = Grid.from_aoi(aoi)
    true = {k: queries[k].to_numpy(np.float64) for k in ("x", "y", "yaw_deg", "pitch_deg")}
    matcher = true_ids = None
    if split == "train":
        ref = poses[(poses["split"].astype(str) == "train") & poses["valid"].astype(bool) & (poses["view"] >= 0)]
        matcher = NearestGridPose(grid, grid.units(*(ref[k].to_numpy() for k in true)), ref["pose"].to_numpy())
        true_ids = queries["pose"].to_numpy()
    s = summarize(per_view(grid, true, pred, matcher, true_ids))
    return {k: s[k] for k in PAPER_KEYS if s.get(k) is not None}


def summary_line(metrics: dict[str, Any]) -> str:
    """One JSON line of the main measures, an AOI network's alone under ``network``."""
    out = {k: metrics.get(k) for k in SUMMARY_KEYS}
    if "network" in metrics:
        out["network"] = {k: metrics["network"].get(k) for k in SUMMARY_KEYS if k in metrics["network"]}
    return json.dumps(out)
