"""Benchmark: building an AOI from the largest Berlin tile, and the in-building test's rate.

Compares the vectorized in-building test (one prepared union of footprints, ``shapely.intersects_xy``)
with a plain per-point loop over the footprints (``Polygon.intersects(Point)``) on the same points, in
the same run. Run: ``.venv/bin/python bench/aoi_build.py [--points N]``.
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import shapely

from citygeo.settings import BERLIN_SAMPLE

ROOT = Path(__file__).resolve().parents[1]

SAMPLE = BERLIN_SAMPLE


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--points", type=int, default=200_000)
    ap.add_argument("--loop-points", type=int, default=2_000, help="points for the slow per-point loop")
    args = ap.parse_args()

    from citygeo.aoi import GridOptions, build_aoi, inside_buildings
    from citygeo.load import load_city

    t0 = time.perf_counter()
    city = load_city(SAMPLE)
    t_load = time.perf_counter() - t0
    x0, y0, x1, y1 = city.extent()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        meta = build_aoi([SAMPLE], Path(tmp) / "aoi", center_xy=((x0 + x1) / 2, (y0 + y1) / 2),
                         size_m=(x1 - x0, y1 - y0),
                         options=GridOptions(preset="paper", step=10.0))
        t_aoi = time.perf_counter() - t0

    rng = np.random.default_rng(0)
    x = rng.uniform(x0, x1, args.points)
    y = rng.uniform(y0, y1, args.points)
    t0 = time.perf_counter()
    inside = inside_buildings(city, x, y)
    t_vec = time.perf_counter() - t0

    n = args.loop_points
    polys = [b.footprint for b in city.buildings]
    t0 = time.perf_counter()
    loop = np.array([any(p.intersects(shapely.Point(px, py)) for p in polys) for px, py in zip(x[:n], y[:n],
                                                                                               strict=True)])
    t_loop = time.perf_counter() - t0
    assert (loop == inside[:n]).all(), "the vectorized and the plain test disagree"

    out = {
        "source": SAMPLE.name,
        "buildings": len(city.buildings),
        "triangles": meta["counts"]["triangles"],
        "load_s": round(t_load, 3),
        "aoi_build_s": round(t_aoi, 3),
        "aoi_poses": meta["counts"]["train_poses"] + meta["counts"]["test_poses"],
        "inside_fraction": round(float(inside.mean()), 4),
        "vectorized_points_per_s": round(args.points / t_vec),
        "loop_points_per_s": round(n / t_loop),
        "speedup": round((args.points / t_vec) / (n / t_loop), 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
