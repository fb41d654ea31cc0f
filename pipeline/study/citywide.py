"""The ``citywide`` extra of a study: "Localization over the whole sample" (``[extras.citywide]``).

An index (:mod:`locate.index.build`) over the study's city model, the embedded Kreuzberg strip by default
(``source``; ``bbox`` for a part of it; ``preset``, ``steps``, ``calibration`` for the index), then ``n``
random views over its free space (:mod:`citygeo.index_queries`, a simulated GPS fix ``gps_error`` metres
off), rendered over it, corrupted (``edge_drop``, ``edge_add``, ``occluders``) and located three ways: clean
views with no prior, corrupted views with no prior, clean views with the GPS prior. The section gives, per
way, within 1 m / 5 m, the localized share, the precision within 5 m of the localized answers, how often a
wrong answer was confident, and ms per query; and the figure of one query (:func:`locate.plots.citywide_figure`:
the query, the answer on the area's map, the retrieval candidates and the confidence). Everything is kept
under ``root`` and reused by a rerun. The whole strip takes about an hour on 2 cores; ``make demo`` does not
run it (``configs/citywide.toml`` does).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from citygeo import index_queries
from citygeo.errors import CityGeoError
from citygeo.io import read_json, write_json
from citygeo.settings import BERLIN_SAMPLE
from citygeo.tiles import parse_bbox
from locate.index.build import build_index
from locate.index.citywide import CityLocalizer
from locate.index.run import query_images
from locate.index.settings import index_preset
from locate.plots import citywide_figure
from locate.run import localize_index_dataset
from render import corrupt
from render.index_render import render_index_poses
from render.store import open_dataset

RESULT_JSON = "citywide.json"
WAYS = {"clean": "clean views, no prior", "corrupted": "corrupted views, no prior",
        "prior": "clean views, GPS prior"}
COLUMNS = ("n", "within_1m", "within_5m", "localized_share", "precision_5m", "wrong_confident_share", "ms_per_query")


@dataclass(frozen=True)
class CitywideOptions:
    """``[extras.citywide]`` keys (see the module doc)."""

    source: str = str(BERLIN_SAMPLE)
    bbox: str | None = None
    preset: str = "default"
    steps: int | None = None
    calibration: int | None = None
    n: int = 60
    seed: int = 21
    gps_error: float = 30.0
    edge_drop: float = 0.2
    edge_add: float = 0.01
    occluders: int = 1

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CitywideOptions:
        unknown = sorted(set(d) - set(cls.__dataclass_fields__))
        if unknown:
            raise CityGeoError(f"extras.citywide: unknown key(s) {', '.join(unknown)}; valid: "
                               f"{', '.join(sorted(cls.__dataclass_fields__))}")
        opts = cls(**d)
        if opts.n < 1:
            raise CityGeoError(f"extras.citywide.n {opts.n}: must be at least 1")
        return opts


def run_citywide(root: Path, opts: CitywideOptions, progress: bool = False) -> dict[str, Any]:
    """The extra (see the module doc); returns its record (``citywide.json``)."""
    done = read_json(root / RESULT_JSON, missing_ok=True)
    if done is not None and done.get("options") == asdict(opts):
        return done
    settings = index_preset(opts.preset, steps=opts.steps, calibration_queries=opts.calibration)
    index = root / "index"
    build_index([opts.source], index, bbox=parse_bbox(opts.bbox) if opts.bbox else None, preset=opts.preset,
                settings=settings, progress=progress)
    poses = root / "queries.parquet"
    index_queries.write_index_query_poses(index, poses, opts.n, seed=opts.seed, gps_error=opts.gps_error)
    render_index_poses(index, poses, root / "clean", progress=progress)
    if not (root / "corrupted" / "render.json").is_file():
        corrupt.corrupt_dataset(root / "clean", root / "corrupted",
                     corrupt.Corruption(opts.edge_drop, opts.edge_add, opts.occluders), seed=opts.seed)
    loc = CityLocalizer(index)
    rows: dict[str, Any] = {}
    for way, (qset, no_prior) in {"clean": ("clean", True), "corrupted": ("corrupted", True),
                                  "prior": ("clean", False)}.items():
        res = localize_index_dataset(index, root / qset, root / f"located-{way}", no_prior=no_prior, localizer=loc,
                                     progress=progress)
        rows[way] = {k: res["metrics"].get(k) for k in (*COLUMNS, "recall_at", "load_average")}
    ds = open_dataset(root / "clean")
    q, edges, faces = query_images(ds, 1)
    answer = loc.localize(edges, faces, None)[0]
    fig = citywide_figure(loc, edges[0], faces[0], answer, root / "citywide.png",
                          truth=q[["x", "y", "yaw_deg"]].iloc[0].to_numpy())
    meta = read_json(index / "index.json")
    doc = {"options": asdict(opts), "rows": rows, "figure": str(fig),
           "index": {k: meta.get(k) for k in ("counts", "build_seconds", "peak_memory_mb", "size_bytes")},
           "threshold": (meta.get("confidence") or {}).get("threshold")}
    write_json(root / RESULT_JSON, doc)
    return doc


def citywide_markdown(doc: dict[str, Any], figure_rel: str | None = None) -> str:
    """The study's section body: the table of the three ways and the figure."""
    ix = doc["index"]
    c = ix["counts"]
    lines = [f"An index of {c['tiles']} tiles and {c['descriptors']} views (built in {ix['build_seconds']:.0f} s, "
             f"peak memory {ix['peak_memory_mb']:.0f} MB, {ix['size_bytes'] / 1e6:.0f} MB on disk), "
             f"{doc['options']['n']} random views over its free space; confidence threshold "
             f"{doc['threshold'] or 0:.3f} (calibrated on the index's own held-out views).", "",
             "| queries | " + " | ".join(COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    for way, label in WAYS.items():
        r = doc["rows"].get(way, {})
        lines.append(f"| {label} | " + " | ".join(_fmt(r.get(k)) for k in COLUMNS) + " |")
    if figure_rel:
        lines += ["", f"![a query located over the index]({figure_rel})"]
    return "\n".join(lines) + "\n"


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    return f"{v:.3f}" if isinstance(v, float) and abs(v) < 100 else (f"{v:.0f}" if isinstance(v, float) else str(v))
