"""The 4D pose grid (x, y, yaw, pitch) of an AOI: training poses on the grid, test poses at cell mid-points.

Training positions: ``x = x0 + ix * step`` for ``ix = 0 .. floor(W / step)`` (both AOI edges included when
``step`` divides the size), likewise ``y``; yaw ``iyaw * yaw_step`` over the full circle; pitch the listed
values. Test poses (task C) sit at the centres of the grid's hyper-cubes: ``x0 + (ix + 1/2) step`` for
``ix = 0 .. nx - 2`` (no cell beyond the last row or column), yaw ``(iyaw + 1/2) yaw_step`` for every
``iyaw`` (yaw is periodic, so the cell between 355 and 360 exists), and pitch half-way between consecutive
pitch values. Test rows carry the index of their cell's lower corner in ``ix, iy, iyaw, ipitch``.
Yaw is counter-clockwise from east (x axis), pitch up positive.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from citygeo.settings import GridSpec


def axis_positions(extent: float, step: float) -> np.ndarray:
    """Grid offsets ``0, step, ...`` up to ``extent`` (inclusive within 1e-6)."""
    n = int(np.floor(extent / step + 1e-6)) + 1
    return np.arange(n) * step


def pose_grid(origin: tuple[float, float], size: tuple[float, float], grid: GridSpec) -> pd.DataFrame:
    """All training and test poses; columns split, ix, iy, iyaw, ipitch, x, y, z, yaw_deg, pitch_deg."""
    ox, oy = origin
    gx, gy = axis_positions(size[0], grid.step), axis_positions(size[1], grid.step)
    yaws = np.asarray(grid.yaws)
    pitch = np.asarray(grid.pitch, float)
    frames = [
        _product("train", ox + gx, oy + gy, yaws, pitch),
        _product("test", ox + gx[:-1] + grid.step / 2, oy + gy[:-1] + grid.step / 2, yaws + grid.yaw_step / 2,
                 (pitch[:-1] + pitch[1:]) / 2),
    ]
    poses = pd.concat(frames, ignore_index=True)
    poses.insert(0, "pose", np.arange(len(poses), dtype=np.int64))
    poses["z"] = np.float64(grid.camera_height)
    return poses[["pose", "split", "ix", "iy", "iyaw", "ipitch", "x", "y", "z", "yaw_deg", "pitch_deg"]]


def _product(split: str, xs: np.ndarray, ys: np.ndarray, yaws: np.ndarray, pitch: np.ndarray) -> pd.DataFrame:
    """Position-major product (iy, ix, ipitch, iyaw): the views of one position are contiguous."""
    iy, ix, ip, iw = np.meshgrid(np.arange(len(ys)), np.arange(len(xs)), np.arange(len(pitch)),
                                 np.arange(len(yaws)), indexing="ij")
    iy, ix, ip, iw = (a.ravel() for a in (iy, ix, ip, iw))
    return pd.DataFrame({
        "split": pd.Categorical([split] * len(ix), categories=["train", "test"]),
        "ix": ix.astype(np.int32), "iy": iy.astype(np.int32),
        "iyaw": iw.astype(np.int32), "ipitch": ip.astype(np.int32),
        "x": xs[ix], "y": ys[iy],
        "yaw_deg": yaws[iw] % 360.0, "pitch_deg": pitch[ip],
    })


def positions(poses: pd.DataFrame) -> pd.DataFrame:
    """Distinct (split, ix, iy) positions with their coordinates."""
    return poses.drop_duplicates(["split", "ix", "iy"])[["split", "ix", "iy", "x", "y"]].reset_index(drop=True)
