"""Valid share of rendered datasets against the paper's (about 19 %: 37K valid of 190,512 training poses).

A measurement, not a test (it reads whatever datasets it is given). The table in docs/definitions.md came
from the two densest 300 x 300 m AOIs of the Berlin Kreuzberg strip (the shipped tiles hold no 400 m AOI),
at the paper's grid and image size, one render per field of view::

    citygeo aoi berlin_lod2_3910_5817.gml -o aoi_X --center-xy X,5817850 --size 300 --step 20 \\
        --yaw-step 5 --pitch 0:15:3                       # X = 391310 and 391620
    citygeo render aoi_X -o vs_X_fF --size 160x120 --fov F --split train   # F = 50, 60, 70
    python bench/valid_share.py vs_*

Each render gives both the share with the horizon counted as an edge (the default rule) and without it
(``render.json`` ``valid_share``: ``valid_horizon_counted`` / ``valid_horizon_not_counted``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

PAPER_SHARE = 37_000 / (21 * 21 * 72 * 6)  # 400x400 m at step 20: 21 x 21 positions, 72 yaws, 6 pitches


def rows(datasets: list[Path], split: str = "train") -> list[dict]:
    out = []
    for d in datasets:
        meta = json.loads((Path(d) / "render.json").read_text())
        s = meta["valid_share"].get(split) or meta["valid_share"]["all"]
        out.append({"dataset": Path(d).name, "fov": meta["fov_deg"], "size": "x".join(map(str, meta["size"])),
                    "poses": s["poses"], **{k: s[k] for k in ("inside_building", "few_edges", "little_sky",
                                                            "valid_horizon_counted", "valid_horizon_not_counted")}})
    return out


def markdown(table: list[dict]) -> str:
    lines = ["| dataset | fov | poses | inside building | few edges | little sky | valid (horizon counted) | "
             "valid (not counted) |", "|---|---|---|---|---|---|---|---|"]
    for r in table:
        lines.append(f"| {r['dataset']} | {r['fov']:g}° | {r['poses']:,} | {r['inside_building']:.1%} | "
                     f"{r['few_edges']:.1%} | {r['little_sky']:.1%} | {r['valid_horizon_counted']:.1%} | "
                     f"{r['valid_horizon_not_counted']:.1%} |")
    lines.append(f"| the paper (400x400 m, step 20) | ? | 190,512 | | | | {PAPER_SHARE:.1%} (37K) | |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("datasets", nargs="+", type=Path)
    p.add_argument("--split", default="train")
    args = p.parse_args()
    print(markdown(rows(args.datasets, args.split)))


if __name__ == "__main__":
    main()
