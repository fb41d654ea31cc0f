"""The paper's evaluation measures, made precise.

Grid units. A pose ``(x, y, yaw, pitch)`` maps to ``u = ((x - x0) / step, (y - y0) / step,
yaw / yaw_step, pitch index)`` with the AOI's lower-left corner ``(x0, y0)``; the pitch index is
``(pitch - pitch_0) / pitch_step`` for evenly spaced pitch values (piecewise linear between uneven ones,
extrapolated with the end steps). Yaw is periodic with period ``n_yaw = 360 / yaw_step``; the other
three axes are not.

1nn / 3nn (geo-matching, tasks A and B). The reference set is every valid training-grid pose of the
dataset (valid, rendered, split ``train``). A prediction is a 1nn hit when the reference pose nearest
to it in grid units (Euclidean, yaw periodic) is the view's true pose, a 3nn hit when the true pose is
among the three nearest. For task B the true pose is the shuffled label the network was trained on.

D (geo-interpolation, task C). The hyper-cube of a pose is ``(floor(ux), floor(uy), floor(uyaw) mod
n_yaw, floor(upitch))``, with x, y and pitch clipped to the grid's cells (``0 .. n - 2``; a pose on the
last grid line or beyond belongs to the last cell). D is the Manhattan distance between the cubes of the
prediction and of the true pose, the yaw term cyclic (``min(|d|, n_yaw - |d|)``): 2D uses (x, y) only,
4D all four. ``D<1`` = same cube, ``D<3`` = distance at most 2.

ℓ2 errors: position distance in metres, yaw as the absolute wrapped difference in [0, 180], pitch as
the absolute difference, in degrees.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from citygeo.angles import angle_diff_deg
from citygeo.errors import CityGeoError

EPS = 1e-6  # grid-unit slack, so a pose on a grid line is not put in the cell below by rounding


@dataclass(frozen=True)
class Grid:
    """The training grid of an AOI, in the terms the measures need."""

    origin: tuple[float, float]
    step: float
    yaw_step: float
    pitch: tuple[float, ...]
    nx: int
    ny: int

    @property
    def n_yaw(self) -> int:
        return round(360.0 / self.yaw_step)

    @property
    def n_pitch(self) -> int:
        return len(self.pitch)

    @classmethod
    def from_aoi(cls, aoi: dict[str, Any]) -> Grid:
        """From ``render.json``'s ``aoi`` (a copy of the bundle's ``aoi.json``)."""
        g = aoi["grid"]
        step = float(g["step"])
        w, h = (float(v) for v in aoi["size"])
        nx = int(np.floor(w / step + 1e-6)) + 1
        ny = int(np.floor(h / step + 1e-6)) + 1
        return cls(tuple(float(v) for v in aoi["origin"]), step, float(g["yaw_step"]),
                   tuple(float(p) for p in g["pitch"]), nx, ny)

    def pitch_units(self, pitch_deg: np.ndarray) -> np.ndarray:
        p = np.asarray(pitch_deg, np.float64)
        ref = np.asarray(self.pitch, np.float64)
        if len(ref) == 1:
            return p - ref[0]  # one pitch value: any unit is as good as another; use degrees
        idx = np.interp(p, ref, np.arange(len(ref), dtype=np.float64))
        lo, hi = ref[1] - ref[0], ref[-1] - ref[-2]
        idx = np.where(p < ref[0], (p - ref[0]) / lo, idx)
        return np.where(p > ref[-1], len(ref) - 1 + (p - ref[-1]) / hi, idx)

    def units(self, x: np.ndarray, y: np.ndarray, yaw_deg: np.ndarray, pitch_deg: np.ndarray) -> np.ndarray:
        """Grid units (n, 4); yaw wrapped into [0, n_yaw)."""
        ux = (np.asarray(x, np.float64) - self.origin[0]) / self.step
        uy = (np.asarray(y, np.float64) - self.origin[1]) / self.step
        uw = np.mod(np.asarray(yaw_deg, np.float64) / self.yaw_step, self.n_yaw)
        uw = np.where(uw >= self.n_yaw, 0.0, uw)  # mod of a tiny negative can round to n_yaw
        return np.stack([ux, uy, uw, self.pitch_units(pitch_deg)], axis=-1)

    def cubes(self, u: np.ndarray) -> np.ndarray:
        """Hyper-cube indices (n, 4) of grid-unit poses."""
        f = np.floor(np.asarray(u, np.float64) + EPS)
        f[:, 0] = np.clip(f[:, 0], 0, max(self.nx - 2, 0))
        f[:, 1] = np.clip(f[:, 1], 0, max(self.ny - 2, 0))
        f[:, 2] = np.mod(f[:, 2], self.n_yaw)
        f[:, 3] = np.clip(f[:, 3], 0, max(self.n_pitch - 2, 0))
        return f.astype(np.int64)


class NearestGridPose:
    """k-nearest reference poses in grid units with yaw periodic (scipy cKDTree with ``boxsize``).

    cKDTree's ``boxsize`` is per dimension for all of them, so x, y and pitch get a box far larger than
    any distance that can matter (coordinates are clipped to a margin around the grid and shifted to be
    non-negative), and yaw gets ``n_yaw``.
    """

    def __init__(self, grid: Grid, ref_units: np.ndarray, ref_ids: np.ndarray) -> None:
        from scipy.spatial import cKDTree

        if len(ref_units) == 0:
            raise CityGeoError("no valid training-grid poses to match against")
        self.grid = grid
        ref_units = np.asarray(ref_units, np.float64)
        span = np.ptp(ref_units, axis=0) + 1.0
        self.margin = 10.0 * float(np.max(span)) + 10.0
        self.lo = ref_units.min(axis=0) - self.margin
        size = (ref_units.max(axis=0) + self.margin) - self.lo
        self.box = 2.0 * size + 1.0  # wrap-around distance >= size, never shorter than a real one
        self.box[2] = grid.n_yaw
        self.ids = np.asarray(ref_ids)
        self.tree = cKDTree(self._shift(ref_units), boxsize=self.box)

    def _shift(self, u: np.ndarray) -> np.ndarray:
        v = np.asarray(u, np.float64).copy()
        hi = self.lo + (self.box - 1.0) / 2.0
        for d in (0, 1, 3):
            v[:, d] = np.clip(v[:, d], self.lo[d], hi[d]) - self.lo[d]
        v[:, 2] = np.mod(v[:, 2], self.grid.n_yaw)
        v[:, 2] = np.where(v[:, 2] >= self.grid.n_yaw, 0.0, v[:, 2])
        return v

    def query(self, u: np.ndarray, k: int = 3) -> tuple[np.ndarray, np.ndarray]:
        """Distances and reference ids of the ``k`` nearest, each (n, k)."""
        k = min(k, len(self.ids))
        dist, idx = self.tree.query(self._shift(u), k=k)
        dist, idx = np.asarray(dist).reshape(len(u), k), np.asarray(idx).reshape(len(u), k)
        return dist, self.ids[idx]


def cube_distance(a: np.ndarray, b: np.ndarray, n_yaw: int) -> tuple[np.ndarray, np.ndarray]:
    """Manhattan distances between hyper-cubes (n, 4): (2D over x, y; 4D with cyclic yaw)."""
    d = np.abs(np.asarray(a, np.int64) - np.asarray(b, np.int64))
    d[:, 2] = np.minimum(d[:, 2], n_yaw - d[:, 2])
    return d[:, 0] + d[:, 1], d.sum(axis=1)


def pose_errors(true: dict[str, np.ndarray], pred: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-view ℓ2 errors: ``xy_m``, ``yaw_deg``, ``pitch_deg``."""
    return {
        "xy_m": np.hypot(np.asarray(pred["x"]) - true["x"], np.asarray(pred["y"]) - true["y"]),
        "yaw_deg": angle_diff_deg(pred["yaw_deg"], true["yaw_deg"]),
        "pitch_deg": np.abs(np.asarray(pred["pitch_deg"], np.float64) - true["pitch_deg"]),
    }


def _units(grid: Grid, p: dict[str, np.ndarray]) -> np.ndarray:
    return grid.units(p["x"], p["y"], p["yaw_deg"], p["pitch_deg"])


def per_view(grid: Grid, true: dict[str, np.ndarray], pred: dict[str, np.ndarray],
             matcher: NearestGridPose | None = None, true_ids: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per-view outcomes: hits ``nn1``, ``nn3`` (when a matcher and the true reference ids are given),
    ``d2``, ``d4`` (cube distances) and the ℓ2 errors."""
    out: dict[str, np.ndarray] = {}
    pu = _units(grid, pred)
    if matcher is not None and true_ids is not None:
        _, ids = matcher.query(pu, k=3)
        true_ids = np.asarray(true_ids)
        out["nn1"] = ids[:, 0] == true_ids
        out["nn3"] = (ids == true_ids[:, None]).any(axis=1)
    d2, d4 = cube_distance(grid.cubes(pu), grid.cubes(_units(grid, true)), grid.n_yaw)
    out["d2"], out["d4"] = d2, d4
    out.update({f"err_{k}": v for k, v in pose_errors(true, pred).items()})
    return out


def summarize(outcomes: dict[str, np.ndarray]) -> dict[str, Any]:
    """The metrics.json figures from per-view outcomes (``None`` where a measure does not apply)."""
    n = len(outcomes["d2"])

    def frac(mask: np.ndarray) -> float | None:
        return float(np.mean(mask)) if n else None

    def stat(fn: Any, key: str) -> float | None:
        return float(fn(outcomes[key])) if n else None

    return {
        "n": int(n),
        "1nn": frac(outcomes["nn1"]) if "nn1" in outcomes else None,
        "3nn": frac(outcomes["nn3"]) if "nn3" in outcomes else None,
        "D<1_2d": frac(outcomes["d2"] < 1), "D<3_2d": frac(outcomes["d2"] < 3),
        "D<1_4d": frac(outcomes["d4"] < 1), "D<3_4d": frac(outcomes["d4"] < 3),
        "xy_err_mean_m": stat(np.mean, "err_xy_m"), "xy_err_median_m": stat(np.median, "err_xy_m"),
        "yaw_err_mean_deg": stat(np.mean, "err_yaw_deg"), "yaw_err_median_deg": stat(np.median, "err_yaw_deg"),
        "pitch_err_mean_deg": stat(np.mean, "err_pitch_deg"),
        "pitch_err_median_deg": stat(np.median, "err_pitch_deg"),
    }


def evaluate_poses(grid: Grid, true: dict[str, np.ndarray], pred: dict[str, np.ndarray],
                   ref: dict[str, np.ndarray] | None = None, true_ids: np.ndarray | None = None,
                   ref_ids: np.ndarray | None = None) -> dict[str, Any]:
    """All measures at once. ``ref`` (poses) with ``ref_ids`` is the 1nn reference set; ``true_ids`` the
    reference id of each view's true pose (omit both for mid-point test views: 1nn/3nn are then None)."""
    matcher = None
    if ref is not None and true_ids is not None:
        ids = np.arange(len(ref["x"])) if ref_ids is None else ref_ids
        matcher = NearestGridPose(grid, _units(grid, ref), ids)
    return summarize(per_view(grid, true, pred, matcher, true_ids))
