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
in the bundle's CRS. Every row must lie in the documented ranges (:func:`out_of_range`): ``x, y``
inside the AOI's extent, ``pitch_deg`` strictly between -90 and 90, ``yaw_deg`` in [-360, 360], ``z``
above 0 and at most :data:`MAX_CAMERA_HEIGHT_M`; rows outside them are one error naming them and their
count (``skip_invalid``: dropped and counted instead, in the table's ``attrs["skipped"]``). Rows on or
inside a footprint are kept but marked invalid (``inside_building``).

:func:`with_gps` simulates a GPS fix per pose for benchmarks of a prior: ``gps_x, gps_y`` uniform in the disc
of radius ``error`` around the true position (``sqrt``-distributed radius, uniform angle) and ``gps_radius_m =
error``; ``citygeo locate INDEX`` reads these columns as each query's prior.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from citygeo.bundle import Bundle, read_bundle
from citygeo.errors import CityGeoError
from citygeo.geoparquet import with_heading, write_geoparquet
from citygeo.io import FileKind, atomic_path, check_output_file, signature
from citygeo.settings import camera_height_of

if TYPE_CHECKING:
    import pandas as pd

COLUMNS = ("x", "y", "z", "yaw_deg", "pitch_deg")
CAMERA_RECIPES: dict[str, dict[str, Any]] = {
    "photo-like": {"roll_deg": 5.0, "fov_deg": (50.0, 75.0), "z_jitter": 0.5},
}
"""``citygeo queries --recipe``: per-pose camera draws of a photo-like benchmark (roll uniform in ±5°, horizontal
field of view uniform in 50-75°, height ±0.5 m), kept as ``roll_deg``, ``fov_deg`` and ``z`` columns for
``citygeo render --poses``; the image half of the recipe is ``citygeo corrupt --recipe photo-like``."""
MAX_CAMERA_HEIGHT_M = 1000.0
"""Highest camera of a pose table, in metres above the ground."""
MAX_YAW_DEG = 360.0
EXTENT_SLACK = 1e-9
"""Share of the AOI side a pose may lie outside its extent (rounding of coordinates written as text)."""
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


def is_pose_table(path: Path) -> bool:
    """Whether ``path`` is a pose table citygeo wrote (:func:`write_poses` signs its parquet metadata)."""
    import pyarrow.parquet as pq

    try:
        attrs = json.loads((pq.read_schema(path).metadata or {}).get(b"PANDAS_ATTRS", b"{}"))
    except Exception:  # noqa: BLE001 - not parquet, damaged: not ours
        return False
    return isinstance(attrs, dict) and attrs.get("citygeo") == signature("poses")


POSES_FILE = FileKind("poses", "a pose table", is_pose_table)
"""The output rule's kind of a ``citygeo queries`` table (:mod:`citygeo.io`)."""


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
    if n < 1:
        raise CityGeoError(f"--n {n}: must be at least 1")
    if not (z_jitter >= 0 and np.isfinite(z_jitter)):
        raise CityGeoError(f"--z-jitter {z_jitter}: must be a non-negative number of metres")
    grid = bundle.meta["grid"]
    height = camera_height_of(grid)
    if z_jitter >= height:
        raise CityGeoError(f"--z-jitter {z_jitter:g}: must be below the camera height ({height:g} m)")
    (ox, oy), (w, h) = bundle.origin, bundle.size
    union = footprint_union(bundle)
    rng = np.random.default_rng(seed)

    def free(m: int) -> tuple[np.ndarray, ...]:
        x = ox + rng.uniform(0, w, m)
        y = oy + rng.uniform(0, h, m)
        keep = ~inside_footprints(union, x, y)
        return x[keep], y[keep]

    x, y = rejection_sample(n, free, f"{bundle.root}: the AOI has (almost) no free space outside its building "
                                     "footprints")
    return random_poses(rng, x, y, grid, z_jitter)


def rejection_sample(n: int, draw_free: Callable[[int], tuple[np.ndarray, ...]], error: str
                     ) -> tuple[np.ndarray, ...]:
    """The columns of ``n`` accepted samples: ``draw_free(m)`` draws ``m`` candidates and returns the columns of
    those it accepts; rounds of ``2 n`` draws, at most :data:`MAX_TRIES`. CityGeoError ``error`` where fewer than
    ``n`` are accepted by then."""
    parts: list[tuple[np.ndarray, ...]] = []
    got = 0
    for _ in range(MAX_TRIES):
        parts.append(draw_free(2 * n))
        got += len(parts[-1][0])
        if got >= n:
            break
    if got < n:
        raise CityGeoError(error)
    return tuple(np.concatenate(col)[:n] for col in zip(*parts, strict=True))


def random_poses(rng: np.random.Generator, x: np.ndarray, y: np.ndarray, grid: dict[str, Any], z_jitter: float,
                 **extra: Any) -> pd.DataFrame:
    """Poses at positions ``x, y``: the grid's camera height (plus a uniform ``z_jitter``), yaw uniform in
    [0, 360), pitch uniform over the grid's pitch range, ``pose`` numbered; ``extra`` columns last."""
    import pandas as pd

    n, height, pitch = len(x), camera_height_of(grid), np.asarray(grid["pitch"], float)
    return pd.DataFrame({
        "pose": np.arange(n, dtype=np.int64), "x": x, "y": y,
        "z": height + rng.uniform(-z_jitter, z_jitter, n) if z_jitter > 0 else np.full(n, height),
        "yaw_deg": rng.uniform(0.0, 360.0, n), "pitch_deg": rng.uniform(pitch.min(), pitch.max(), n), **extra,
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
    frame = with_geometry(with_heading(table), bundle)
    frame.attrs["citygeo"] = signature("poses")  # the output rule recognises it (is_pose_table)
    _atomic_geoparquet(frame, path)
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


def out_of_range(table: pd.DataFrame, bundle: Bundle) -> dict[str, np.ndarray]:
    """Rows of a pose table outside the documented ranges (module doc), by rule (boolean masks)."""
    (ox, oy), (w, h) = bundle.origin, bundle.size
    x, y = table["x"].to_numpy(np.float64), table["y"].to_numpy(np.float64)
    pitch, yaw, z = (table[c].to_numpy(np.float64) for c in ("pitch_deg", "yaw_deg", "z"))
    sx, sy = EXTENT_SLACK * max(w, 1.0), EXTENT_SLACK * max(h, 1.0)
    return {
        f"x outside the AOI's extent [{ox:.1f}, {ox + w:.1f}]": (x < ox - sx) | (x > ox + w + sx),
        f"y outside the AOI's extent [{oy:.1f}, {oy + h:.1f}]": (y < oy - sy) | (y > oy + h + sy),
        "pitch_deg outside (-90, 90)": (pitch <= -90.0) | (pitch >= 90.0),
        f"yaw_deg outside [-{MAX_YAW_DEG:g}, {MAX_YAW_DEG:g}]": np.abs(yaw) > MAX_YAW_DEG,
        f"z outside (0, {MAX_CAMERA_HEIGHT_M:g}] m above the ground": (z <= 0) | (z > MAX_CAMERA_HEIGHT_M),
    }


def _in_range(table: pd.DataFrame, bundle: Bundle, path: Path, skip_invalid: bool) -> pd.DataFrame:
    rules = out_of_range(table, bundle)
    bad = np.zeros(len(table), bool)
    for m in rules.values():
        bad |= m
    if not bad.any():
        table.attrs["skipped"] = {}
        return table
    counts = {rule: int(m.sum()) for rule, m in rules.items() if m.any()}
    rows = np.flatnonzero(bad)
    shown = ", ".join(map(str, rows[:8].tolist())) + (f" and {len(rows) - 8} more" if len(rows) > 8 else "")
    what = "; ".join(f"{rule}: {n}" for rule, n in counts.items())
    if not skip_invalid or bad.all():
        hint = "none is left to render" if skip_invalid else "fix them, or pass --skip-invalid to drop them"
        raise CityGeoError(f"{path}: {int(bad.sum())} of {len(table)} poses are out of range for the AOI "
                           f"{bundle.root} (rows {shown}; {what}); {hint}")
    out = table.loc[~bad].reset_index(drop=True)
    out.attrs["skipped"] = counts
    return out


def read_pose_table(path: str | Path, bundle: Bundle, mark_inside: bool = True, *, skip_invalid: bool = False
                    ) -> pd.DataFrame:
    """A pose table to render (see the module doc): the input columns (geometry dropped), ``z`` added when
    absent, ``valid`` and ``reason`` (``inside_building``; ``mark_inside=False``: every row valid, for a
    caller that tests the footprints itself, as :mod:`render.index_render` does per tile); rows out of range
    are an error (``skip_invalid``: dropped, counted by rule in ``attrs["skipped"]``)."""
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
            raise CityGeoError(f"{path}: its poses are in {name}, {bundle.root} is in {ours.name}; "
                               "write the poses in the AOI's CRS (`citygeo queries` does)")
    table = table.drop(columns=[c for c in ("geometry",) if c in table.columns]).reset_index(drop=True)
    missing = [c for c in REQUIRED if c not in table.columns]
    if missing:
        raise CityGeoError(f"{path}: the pose table lacks {', '.join(missing)} (columns x, y, yaw_deg, pitch_deg "
                           "and optionally z)")
    if len(table) == 0:
        raise CityGeoError(f"{path}: the pose table is empty")
    height = camera_height_of(bundle.meta["grid"])
    if "z" not in table.columns:
        table["z"] = height
    check_pose_columns(table, path)
    table = _in_range(table, bundle, path, skip_invalid)
    skipped = dict(table.attrs.get("skipped", {}))
    for c in ("view", "valid", "reason", "edge_count", "sky_top_fraction"):
        if c in table.columns:  # a rendered dataset's table given back: its render columns are redone
            table = table.drop(columns=c)
    inside = (inside_footprints(footprint_union(bundle), table["x"].to_numpy(), table["y"].to_numpy())
              if mark_inside else np.zeros(len(table), bool))
    table["valid"] = ~inside
    table["reason"] = np.where(inside, "inside_building", "")
    table.attrs["skipped"] = skipped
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
    g = poses["z"].to_numpy() - camera_height_of(bundle.meta["grid"])
    out = LinearNDInterpolator(pts, g)(x, y)
    near = np.isnan(out)
    if near.any():
        out[near] = NearestNDInterpolator(pts, g)(x[near], y[near])
    return out


def camera_draws(table: pd.DataFrame, recipe: str, seed: int) -> pd.DataFrame:
    """``table`` with the per-pose ``roll_deg`` and ``fov_deg`` of a :data:`CAMERA_RECIPES` recipe (its own
    generator, ``default_rng([seed, 2])``: the positions are those of the plain draw)."""
    if recipe not in CAMERA_RECIPES:
        raise CityGeoError(f"--recipe {recipe!r}: use {', '.join(CAMERA_RECIPES)}")
    r = CAMERA_RECIPES[recipe]
    rng = np.random.default_rng([int(seed), 2])
    n = len(table)
    out = table.copy()
    out["roll_deg"] = rng.uniform(-r["roll_deg"], r["roll_deg"], n)
    out["fov_deg"] = rng.uniform(*r["fov_deg"], n)
    return out


def with_gps(table: pd.DataFrame, error: float, seed: int = 0) -> pd.DataFrame:
    """``table`` with a simulated GPS fix per pose (see the module doc); ``error`` in metres, > 0."""
    if not (np.isfinite(error) and error > 0):
        raise CityGeoError(f"--gps-error {error:g}: must be more than 0 m")
    rng = np.random.default_rng([int(seed), 7919])  # its own stream: the poses do not change with it
    n = len(table)
    r = error * np.sqrt(rng.uniform(0.0, 1.0, n))
    a = rng.uniform(0.0, 2 * np.pi, n)
    out = table.copy()
    out["gps_x"] = out["x"].to_numpy(np.float64) + r * np.cos(a)
    out["gps_y"] = out["y"].to_numpy(np.float64) + r * np.sin(a)
    out["gps_radius_m"] = float(error)
    return out


def recipe_z_jitter(recipe: str | None, z_jitter: float) -> float:
    """The height jitter of a query draw: the one given, else the recipe's (an unknown recipe is an error)."""
    if recipe is not None and recipe not in CAMERA_RECIPES:
        raise CityGeoError(f"--recipe {recipe!r}: use {', '.join(CAMERA_RECIPES)}")
    if recipe is not None and not z_jitter:
        return float(CAMERA_RECIPES[recipe]["z_jitter"])
    return z_jitter


def with_draws(table: pd.DataFrame, recipe: str | None, gps_error: float | None, seed: int) -> pd.DataFrame:
    """A drawn pose table with a recipe's camera draws (:func:`camera_draws`) and a simulated GPS fix
    (:func:`with_gps`) where asked for."""
    if recipe is not None:
        table = camera_draws(table, recipe, seed)
    if gps_error is not None:
        table = with_gps(table, gps_error, seed)
    return table


def write_query_table(table: pd.DataFrame, bundle: Bundle, target: Path, out: str | Path) -> None:
    """:func:`write_poses` of a query table; an unwritable place is one CityGeoError naming ``out``."""
    try:
        write_poses(table, bundle, target)
    except OSError as exc:
        raise CityGeoError(f"{out}: cannot write there ({exc.strerror or exc})") from exc


def write_query_poses(aoi_dir: str | Path, out: str | Path, n: int, seed: int = 0, z_jitter: float = 0.0,
                      recipe: str | None = None, gps_error: float | None = None) -> dict[str, Any]:
    """Write ``n`` random free-space poses of the AOI to ``out`` (with a recipe's camera draws); returns a
    summary. ``gps_error``: add a simulated GPS fix per pose (:func:`with_gps`). An index's form is
    :func:`citygeo.index_queries.write_index_query_poses`."""
    bundle = read_bundle(aoi_dir)
    target = check_output_file(out, POSES_FILE, [aoi_dir])
    z_jitter = recipe_z_jitter(recipe, z_jitter)
    table = with_draws(free_space_poses(bundle, n, seed, z_jitter), recipe, gps_error, seed)
    write_query_table(table, bundle, target, out)
    return {"poses": str(out), "n": int(n), "seed": int(seed), "z_jitter": float(z_jitter), "recipe": recipe,
            "gps_error_m": gps_error,
            "aoi": str(bundle.root)}
