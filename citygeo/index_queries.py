"""``citygeo queries INDEX``: random off-grid poses over the free space of a whole localization index.

:func:`index_free_space_poses` draws ``x, y`` uniformly over the index's area (``index.json``'s
``extent.bbox``), keeps the positions that fall in one of its tiles and lie outside that tile's building
footprints (each tile's bundle holds every footprint near it, so the test is the AOI form's), and draws
yaw, pitch and height as :func:`citygeo.queries.free_space_poses` does. The table gets a ``tile`` column
(the tile whose scene renders the view).

:func:`write_index_query_poses` writes the table (with :func:`citygeo.queries.with_gps`'s simulated GPS fix
where asked).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from citygeo.bundle import Bundle
from citygeo.errors import CityGeoError
from citygeo.index_meta import IndexTiles, index_frame, read_index
from citygeo.io import check_output_file
from citygeo.queries import (
    POSES_FILE,
    footprint_union,
    inside_footprints,
    random_poses,
    recipe_z_jitter,
    rejection_sample,
    with_draws,
    write_query_table,
)
from citygeo.settings import camera_height_of

if TYPE_CHECKING:
    import pandas as pd


def index_free_space_poses(meta: dict[str, Any], n: int, seed: int = 0, z_jitter: float = 0.0) -> pd.DataFrame:
    """``n`` uniform random poses over the index's free space (see the module doc)."""
    if n < 1:
        raise CityGeoError(f"--n {n}: must be at least 1")
    grid = meta["grid"]
    height = camera_height_of(grid)
    if not (z_jitter >= 0 and np.isfinite(z_jitter)) or z_jitter >= height:
        raise CityGeoError(f"--z-jitter {z_jitter:g}: must be at least 0 and below the camera height ({height:g} m)")
    x0, y0, x1, y1 = (float(v) for v in meta["extent"]["bbox"])
    tiles = IndexTiles(meta)
    unions: dict[int, Any] = {}
    rng = np.random.default_rng(seed)

    def free(m: int) -> tuple[np.ndarray, ...]:
        x = rng.uniform(x0, x1, m)
        y = rng.uniform(y0, y1, m)
        t = tiles.tile_of(x, y)
        keep = t >= 0
        for i in np.unique(t[keep]):
            if i not in unions:
                unions[i] = footprint_union(tiles.bundle(int(i)))
            sel = np.flatnonzero(t == i)
            keep[sel] &= ~inside_footprints(unions[i], x[sel], y[sel])
        return x[keep], y[keep], t[keep]

    x, y, t = rejection_sample(n, free, f"{meta['root']}: the index's area has (almost) no free space outside its "
                                        "footprints")
    return random_poses(rng, x, y, grid, z_jitter, tile=np.asarray(tiles.names, object)[t])


def index_bundle(meta: dict[str, Any]) -> Bundle:
    """The index's frame as a :class:`citygeo.bundle.Bundle` (CRS and grid; no mesh), for writing pose tables."""
    return Bundle(Path(meta["root"]), index_frame(meta))


def write_index_query_poses(index_dir: str | Path, out: str | Path, n: int, seed: int = 0, z_jitter: float = 0.0,
                            recipe: str | None = None, gps_error: float | None = None, calibrating: bool = False
                            ) -> dict[str, Any]:
    """Write ``n`` random free-space poses of the index to ``out`` (with a recipe's camera draws,
    :data:`citygeo.queries.CAMERA_RECIPES`); returns a summary (``calibrating``: see
    :func:`citygeo.index_meta.read_index`). ``out`` follows the output rule (:mod:`citygeo.io`)."""
    target = check_output_file(out, POSES_FILE, [] if calibrating else [index_dir])  # calibrating: its own stage
    z_jitter = recipe_z_jitter(recipe, z_jitter)
    meta = read_index(index_dir, calibrating=calibrating)
    table = with_draws(index_free_space_poses(meta, n, seed, z_jitter), recipe, gps_error, seed)
    write_query_table(table, index_bundle(meta), target, out)
    return {"poses": str(out), "n": int(n), "seed": int(seed), "z_jitter": float(z_jitter), "recipe": recipe,
            "gps_error_m": gps_error, "index": str(index_dir)}
