"""A query set over an index: :func:`locate.run.locate_dataset`, the one run driver, over the index's map.

:func:`localize_index_dataset` keeps the index's call (``prior`` / ``radius`` / ``no_prior``, a
:class:`locate.index.citywide.CityLocalizer` to reuse); :func:`query_images` and :func:`answers_frame` are
what the index build's calibration stage reads (lean views and a table of their answers and features).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from locate.confidence import FEATURES
from locate.index.citywide import CityAnswer, CityConfig, CityLocalizer
from locate.priors import GPS_COLUMNS, Prior
from locate.run import valid_queries
from render.store import LeanDataset, dataset_camera, open_dataset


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
        rows["yaw_err_deg"] = np.abs((yaw - rows["yaw_deg"] + 180.0) % 360.0 - 180.0)
    rows.update(ms=[1e3 * a.seconds for a in answers], hypotheses=[a.hypotheses for a in answers],
                prior_used=[a.prior is not None for a in answers])
    for k in FEATURES:
        rows[k] = [a.features.get(k, np.nan) for a in answers]
    out = pd.DataFrame(rows)
    for c in GPS_COLUMNS:
        if c in q.columns:
            out[c] = q[c].to_numpy()
    return out


def localize_index_dataset(index_dir: str | Path, queries_dir: str | Path, out_dir: str | Path | None = None, *,
                           prior: Prior | None = None, radius: float | None = None, no_prior: bool = False,
                           limit: int | None = None, config: CityConfig | None = None, progress: bool = False,
                           localizer: CityLocalizer | None = None, **flags: Any) -> dict[str, Any]:
    """Locate every valid view of ``queries_dir`` over the index (:func:`locate.run.locate_dataset`); returns
    ``{"metrics", "predictions", "located"}`` and writes them to ``out_dir`` when given. ``flags``: the camera
    unknowns (``fov_range``, ``roll``, ``height``, ``score``)."""
    from locate.api import open_map
    from locate.run import locate_dataset

    if localizer is None:
        localizer = CityLocalizer(index_dir, camera=dataset_camera(open_dataset(queries_dir)), config=config)
    m = open_map(index_dir, backend=localizer)
    return locate_dataset(m, queries_dir, out_dir, prior=prior, radius=radius, no_prior=no_prior, limit=limit,
                          progress=progress, **flags)
