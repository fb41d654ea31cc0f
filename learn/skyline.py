"""Skyline retrieval: a training-free place channel (Ramalingam et al., Skyline2GPS 2010; Baatz et al., ECCV 2012).

At every index position the building/sky boundary's **elevation angle per azimuth** is a 360° panorama of
``BINS`` one-degree bins, assembled from the yaw-stepped views the index renders there: in each view's column
the top-most building pixel's upper edge is turned into an (azimuth, elevation) by the view's camera
(:func:`edge_angles`). A bin keeps the highest boundary any view saw there; a column whose top row is already
building gives a lower bound (the boundary is above the view: ``CLIPPED``), a column with no building the
floor :data:`FLOOR_DEG` (open sky down to the horizon: ``OPEN``), and a bin no view covered is missing (NaN).

A query (a lean view, or a label map's building / sky / unknown regions) gives its skyline over its own field
of view the same way, for a camera hypothesis (field of view, pitch, roll): a column is missing where an
unknown pixel (a tree, a pole) lies above its top-most building pixel and above the horizon. Both skylines
are clipped to ``[FLOOR_DEG, top]``, ``top`` the lowest elevation both cameras still see, so a boundary above
either image compares as "at least the top". The match of a query against every panorama at every yaw is the
mean squared elevation difference over the bins both know, computed for all 360 shifts at once by cyclic
correlation (FFT): :meth:`SkylineIndex.match` returns the positions ranked by their best cost, each with the
yaw of that cost (to a fraction of a degree by a parabola through the three best shifts) and the camera
hypothesis that gave it. Resampling by angle, not by pixel, is what makes the match robust to the field of
view; for an unknown one, a few are tried.

Pure numpy; the index build stage (:mod:`locate.index.stages`) stores the panoramas as float16.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from render.camera import focal_px, rotations
from render.label_sets import BUILDING, UNKNOWN

BINS = 360
FLOOR_DEG = 0.0
"""The elevation of a column with no building in it: open sky down to the horizon."""
VISIBLE, CLIPPED, OPEN, MISSING = range(4)
MIN_OVERLAP = 0.6
"""A shift counts only where the panorama knows at least this share of the query's known bins."""


def edge_angles(width: int, height: int, fov_deg: float, pitch_deg: float = 0.0,
                roll_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(h + 1, w) azimuth (counter-clockwise from the camera's yaw) and elevation, in degrees, of the upper
    edge of every pixel row (row ``h``: the bottom edge) at each column's centre, for a camera at yaw 0."""
    f = focal_px(width, fov_deg)
    u = (np.arange(width) + 0.5 - width / 2) / f
    v = (np.arange(height + 1) - height / 2) / f
    uu, vv = np.meshgrid(u, v)
    local = np.stack([np.ones_like(uu), -uu, -vv], axis=-1)  # forward, left, up
    world = local @ rotations(0.0, pitch_deg, roll_deg)[0].T
    az = np.degrees(np.arctan2(world[..., 1], world[..., 0]))
    el = np.degrees(np.arctan2(world[..., 2], np.hypot(world[..., 0], world[..., 1])))
    return az, el


def column_tops(building: np.ndarray, unknown: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per view and column (n, w): the first row holding building and the first holding an unknown pixel
    (``h`` where there is none) of (n, h, w) masks."""
    b = np.asarray(building) > 0
    h = b.shape[-2]

    def first(m: np.ndarray) -> np.ndarray:
        return np.where(m.any(axis=-2), np.argmax(m, axis=-2), h).astype(np.int32)

    rb = first(b)
    ru = np.full_like(rb, h) if unknown is None else first(np.asarray(unknown) > 0)
    return rb, ru


def column_skylines(rb: np.ndarray, ru: np.ndarray, az: np.ndarray,
                    el: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per view and column (n, w): the boundary's azimuth, elevation and state (``VISIBLE``, ``CLIPPED``,
    ``OPEN``, ``MISSING``) from :func:`column_tops` and a camera's :func:`edge_angles`."""
    h = az.shape[0] - 1
    cols = np.broadcast_to(np.arange(az.shape[1]), rb.shape)
    row = np.minimum(rb, h)
    a = az[row, cols]
    e = el[row, cols]
    mid = np.argmin(np.abs(el), axis=0)  # the column's horizon row: the azimuth of an open column
    state = np.where(rb >= h, OPEN, np.where(rb == 0, CLIPPED, VISIBLE)).astype(np.int8)
    a = np.where(state == OPEN, az[mid, np.arange(az.shape[1])][None, :], a)
    e = np.where(state == OPEN, FLOOR_DEG, e)
    hidden = (ru < rb) & (el[np.minimum(ru, h), cols] > FLOOR_DEG)
    state = np.where(hidden, MISSING, state).astype(np.int8)
    return a, e, state


def splat(az: np.ndarray, *values: np.ndarray, bin_deg: float = 360.0 / BINS) -> tuple[np.ndarray, ...]:
    """Columns (n, w) spread over the azimuths they cover: each column repeated at sub-azimuths across its
    width (the spacing of its neighbours' azimuths), so that no bin between two columns stays empty."""
    da = np.abs(np.gradient(np.unwrap(np.radians(az), axis=-1), axis=-1)) * 180 / np.pi if az.shape[-1] > 1 \
        else np.zeros_like(az)
    m = max(1, int(np.ceil(float(np.max(da, initial=0.0)) / bin_deg)) + 1)
    offs = (np.arange(m) + 0.5) / m - 0.5
    a = (az[..., None] + da[..., None] * offs).reshape(*az.shape[:-1], -1)
    return (a, *(np.repeat(v, m, axis=-1) for v in values))


def top_deg(el: np.ndarray) -> float:
    """The lowest elevation a camera's top row reaches (what it sees above every column)."""
    return float(el[0].min())


def panoramas(position: np.ndarray, yaw_deg: np.ndarray, az: np.ndarray, el: np.ndarray, state: np.ndarray,
              n_positions: int, bins: int = BINS) -> np.ndarray:
    """(n_positions, bins) float32 panoramas (NaN: no view saw the bin) from views' :func:`column_skylines`
    (n, w) at the view's ``position`` index and yaw: per bin the highest boundary or lower bound seen there,
    else the floor where a view saw open sky."""
    az, el, state = splat(az, el, state, bin_deg=360.0 / bins)
    b = np.floor(np.mod(az + np.asarray(yaw_deg, np.float64)[:, None], 360.0) * bins / 360.0).astype(np.int64)
    b = np.minimum(b, bins - 1)
    flat = np.asarray(position, np.int64)[:, None] * bins + b
    high = np.full(n_positions * bins, np.nan)
    seen = state != MISSING
    np.fmax.at(high, flat[seen], np.maximum(np.asarray(el, np.float64)[seen], FLOOR_DEG))
    return high.reshape(n_positions, bins).astype(np.float32)


@dataclass(frozen=True)
class Hypothesis:
    """A query camera to read a skyline with: horizontal field of view, pitch and roll (degrees)."""

    fov_deg: float
    pitch_deg: float = 0.0
    roll_deg: float = 0.0


def hypotheses(fovs: Iterable[float], pitches: Iterable[float], rolls: Iterable[float] = (0.0,)) -> list[Hypothesis]:
    return [Hypothesis(float(f), float(p), float(r)) for f in fovs for p in pitches for r in rolls]


@dataclass
class QuerySkyline:
    """A query's skyline for one camera hypothesis, per bin (``BINS``): the boundary's elevation where it is
    in view (``known``), the bins whose columns reach the image's top (``clipped``: the boundary is at least
    ``top`` there), and ``top``, the lowest elevation its top row reaches."""

    values: np.ndarray
    known: np.ndarray
    clipped: np.ndarray
    top: float
    hypothesis: Hypothesis
    deg_per_px: float = 1.0

    @property
    def bins_known(self) -> int:
        return int(self.known.sum() + self.clipped.sum())


def query_skyline(rb: np.ndarray, ru: np.ndarray, height: int, hyp: Hypothesis, bins: int = BINS) -> QuerySkyline:
    """One query's (w,) column tops (:func:`column_tops`) as a skyline over relative azimuth bins (bin 0 is
    the camera's forward azimuth, counter-clockwise), for camera hypothesis ``hyp``."""
    width = int(np.asarray(rb).shape[-1])
    az, el = edge_angles(width, height, hyp.fov_deg, hyp.pitch_deg, hyp.roll_deg)
    a, e, s = column_skylines(np.asarray(rb)[None], np.asarray(ru)[None], az, el)
    a, e, s = splat(a, e, s, bin_deg=360.0 / bins)
    a, e, s = a[0], e[0], s[0]
    b = np.floor(np.mod(a, 360.0) * bins / 360.0).astype(np.int64) % bins
    seen = (s == VISIBLE) | (s == OPEN)
    total = np.bincount(b[seen], weights=e[seen], minlength=bins)
    count = np.bincount(b[seen], minlength=bins)
    clipped = np.bincount(b[s == CLIPPED], minlength=bins) > 0
    known = (count > 0) & ~clipped
    values = np.where(known, total / np.maximum(count, 1), 0.0)
    return QuerySkyline(values, known, clipped, top_deg(el), hyp, float(hyp.fov_deg) / width)


@dataclass
class SkylineMatches:
    """Positions ranked by their best skyline cost (ascending): ``order`` (k,), ``cost``, ``yaw_deg`` and the
    index of the best hypothesis of each."""

    order: np.ndarray
    cost: np.ndarray
    yaw_deg: np.ndarray
    hypothesis: np.ndarray


BLUR = (0.25, 0.5, 0.25)
"""The azimuth blur of both skylines before they are compared (a one-bin misalignment at a building's edge
then costs less than the full step)."""


def blur(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Values along the last axis blurred cyclically by :data:`BLUR` over the known bins only (normalized
    convolution); unknown bins stay 0."""
    k = np.asarray(BLUR)
    m = known.astype(np.float64)
    v = np.where(known, values, 0.0)
    num = sum(w * np.roll(v * m, i - 1, axis=-1) for i, w in enumerate(k))
    den = sum(w * np.roll(m, i - 1, axis=-1) for i, w in enumerate(k))
    return np.where(known, num / np.maximum(den, 1e-9), 0.0)


LEVEL_DEG = 1.0
"""A clipped query bin's lower bound is its top rounded down to this step (panorama transforms are cached
per level)."""
MAX_LEVELS = 8


class SkylineIndex:
    """The panoramas (n, BINS) of an index's positions, ``xy`` (n, 2), and ``top`` (the lowest elevation every
    panorama still sees; boundaries above it compare as equal).

    The cost of a query at shift ``s`` sums, over the bins both know, ``(P - q)^2`` where the query's boundary
    is in view and ``max(0, T - P)^2`` where its column reached the image's top ``T`` (the panorama must be
    at least that high there), divided by the bins compared. Both sums are cyclic correlations, summed in the
    frequency domain: two inverse FFTs per hypothesis."""

    def __init__(self, panoramas: np.ndarray, xy: np.ndarray, top: float) -> None:
        pano = np.asarray(panoramas, np.float32)
        self.xy = np.asarray(xy, np.float64)
        self.top = float(top)
        self.bins = pano.shape[1]
        self.known = np.isfinite(pano)
        clipped = np.clip(np.nan_to_num(pano, nan=FLOOR_DEG), FLOOR_DEG, self.top) - FLOOR_DEG
        self.values = blur(clipped, self.known).astype(np.float32)
        self.panoramas = pano
        m, p = self.known.astype(np.float32), self.values
        # (F, n, c) transforms: frequency first, so that a query is one batched matrix product per frequency
        self._base = np.ascontiguousarray(np.stack([np.fft.rfft(m, axis=1), np.fft.rfft(p, axis=1),
                                                    np.fft.rfft(p * p, axis=1)], axis=2).astype(np.complex64)
                                          .transpose(1, 0, 2))
        self._levels: dict[float, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.xy)

    def _level(self, t: float) -> np.ndarray:
        """(F, n, 5) transforms: the known mask, the panorama and its square, and both clipped at ``t``."""
        if t not in self._levels:
            if len(self._levels) >= MAX_LEVELS:
                self._levels.pop(next(iter(self._levels)))
            pt = np.minimum(self.values, np.float32(t)) * self.known
            lv = np.stack([np.fft.rfft(pt, axis=1), np.fft.rfft(pt * pt, axis=1)], axis=2).astype(np.complex64)
            self._levels[t] = np.concatenate([self._base, lv.transpose(1, 0, 2)], axis=2)
        return self._levels[t]

    def costs(self, q: QuerySkyline) -> tuple[np.ndarray, np.ndarray]:
        """(n, BINS) cost of ``q`` at every yaw shift (inf where the overlap is short) and the overlap share."""
        t = float(np.floor(min(q.top, self.top) / LEVEL_DEG) * LEVEL_DEG) - FLOOR_DEG
        mv = q.known.astype(np.float64)
        v = blur(np.clip(q.values, FLOOR_DEG, self.top) - FLOOR_DEG, q.known)
        mc = q.clipped.astype(np.float64)
        cv, cvv, cvv2, cc = (np.conj(np.fft.rfft(x)) for x in (mv, mv * v, mv * v * v, mc))
        zero = np.zeros_like(cv)
        # the sum of squares and the count, both linear in the transforms: one product for both
        coef = np.stack([np.stack([cvv2 + t * t * cc, -2 * cvv, cv, -2 * t * cc, cc], axis=1),
                         np.stack([cv + cc, zero, zero, zero, zero], axis=1)], axis=2).astype(np.complex64)
        spec = self._level(t) @ coef if mc.any() else self._base @ coef[:, :3]  # (F, n, 2)
        out = np.fft.irfft(spec, n=self.bins, axis=0)
        sq, count = out[..., 0].T, out[..., 1].T
        overlap = count / max(float(mv.sum() + mc.sum()), 1.0)
        mse = np.maximum(sq, 0.0) / np.maximum(count, 1e-9) / q.deg_per_px ** 2  # in the query's pixels
        return np.where(overlap >= MIN_OVERLAP, mse, np.inf), overlap

    def match(self, queries: Sequence[QuerySkyline], k: int | None = None,
              candidates: np.ndarray | None = None) -> SkylineMatches:
        """Rank the positions (or only ``candidates``, indices) for a query read under several camera
        hypotheses: each position's best cost over hypotheses and yaw shifts, best first (``k``: the first k)."""
        idx = np.arange(len(self)) if candidates is None else np.asarray(candidates, np.int64)
        sub = self if candidates is None else self.subset(idx)
        best = np.full(len(idx), np.inf)
        best_yaw = np.zeros(len(idx))
        best_h = np.zeros(len(idx), np.int64)
        for hi, q in enumerate(queries):
            if not q.bins_known:
                continue
            cost, _ = sub.costs(q)
            s = np.argmin(cost, axis=1)
            c = cost[np.arange(len(idx)), s]
            better = c < best
            best[better] = c[better]
            best_yaw[better] = refine_shift(cost[better], s[better]) * 360.0 / self.bins
            best_h[better] = hi
        order = np.argsort(best, kind="stable")
        order = order[np.isfinite(best[order])]
        if k is not None:
            order = order[:k]
        return SkylineMatches(idx[order], best[order], np.mod(best_yaw[order], 360.0), best_h[order])

    def subset(self, idx: np.ndarray) -> SkylineIndex:
        return SkylineIndex(self.panoramas[idx], self.xy[idx], self.top)


def refine_shift(cost: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Sub-bin shifts: the vertex of the parabola through each row's best shift and its two neighbours."""
    n = cost.shape[1]
    r = np.arange(len(s))
    c0, c1, c2 = cost[r, (s - 1) % n], cost[r, s], cost[r, (s + 1) % n]
    den = c0 - 2 * c1 + c2
    ok = np.isfinite(c0) & np.isfinite(c2) & (den > 1e-12)
    off = np.zeros(len(s))
    off[ok] = 0.5 * (c0[ok] - c2[ok]) / den[ok]
    return s + np.clip(off, -0.5, 0.5)


def view_tops(faces: np.ndarray, roles: np.ndarray | None = None,
              unknown: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Column tops (:func:`column_tops`) of query views: from a role map (``render.label_sets`` codes) where
    given, else from faces (building) and an optional unknown mask."""
    if roles is not None:
        r = np.asarray(roles)
        return column_tops(r == BUILDING, r == UNKNOWN)
    return column_tops(faces, unknown)


# ---- the index's panoramas on disk -------------------------------------------------------------------------

SKYLINE_DIR = "skyline"
PANORAMAS_NPY = "panoramas.npy"
POSITIONS_PARQUET = "positions.parquet"
SKYLINE_JSON = "skyline.json"


def panoramas_from_views(faces: Iterable[np.ndarray], poses: Any, width: int, height: int,
                         fov_deg: float) -> tuple[np.ndarray, Any, float]:
    """Panoramas of every position of rendered views.

    ``faces`` yields (n, h, w) chunks in the order of ``poses`` (a table with ``x``, ``y``, ``yaw_deg``,
    ``pitch_deg``); returns the panoramas (positions, BINS) float16, the positions' rows (the first view's
    row of each, in order) and the lowest top elevation of the views."""
    import pandas as pd

    p = poses.reset_index(drop=True)
    key = pd.MultiIndex.from_arrays([p["x"].round(3), p["y"].round(3)])
    codes, uniques = pd.factorize(key)
    first = pd.Series(np.arange(len(p))).groupby(codes).first().to_numpy()
    n_pos = len(uniques)
    tables = {float(pt): edge_angles(width, height, fov_deg, float(pt)) for pt in p["pitch_deg"].unique()}
    out = np.full((n_pos, BINS), np.nan, np.float32)
    lo = 0
    for chunk in faces:
        hi = lo + len(chunk)
        rows = p.iloc[lo:hi]
        rb, ru = column_tops(chunk)
        for pitch, (az, el) in tables.items():
            sel = np.flatnonzero(rows["pitch_deg"].to_numpy() == pitch)
            if not len(sel):
                continue
            a, e, s = column_skylines(rb[sel], ru[sel], az, el)
            out = np.fmax(out, panoramas(codes[lo + sel], rows["yaw_deg"].to_numpy()[sel], a, e, s, n_pos))
        lo = hi
    top = max(top_deg(el) for _, el in tables.values()) if tables else 0.0  # the highest pitch sees every bin
    return out.astype(np.float16), p.iloc[first].reset_index(drop=True), float(top)


def save_skyline(folder: Path, pano: np.ndarray, positions: Any, top: float, info: dict[str, Any]) -> None:
    from citygeo.io import atomic_path, write_json

    folder.mkdir(parents=True, exist_ok=True)
    with atomic_path(folder / PANORAMAS_NPY) as tmp, open(tmp, "wb") as f:
        np.save(f, np.asarray(pano, np.float16))
    with atomic_path(folder / POSITIONS_PARQUET) as tmp:
        positions.to_parquet(tmp, index=False)
    write_json(folder / SKYLINE_JSON, {"bins": BINS, "floor_deg": FLOOR_DEG, "top_deg": top,
                                       "positions": int(len(pano)), **info})


def load_skyline(folder: Path) -> tuple[SkylineIndex, Any]:
    """The :class:`SkylineIndex` of an index's ``skyline/`` folder and its positions table."""
    import pandas as pd

    from citygeo.errors import CityGeoError
    from citygeo.io import read_json

    meta = read_json(folder / SKYLINE_JSON, missing_ok=True)
    if meta is None:
        raise CityGeoError(f"{folder}: no skyline panoramas; rebuild the index with this version")
    pano = np.load(folder / PANORAMAS_NPY)
    pos = pd.read_parquet(folder / POSITIONS_PARQUET)
    return SkylineIndex(pano.astype(np.float32), pos[["x", "y"]].to_numpy(np.float64), float(meta["top_deg"])), pos
