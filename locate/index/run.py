"""What the index build's calibration stage reads of a query set: its lean views (:func:`query_images`) and a
table of their answers and features (:func:`answers_frame`). A query set over an index is located by the one
run driver, :func:`locate.run.locate_dataset` (:func:`locate.run.localize_index_dataset` keeps the index's call).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from citygeo.angles import angle_diff_deg
from locate.confidence import FEATURES
from locate.index.citywide import CityAnswer, CityLocalizer
from locate.priors import GPS_COLUMNS
from locate.queryset import valid_queries
from render.store import LeanDataset


def query_images(ds: LeanDataset, limit: int | None) -> tuple[pd.DataFrame, np.ndarray, np.ndarray]:
    """The valid views of a query dataset (at most ``limit``, spread over it), their edges and faces."""
    q = valid_queries(ds.poses, ds.root, limit)
    v = q["view"].to_numpy()
    return q, ds.read("edges", v), ds.read("faces", v)


def answers_frame(q: pd.DataFrame, answers: list[CityAnswer], loc: CityLocalizer) -> pd.DataFrame:
    """A table of answers to the queries ``q``: the truth, the answer, ``tile``, ``score``, ``confidence``,
    ``localized``, the errors, ``ms``, ``prior_used``, the confidence features and the ``gps_*`` columns."""
    pose = np.stack([a.pose for a in answers]) if answers else np.zeros((0, 5))
    yaw = pose[:, 2] % 360.0
    rows: dict[str, Any] = {"view": q["view"].to_numpy()}
    truth = all(c in q.columns for c in ("x", "y", "yaw_deg", "pitch_deg"))
    if truth:
        rows.update({c: q[c].to_numpy(np.float64) for c in ("x", "y", "yaw_deg", "pitch_deg")})
    rows.update(pred_x=pose[:, 0], pred_y=pose[:, 1], pred_yaw_deg=yaw, pred_pitch_deg=pose[:, 3],
                tile=[a.tile for a in answers], score=[a.score for a in answers],
                confidence=np.array([a.confidence for a in answers], np.float64),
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
