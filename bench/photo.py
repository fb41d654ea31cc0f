"""Photo-ready queries on one AOI at the demo's scale: the goals table of docs/photos.md, measured.

Given a trained run (``--run``, its AOI and grid dataset as ``citygeo demo`` or ``citygeo train`` leave them)
it renders random off-grid query sets and locates them:

* ``photo-like``: ``citygeo queries --recipe photo-like`` (roll ±5°, field of view 50-75°, height ±0.5 m),
  ``render --poses``, ``corrupt --recipe photo-like --label-set cityscapes``; located from the label maps
  (silhouette score) with ``--fov-range 45:80 --roll --height``, ``--search wide`` (a sweep of the AOI adds
  seeds) and ``default``: within 5 m, median roll and fov errors;
* ``clean lean``: the same positions at the run's camera, lean images, lean score;
* ``label map 640x480``: each clean view's label map upscaled to 640x480 and given as ``--labels`` (the
  single-image path: fit, roles, silhouette score).

Prints one JSON document (and writes it to ``OUT/photo_bench.json``): per set the network's and the refined
answer's measures, the commands, and the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:] = [str(ROOT)] + [p for p in sys.path if Path(p or ".").resolve() != ROOT / "bench"]  # bench/locate.py


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", required=True, type=Path)
    ap.add_argument("-o", "--out", required=True, type=Path)
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--sets", default="photo-like,clean,labels640")
    args = ap.parse_args()
    from learn.runs import read_config
    from pipeline.cli import main as cli

    cfg = read_config(args.run)
    aoi = cfg["aoi_dir"]
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    sets = args.sets.split(",")
    doc: dict = {"run": str(args.run), "n": args.n, "load_start": os.getloadavg()[0], "sets": {}}

    def step(cmd: list[str]) -> None:
        t = time.perf_counter()
        assert cli(cmd) == 0, cmd
        doc.setdefault("commands", []).append(["citygeo", *cmd, f"# {time.perf_counter() - t:.0f} s"])

    def measures(folder: Path) -> dict:
        m = json.loads((folder / "metrics.json").read_text())
        keep = ("n", "within_1m", "within_5m", "xy_err_median_m", "yaw_err_median_deg", "roll_err_median_deg",
                "fov_err_median_deg", "z_err_median_m", "ms_per_query")
        return {"refined": {k: m.get(k) for k in keep}, "network": {k: m["network"].get(k) for k in keep},
                "score_mode": m.get("score_mode"), "query_kind": m.get("query_kind")}

    w, h = (int(v) for v in cfg.get("stored_wh") or [cfg["image_hw"][1], cfg["image_hw"][0]])
    if "photo-like" in sets:
        q = out / "photo_like.parquet"
        if not q.is_file():
            step(["queries", aoi, "-o", str(q), "--n", str(args.n), "--seed", str(args.seed), "--recipe",
                  "photo-like"])
        if not (out / "photo_render" / "render.json").is_file():
            step(["render", aoi, "--poses", str(q), "-o", str(out / "photo_render"), "--size", f"{w}x{h}", "--quiet"])
        if not (out / "photo_like" / "render.json").is_file():
            step(["corrupt", str(out / "photo_render"), "-o", str(out / "photo_like"), "--recipe", "photo-like",
                  "--label-set", "cityscapes", "--seed", str(args.seed), "--quiet"])
        for search in ("wide", "default"):
            located = out / f"photo_like_located_{search}"
            step(["locate", str(args.run), str(out / "photo_like"), "-o", str(located), "--fov-range", "45:80",
                  "--roll", "--height", "--search", search, "--quiet"])
            doc["sets"][f"photo-like (--search {search})"] = measures(located)
    if "clean" in sets or "labels640" in sets:
        q = out / "clean.parquet"
        if not q.is_file():
            step(["queries", aoi, "-o", str(q), "--n", str(args.n), "--seed", str(args.seed)])
        if not (out / "clean" / "render.json").is_file():
            step(["render", aoi, "--poses", str(q), "-o", str(out / "clean"), "--size", f"{w}x{h}", "--quiet"])
    if "clean" in sets:
        step(["locate", str(args.run), str(out / "clean"), "-o", str(out / "clean_located"), "--quiet"])
        doc["sets"]["clean lean"] = measures(out / "clean_located")
    if "labels640" in sets:
        doc["sets"]["label map 640x480"] = labels_640(args.run, out)
    doc["load_end"] = os.getloadavg()[0]
    (out / "photo_bench.json").write_text(json.dumps(doc, indent=1))
    print(json.dumps(doc, indent=1))


def labels_640(run: Path, out: Path) -> dict:
    """Each valid clean view's label map (cityscapes ids) upscaled to 640x480, located through the single-image
    path (one Localizer for all: the CLI would reload the network per image)."""
    from dataclasses import replace

    from PIL import Image

    from learn.runs import read_config
    from locate.localizer import Localizer, run_camera
    from locate.measures import locate_metrics
    from locate.photo.query import build_query
    from render.corrupt import label_roles
    from render.label_sets import encode_roles, label_set
    from render.store import open_dataset

    ds = open_dataset(out / "clean")
    q = ds.poses[ds.poses.valid.astype(bool) & (ds.poses.view >= 0)].sort_values("view")
    views = q.view.to_numpy()
    faces, depth = ds.read("faces", views), ds.read("depth", views)
    cs = label_set("cityscapes")
    base = run_camera(read_config(run))
    loc = Localizer(run, camera=base)
    folder = out / "labels640"
    folder.mkdir(exist_ok=True)
    pred, ms = [], []
    for i, v in enumerate(views):
        roles = label_roles(faces[i], depth[i], np.zeros_like(faces[i]), np.zeros_like(faces[i]))
        big = np.asarray(Image.fromarray(encode_roles(roles, cs)).resize((640, 480), Image.Resampling.NEAREST))
        path = folder / f"view{v}.png"
        Image.fromarray(big).save(path)
        t = time.perf_counter()
        fq = build_query(camera_size=(base.width, base.height), run_fov=base.fov_deg, labels=path,
                         label_set_name="cityscapes")
        loc_i = loc if fq.camera_fov(base.fov_deg) == base.fov_deg else Localizer(
            run, camera=replace(base, fov_deg=fq.camera_fov(base.fov_deg)))
        imgs = {"edges": fq.masks.edges, "faces": fq.masks.faces, "sky": fq.masks.sky}
        if fq.masks.unknown is not None:
            imgs["unknown"] = fq.masks.unknown
        prior, ans = loc_i.localize_view(imgs)
        ms.append(1e3 * (time.perf_counter() - t))
        pred.append((prior, ans.pose))
    true = {c: q[c].to_numpy(np.float64) for c in ("x", "y", "yaw_deg", "pitch_deg")}
    p = np.array([a for _, a in pred])
    n = np.array([b for b, _ in pred])
    cols = ("x", "y", "yaw_deg", "pitch_deg")
    refined = locate_metrics(true, {c: p[:, k] for k, c in enumerate(cols)}, np.array(ms))
    network = locate_metrics(true, {c: n[:, k] for k, c in enumerate(cols)}, np.array(ms))
    return {"refined": refined, "network": network, "score_mode": "silhouette", "query_kind": "labels (640x480 PNG)"}


if __name__ == "__main__":
    main()
