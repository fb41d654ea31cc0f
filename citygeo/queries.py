"""``citygeo queries``: random off-grid camera poses over an AOI's free space, and reading pose tables.

Sampling (:func:`free_space_poses`): ``x, y`` uniform over the AOI square, rejecting positions on or
inside any of the bundle's building footprints (``buildings.parquet``, the same rule as the grid's
``inside_building``); ``yaw_deg`` uniform in [0, 360) (counter-clockwise from east, as everywhere in
citygeo); ``pitch_deg`` uniform over the grid's pitch range ``[min, max]``; ``z`` the camera height
above ground, the grid's (1.7 m) plus, with ``z_jitter = M``, a uniform offset in ``[-M, M]``. The draw
is fixed by ``seed``.

The table is written as GeoParquet like the bundle's poses (points in the bundle's CRS), columns
``pose, x, y, z, yaw_deg, pitch_deg``; ``citygeo render AOI --poses FILE`` renders it.

:func:`read_pose_table` reads any such table for rendering: ``x, y, yaw_deg, pitch_deg`` required and
finite, ``z`` (height above ground) optional (default the grid's camera height), and the optional camera
columns ``roll_deg`` in [-90, 90], ``fov_deg`` in (10, 120) and ``k1`` in [-0.5, 0.5] (see
:mod:`render.camera`; :func:`check_pose_columns` holds every column check). A GeoParquet table must be
in the bundle's CRS. Rows on or inside a footprint are kept but marked invalid (``inside_building``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from citygeo.bundle import Bundle, read_bundle
from citygeo.errors import CityGeoError
from citygeo.geoparquet import with_heading, write_geoparquet
from citygeo.io import atomic_path

if TYPE_CHECKING:
    import pandas as pd

COLUMNS = ("x", "y", "z", "yaw_deg", "pitch_deg")
REQUIRED = ("x", "y", "yaw_deg", "pitch_deg")
FOV_RANGE_DEG = (10.0, 120.0)
"""Fields of view a pose (or a search) may have, exclusive: from a long telephoto to an ultra-wide phone
lens; beyond them a pinhole's lean image of a street says little (the same bounds as ``--fov-range``)."""
CAMERA_COLUMNS: dict[str, tuple[float, float, bool, str]] = {
    "roll_deg": (-90.0, 90.0, True, "degrees about the viewing direction; beyond 90 the camera is upside down"),
    "fov_deg": (*FOV_RANGE_DEG, False, "horizontal field of view in degrees"),
    "k1": (-0.5, 0.5, True, "radial distortion, the first Brown-Conrady coefficient"),
}
"""Optional per-pose camera columns of a table to render: (low, high, closed interval, meaning)."""
MAX_TRIES = 200


def footprint_union(bundle: Bundle) -> Any:
    """The prepared union of the bundle's footprints (None when it has none)."""
    import shapely

    geoms = bundle.buildings().geometry.to_numpy()
    if len(geoms) == 0:
        return None
    union = shapely.union_all(geoms)
    shapely.prepare(union)
    return union


def inside_footprints(union: Any, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    import shapely

    if union is None:
        return np.zeros(len(x), bool)
    return shapely.intersects_xy(union, np.asarray(x, float), np.asarray(y, float))


def free_space_poses(bundle: Bundle, n: int, seed: int = 0, z_jitter: float = 0.0) -> pd.DataFrame:
    """``n`` uniform random camera poses in the AOI's free space, outside the building footprints.

    Parameters
    ----------
    bundle : Bundle
        The AOI bundle (:func:`citygeo.read_bundle`).
    n : int
        How many poses.
    seed : int
        The random seed (the same seed gives the same poses).
    z_jitter : float
        Jitter the camera height by up to ± this many metres (0: the grid's camera height).

    Returns
    -------
    pandas.DataFrame
        One row per pose: ``x``, ``y`` (model CRS), ``z`` (height above the ground), ``yaw_deg``,
        ``pitch_deg`` and ``pose`` (its id), the columns ``citygeo render --poses`` reads.

    Raises
    ------
    CityGeoError
        ``n`` below 1, a negative jitter, or an AOI with no free space.
    """
    import pandas as pd

    if n < 1:
        raise CityGeoError(f"--n {n}: must be at least 1")
    if not (z_jitter >= 0 and np.isfinite(z_jitter)):
        raise CityGeoError(f"--z-jitter {z_jitter}: must be a non-negative number of metres")
    grid = bundle.meta["grid"]
    height = float(grid.get("camera_height", 1.7))
    if z_jitter >= height:
        raise CityGeoError(f"--z-jitter {z_jitter:g}: must be below the camera height ({height:g} m)")
    pitch = np.asarray(grid["pitch"], float)
    (ox, oy), (w, h) = bundle.origin, bundle.size
    union = footprint_union(bundle)
    rng = np.random.default_rng(seed)
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    got = 0
    for _ in range(MAX_TRIES):
        x = ox + rng.uniform(0, w, 2 * n)
        y = oy + rng.uniform(0, h, 2 * n)
        free = ~inside_footprints(union, x, y)
        xs.append(x[free])
        ys.append(y[free])
        got += int(free.sum())
        if got >= n:
            break
    if got < n:
        raise CityGeoError(f"{bundle.root}: the AOI has (almost) no free space outside its building footprints")
    x, y = np.concatenate(xs)[:n], np.concatenate(ys)[:n]
    return pd.DataFrame({
        "pose": np.arange(n, dtype=np.int64), "x": x, "y": y,
        "z": height + rng.uniform(-z_jitter, z_jitter, n) if z_jitter > 0 else np.full(n, height),
        "yaw_deg": rng.uniform(0.0, 360.0, n), "pitch_deg": rng.uniform(pitch.min(), pitch.max(), n),
    })


def write_poses(table: pd.DataFrame, bundle: Bundle, path: str | Path) -> Path:
    """Write a pose table as GeoParquet (WKB points in the bundle's CRS, ``heading_deg`` beside the yaw).

    Parameters
    ----------
    table : pandas.DataFrame
        Poses with ``x``, ``y``, ``yaw_deg`` and ``pitch_deg`` (:func:`free_space_poses`' table).
    bundle : Bundle
        The AOI bundle whose CRS the points are in.
    path : str or Path
        The ``.parquet`` file to write (atomically).

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    KeyError
        The table lacks ``x``, ``y`` or ``yaw_deg``.
    OSError
        The file cannot be written there (the CLI turns it into one ``citygeo: error:`` line).
    """
    path = Path(path)
    _atomic_geoparquet(with_geometry(with_heading(table), bundle), path)
    return path


def _atomic_geoparquet(frame: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        write_geoparquet(frame, tmp)


def with_geometry(table: pd.DataFrame, bundle: Bundle) -> Any:
    import geopandas as gpd
    import shapely

    crs = bundle.meta.get("crs_wkt") or bundle.meta.get("crs")
    return gpd.GeoDataFrame(table, geometry=shapely.points(table["x"].to_numpy(), table["y"].to_numpy()), crs=crs)


def _table_crs(path: Path) -> Any:
    """The CRS of a GeoParquet file's primary geometry (None for plain parquet or none declared)."""
    import pyarrow.parquet as pq

    meta = (pq.read_schema(path).metadata or {}).get(b"geo")
    if not meta:
        return None
    geo = json.loads(meta)
    col = geo.get("columns", {}).get(geo.get("primary_column", "geometry"), {})
    if "crs" not in col:  # GeoParquet: an absent crs means OGC:CRS84
        return "OGC:CRS84"
    return col["crs"]


def check_pose_columns(table: pd.DataFrame, path: str | Path) -> None:
    """Every column check of a pose table to render, in one place (converts the checked columns to float):
    the pose columns (:data:`COLUMNS`) numeric and finite, ``z`` > 0, and the optional camera columns
    (:data:`CAMERA_COLUMNS`) numeric, finite and within their ranges."""
    for c in (*COLUMNS, *(c for c in CAMERA_COLUMNS if c in table.columns)):
        try:
            v = table[c].to_numpy(np.float64)
        except (TypeError, ValueError):
            raise CityGeoError(f"{path}: column {c} is not numeric") from None
        bad = ~np.isfinite(v)
        if bad.any():
            raise CityGeoError(f"{path}: {int(bad.sum())} pose(s) have a missing or non-finite {c} "
                               f"(first at row {int(np.flatnonzero(bad)[0])})")
        table[c] = v
    if (table["z"] <= 0).any():
        raise CityGeoError(f"{path}: camera heights z must be above the ground (> 0 m)")
    for c, (lo, hi, closed, what) in CAMERA_COLUMNS.items():
        if c not in table.columns:
            continue
        v = table[c].to_numpy()
        out = (v < lo) | (v > hi) if closed else (v <= lo) | (v >= hi)
        if out.any():
            i = int(np.flatnonzero(out)[0])
            interval = f"[{lo:g}, {hi:g}]" if closed else f"({lo:g}, {hi:g})"
            raise CityGeoError(f"{path}: {c} {v[i]:g} at row {i} is outside {interval} ({what}); "
                               f"{int(out.sum())} pose(s) out of range")


def read_pose_table(path: str | Path, bundle: Bundle) -> pd.DataFrame:
    """A pose table to render (see the module doc): the input columns (geometry dropped), ``z`` added when
    absent, ``valid`` and ``reason`` (``inside_building``)."""
    import pandas as pd
    from pyproj import CRS

    path = Path(path)
    if not path.is_file():
        raise CityGeoError(f"{path}: no such pose table (write one with `citygeo queries`)")
    try:
        crs = _table_crs(path)
        table = pd.read_parquet(path)
    except Exception as exc:  # noqa: BLE001 - a damaged or non-parquet file
        raise CityGeoError(f"{path}: not a readable parquet pose table ({exc})") from exc
    if crs is not None:
        ours = CRS.from_user_input(bundle.meta.get("crs_wkt") or bundle.meta["crs"])
        try:
            theirs = CRS.from_user_input(crs)
        except Exception:  # noqa: BLE001 - an unparseable CRS is not ours
            theirs = None
        if theirs is None or not theirs.equals(ours):
            name = theirs.name if theirs is not None else str(crs)[:60]
            raise CityGeoError(f"{path}: its poses are in {name}, the AOI {bundle.root} is in {ours.name}; "
                               "write the poses in the AOI's CRS (`citygeo queries` does)")
    table = table.drop(columns=[c for c in ("geometry",) if c in table.columns]).reset_index(drop=True)
    missing = [c for c in REQUIRED if c not in table.columns]
    if missing:
        raise CityGeoError(f"{path}: the pose table lacks {', '.join(missing)} (columns x, y, yaw_deg, pitch_deg "
                           "and optionally z)")
    if len(table) == 0:
        raise CityGeoError(f"{path}: the pose table is empty")
    height = float(bundle.meta["grid"].get("camera_height", 1.7))
    if "z" not in table.columns:
        table["z"] = height
    check_pose_columns(table, path)
    for c in ("view", "valid", "reason", "edge_count", "sky_top_fraction"):
        if c in table.columns:  # a rendered dataset's table given back: its render columns are redone
            table = table.drop(columns=c)
    inside = inside_footprints(footprint_union(bundle), table["x"].to_numpy(), table["y"].to_numpy())
    table["valid"] = ~inside
    table["reason"] = np.where(inside, "inside_building", "")
    return table


def ground_height(bundle: Bundle, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Local z of the ground under positions: 0 for ``terrain = flat``; else interpolated (linear, nearest
    outside) from the bundle's grid poses (their z minus the camera height)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if bundle.meta.get("terrain", "flat") == "flat":
        return np.zeros(len(x))
    import pandas as pd
    from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator

    poses = pd.read_parquet(bundle.root / "poses.parquet", columns=["x", "y", "z"]).drop_duplicates(["x", "y"])
    pts = poses[["x", "y"]].to_numpy()
    g = poses["z"].to_numpy() - float(bundle.meta["grid"].get("camera_height", 1.7))
    out = LinearNDInterpolator(pts, g)(x, y)
    near = np.isnan(out)
    if near.any():
        out[near] = NearestNDInterpolator(pts, g)(x[near], y[near])
    return out


def write_query_poses(aoi_dir: str | Path, out: str | Path, n: int, seed: int = 0, z_jitter: float = 0.0
                      ) -> dict[str, Any]:
    """Write ``n`` random free-space poses of the AOI to ``out``; returns a summary."""
    bundle = read_bundle(aoi_dir)
    out = Path(out)
    if out.is_dir():
        raise CityGeoError(f"{out}: is a folder; give the pose table's file name (e.g. queries.parquet)")
    table = free_space_poses(bundle, n, seed, z_jitter)
    try:
        write_poses(table, bundle, out)
    except OSError as exc:
        raise CityGeoError(f"{out}: cannot write there ({exc.strerror or exc})") from exc
    return {"poses": str(out), "n": int(n), "seed": int(seed), "z_jitter": float(z_jitter),
            "aoi": str(bundle.root)}
