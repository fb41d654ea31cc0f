"""Localizing across city models: queries rendered from one model, located in a run built from another.

The world is not the model: where a city has only OSM footprints the database is LoD1 (flat roofs at one
height) while the photographed city has its roofs. With the LoD swap's two AOI bundles of the same streets
(:func:`pipeline.study.experiments.lod_swap`: the same CRS, centre, size and grid) and a network trained on each
model's views, :func:`cross_model` draws ``n`` random off-grid poses in the free space of *both* models
(outside every footprint of either), renders them from each model (``citygeo render --poses``) and locates
every query set with every run: the 2 x 2 table (query model x run model) of within 1 m / 5 m and the
median errors, for the network alone and refined by render and compare (hypotheses rendered from the
run's own model). ``citygeo locate RUN_osm QUERIES_lod2`` is the same thing on the command line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from citygeo import queries
from citygeo.bundle import read_bundle
from citygeo.io import read_json, write_json
from locate.run import localize_dataset
from locate.search import search_preset
from render.run import render_aoi
from render.store import dataset_camera, open_dataset

COLUMNS = ("within_1m", "within_5m", "xy_err_median_m", "yaw_err_median_deg")
RESULT_JSON = "cross_model.json"


def common_free_poses(aoi_dirs: dict[str, Path], n: int, seed: int) -> Any:
    """``n`` random poses outside the footprints of every bundle (drawn in the first, kept where free in all)."""
    bundles = {m: read_bundle(p) for m, p in aoi_dirs.items()}
    first = next(iter(bundles.values()))
    unions = [queries.footprint_union(b) for b in bundles.values()]
    table = queries.free_space_poses(first, 4 * n, seed)
    free = np.ones(len(table), bool)
    for u in unions:
        free &= ~queries.inside_footprints(u, table["x"].to_numpy(), table["y"].to_numpy())
    table = table[free].head(n).reset_index(drop=True)
    table["pose"] = np.arange(len(table), dtype=np.int64)
    return table, first


def cross_model(aoi_dirs: dict[str, Path], datasets: dict[str, Path], runs: dict[str, Path], out: str | Path, *,
                n: int = 30, seed: int = 5, seeds: int = 4, search: str = "default") -> dict[str, Any]:
    """The 2 x 2 table of the module doc, kept in ``out/cross_model.json`` (reused while the settings match)."""
    out = Path(out)
    settings = {"n": int(n), "seed": int(seed), "seeds": int(seeds), "search": search,
                "runs": {m: str(p) for m, p in runs.items()}}
    cached = read_json(out / RESULT_JSON, missing_ok=True)
    if cached and cached.get("settings") == settings:
        return cached
    out.mkdir(parents=True, exist_ok=True)
    poses = out / "queries.parquet"
    if not poses.is_file():
        table, bundle = common_free_poses(aoi_dirs, n, seed)
        queries.write_poses(table, bundle, poses)
    rows: dict[str, dict[str, Any]] = {}
    for qm, aoi in aoi_dirs.items():
        qdir = out / f"queries_{qm}"
        camera = dataset_camera(open_dataset(datasets[qm]))
        if not (qdir / "render.json").is_file():
            render_aoi(aoi, qdir, image_size_px=(camera.width, camera.height), fov_deg=camera.fov_deg, poses=poses,
                       progress=False)
        valid = int(open_dataset(qdir).poses["valid"].astype(bool).sum())
        for rm, run in runs.items():
            if valid == 0:  # counted, not an error: the table says n = 0
                empty = {k: None for k in COLUMNS} | {"n": 0}
                rows[f"{qm}->{rm}"] = {"queries": qm, "run": rm, "refined": empty, "network": empty}
                continue
            res = localize_dataset(run, qdir, out / f"located_{qm}_in_{rm}", aoi_dir=aoi_dirs[rm],
                                   config=search_preset(search, seeds=seeds))
            m = res["metrics"]
            rows[f"{qm}->{rm}"] = {"queries": qm, "run": rm, "refined": {k: m.get(k) for k in (*COLUMNS, "n")},
                                   "network": {k: m["network"].get(k) for k in (*COLUMNS, "n")}}
    doc = {"settings": settings, "rows": rows}
    write_json(out / RESULT_JSON, doc)
    return doc


def cross_model_markdown(doc: dict[str, Any], names: dict[str, str]) -> str:
    """The table: one row per (query model, run model) and method."""
    head = ("| queries rendered from | located in a run of | method | n | within 1 m | within 5 m | median xy (m) "
            "| median yaw (°) |")
    lines = ["Off-grid queries rendered from one model, located with a network trained on (and hypotheses "
             "rendered from) each model:", "", head, "|---|---|---|---|---|---|---|---|"]
    for row in doc["rows"].values():
        for method in ("network", "refined"):
            r = row[method]
            vals = [f"{r[k]:.2f}" if isinstance(r.get(k), float) else "–" for k in COLUMNS]
            lines.append(f"| {names.get(row['queries'], row['queries'])} | {names.get(row['run'], row['run'])} | "
                         f"{'network + refine' if method == 'refined' else 'network'} | {r.get('n')} | "
                         + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"
