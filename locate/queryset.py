"""The valid query views of a dataset: which rows of its pose table a run locates (:func:`select_queries`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from citygeo.errors import CityGeoError
from render.store import LeanDataset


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
