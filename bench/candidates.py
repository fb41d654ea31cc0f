"""Benchmark: recall@1/5/25/100 of the candidate stage alone, per query form and per channel (issue 27 part 2).

Over ``--index`` (built when missing from ``--source`` with ``citygeo index``, default the Delft OBJ of the
shared data, a city model nothing here was tuned on), draws ``--n`` random free-space views and renders four
query forms:

* ``clean``: the index's query camera (80x60, fov 60, pitch in the grid's range);
* ``corrupted``: the same views, edge drop 0.2, edge add 0.01, one occluder (the calibration's corruption);
* ``photo-like``: ``citygeo queries --recipe photo-like`` (roll ±5°, fov 50-75°, height ±0.5 m) corrupted with
  ``--recipe photo-like`` (distortion, trees, windows, missing vertical edges), read as lean edges and faces;
* ``labels``: the same views' Cityscapes label maps (trees and cars unknown), read as building / sky / unknown
  roles (edges: the role boundaries, as :func:`render.query_images.masks_from_roles` makes them).

Channels: ``descriptor`` (the index's learned descriptor: its views ranked, then their positions by first
occurrence), ``photo`` (the silhouette descriptor where the index has one), ``skyline`` (:mod:`learn.skyline`:
fov 60 for clean and corrupted views; fov 45-80, pitch and roll searched for photo-like and label maps) and
``fused`` (reciprocal rank, :mod:`learn.fusion`). A hit is a position within 5 m of the truth. Prints one JSON
object (and writes it to ``--out``): recall per form and channel, ms per query of each channel, the load.

With ``--locate N``: also end to end (:func:`locate.run.locate_dataset`, no prior) on the first ``N`` clean
views and ``N`` label maps (``--fov-range 45:80 --roll``), once with the descriptor's candidates alone (the
index before this work), once with every channel fused, and once with every channel and the coarse-to-fine
pass (``coarse`` 160 at 1/4 size): within 5 m / 1 m, recall@K of the fused candidates, the miss stages, ms.

Run: ``.venv/bin/python bench/candidates.py --index /tmp/delft_idx [--n 60] [--locate 30] [--data DIR]`` (DIR: the
shared data folder beside the checkout by default).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

KS = (1, 5, 25, 100)


def citygeo(*args: str) -> None:
    exe = Path(sys.executable).with_name("citygeo")
    p = subprocess.run([str(exe), *map(str, args), "-q"], capture_output=True, text=True)
    if p.returncode:
        raise SystemExit(f"citygeo {' '.join(map(str, args))} failed:\n{p.stderr[-2000:]}")


def query_sets(index: Path, work: Path, n: int, seed: int) -> dict[str, Path]:
    """Render (or reuse) the clean, corrupted and photo-like query sets (the last with its label maps)."""
    work.mkdir(parents=True, exist_ok=True)
    if not (work / "clean" / "render.json").is_file():
        citygeo("queries", index, "-o", work / "clean.parquet", "--n", str(n), "--seed", str(seed))
        citygeo("render", index, "--poses", work / "clean.parquet", "-o", work / "clean")
    if not (work / "corrupted" / "render.json").is_file():
        citygeo("corrupt", work / "clean", "-o", work / "corrupted", "--edge-drop", "0.2", "--edge-add", "0.01",
                "--occluders", "1", "--seed", str(seed))
    if not (work / "photo" / "render.json").is_file():
        citygeo("queries", index, "-o", work / "photo.parquet", "--n", str(n), "--seed", str(seed + 1),
                "--recipe", "photo-like")
        citygeo("render", index, "--poses", work / "photo.parquet", "-o", work / "photo_clean")
        citygeo("corrupt", work / "photo_clean", "-o", work / "photo", "--recipe", "photo-like", "--label-set",
                "cityscapes", "--seed", str(seed))
    if not (work / "photo_lean" / "render.json").is_file():  # the same damage, read as lean edges and faces
        citygeo("corrupt", work / "photo_clean", "-o", work / "photo_lean", "--recipe", "photo-like",
                "--seed", str(seed))
    return {"clean": work / "clean", "corrupted": work / "corrupted", "photo-like": work / "photo_lean",
            "labels": work / "photo"}


def read_form(path: Path, form: str) -> dict:
    """A query form's truth table and inputs: edges, faces and, for label maps, roles."""
    from locate.index.run import query_images
    from locate.run import label_queries
    from render.store import open_dataset

    ds = open_dataset(path)
    q, edges, faces = query_images(ds, None)
    unknown = None
    if form == "labels":  # as the localizer reads a label map: role edges, building, unknown
        edges, faces, _, unknown = label_queries(ds, q["view"].to_numpy())
    return {"q": q, "edges": edges, "faces": faces, "unknown": unknown}


def skyline_hypotheses(form: str, fov: float, pitch: tuple[float, float]) -> list:
    from learn.skyline import hypotheses

    pitches = np.arange(pitch[0], pitch[1] + 1e-9, 2.5)
    if form in ("clean", "corrupted"):
        return hypotheses([fov], pitches)
    return hypotheses([45.0, 55.0, 65.0, 75.0], pitches, [-4.0, 0.0, 4.0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--index", type=Path, required=True)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--source", default="obj/delft_3dfier_testarea.obj", help="under --data, to build the index")
    ap.add_argument("--crs", default="EPSG:28992")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--work", type=Path, default=None, help="query sets (default INDEX/../candidates_queries)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--views", type=int, default=2000, help="descriptor views retrieved per query")
    ap.add_argument("--forms", default="clean,corrupted,photo-like,labels", help="query forms, comma-separated")
    ap.add_argument("--locate", type=int, default=0, metavar="N", help="also end to end on N views of two forms")
    args = ap.parse_args()

    from citygeo.io import read_json
    from learn.descriptor import describe, descriptor_input, load_descriptor
    from learn.fusion import PositionLookup, fuse, positions_from_views, recall_at
    from learn.place_index import PlaceIndex
    from learn.skyline import load_skyline, match_staged, query_skyline, view_tops

    index = args.index
    if not (index / "index.json").is_file() or not read_json(index / "index.json").get("complete"):
        t0 = time.perf_counter()
        citygeo("index", args.data / args.source, "--crs", args.crs, "-o", index, "--steps", str(args.steps),
                "--calibration", "20")
        print(f"built {index} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    meta = read_index_meta(index)
    work = args.work or index.parent / "candidates_queries"
    sets = query_sets(index, work, args.n, args.seed)
    sky, positions = load_skyline(index / "skyline")
    lookup = PositionLookup(sky.xy)
    import pandas as pd

    views = pd.read_parquet(index / "database" / "views.parquet")
    view_pos = lookup(views[["x", "y"]].to_numpy())
    view_yaw = views["yaw_deg"].to_numpy(np.float64)
    model, _ = load_descriptor(index / "descriptor" / "model.pt")
    db = PlaceIndex(np.load(index / "database" / "descriptors.npy").astype(np.float32), "numpy")
    photo = None
    if (index / "photo" / "descriptors.npy").is_file():
        photo = (load_descriptor(index / "photo" / "model.pt")[0],
                 PlaceIndex(np.load(index / "photo" / "descriptors.npy").astype(np.float32), "numpy"))
    cam = meta["camera"]
    pitch = (min(meta["grid"]["pitch"]), max(meta["grid"]["pitch"]))
    result: dict = {"index": str(index), "n": args.n, "positions": len(sky), "views": len(views),
                    "build_stages": {k: v.get("seconds") for k, v in meta.get("stages", {}).items()},
                    "load_before": os.getloadavg()[0], "forms": {}}
    for form, path in sets.items():
        if form not in args.forms.split(","):
            continue
        d = read_form(path, form)
        q = d["q"]
        truth = q[["x", "y"]].to_numpy(np.float64)
        t0 = time.perf_counter()
        desc = describe(model, descriptor_input(d["edges"], d["faces"], tuple(model.spec.hw)))
        _, rows = db.search(desc, min(args.views, len(views)))
        r_desc = [positions_from_views(r, view_pos, view_yaw) for r in rows]
        ms_desc = (time.perf_counter() - t0) * 1000 / max(len(q), 1)
        r_photo = None
        if photo is not None:
            from learn.descriptor import silhouette_input

            pd_ = describe(photo[0], silhouette_input(d["faces"], d["unknown"], tuple(photo[0].spec.hw)))
            r_photo = [positions_from_views(r, view_pos, view_yaw, "photo")
                       for r in photo[1].search(pd_, min(args.views, len(views)))[1]]
        t0 = time.perf_counter()
        hyps = skyline_hypotheses(form, float(cam["fov_deg"]), pitch)
        rb, ru = view_tops(d["faces"], unknown=d["unknown"])
        from learn.fusion import Ranking

        r_sky = []
        yaw_err = []
        for i in range(len(q)):
            m = match_staged(sky, [query_skyline(rb[i], ru[i], d["faces"].shape[1], h) for h in hyps], max(KS))
            r_sky.append(Ranking(m.order, m.yaw_deg, "skyline"))
            near = np.hypot(*(sky.xy[m.order] - truth[i]).T) < 5.0
            if near.any():
                j = int(np.argmax(near))
                yaw_err.append(abs((m.yaw_deg[j] - float(q["yaw_deg"].iloc[i]) + 180) % 360 - 180))
        ms_sky = (time.perf_counter() - t0) * 1000 / max(len(q), 1)
        fused = [fuse([a, b], limit=max(KS)) for a, b in zip(r_desc, r_sky, strict=True)]
        row = {"queries": int(len(q)), "descriptor": recall_at(r_desc, sky.xy, truth, KS)}
        if r_photo is not None:
            row["photo"] = recall_at(r_photo, sky.xy, truth, KS)
        row["skyline"] = recall_at(r_sky, sky.xy, truth, KS)
        row["descriptor+skyline"] = recall_at(fused, sky.xy, truth, KS)
        if r_photo is not None:
            row["photo+skyline"] = recall_at([fuse([a, b], limit=max(KS)) for a, b in zip(r_photo, r_sky, strict=True)],
                                             sky.xy, truth, KS)
            row["all"] = recall_at([fuse([a, b, c], limit=max(KS))
                                    for a, b, c in zip(r_desc, r_photo, r_sky, strict=True)], sky.xy, truth, KS)
        result["forms"][form] = {
            **row,
            "ms_per_query": {"descriptor": round(ms_desc, 2), "skyline": round(ms_sky, 1)},
            "skyline_yaw_err_deg_median": float(np.median(yaw_err)) if yaw_err else None,
            "skyline_hypotheses": len(hyps),
        }
        print(form, json.dumps(result["forms"][form]), file=sys.stderr, flush=True)
    if args.locate:
        result["locate"] = end_to_end(index, sets, args.locate)
    result["load_after"] = os.getloadavg()[0]
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


def end_to_end(index: Path, sets: dict[str, Path], n: int) -> dict:
    """Within 5 m / 1 m, candidates' recall and misses of the localizer with each channel set (module doc)."""
    from locate.api import open_map
    from locate.index.candidates import IndexCandidates, index_channels
    from locate.index.citywide import config_with
    from locate.run import locate_dataset

    out: dict = {}
    every = index_channels(index)
    for name, channels, coarse in (("descriptor", ("descriptor",), 0), ("fused", every, 0),
                                   ("fused+coarse", every, 160)):
        m = open_map(index)
        b = m.backend
        if coarse:
            b = b.with_config(config_with(b.config, coarse=coarse, retrieve=max(coarse, b.config.retrieve)))
            m.backend = b
        b.channels = IndexCandidates(b, channels)
        for form, flags in (("clean", {}), ("labels", {"fov_range": (45.0, 80.0), "roll": True})):
            t0 = time.perf_counter()
            res = locate_dataset(m, sets[form], limit=n, no_prior=True, **flags)
            mt = res["metrics"]
            out[f"{name}/{form}"] = {k: mt.get(k) for k in ("n", "within_5m", "within_1m", "recall_at", "misses",
                                                           "ms_per_query", "hypotheses_per_query",
                                                           "localized_share", "precision_5m")}
            out[f"{name}/{form}"]["wall_s"] = round(time.perf_counter() - t0, 1)
            print(name, form, json.dumps(out[f"{name}/{form}"]), file=sys.stderr, flush=True)
    return out


def read_index_meta(index: Path) -> dict:
    from citygeo.io import read_json

    return read_json(index / "index.json")


if __name__ == "__main__":
    main()
