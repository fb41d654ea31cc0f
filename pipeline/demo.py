"""``citygeo demo``: the whole study on the Berlin LoD2 sample embedded in the package, with a report.

AOI -> render -> one training with true poses (evaluated on the training views: task A, and on the
mid-point views: task C, as the paper does) and one with shuffled poses (task B) -> evaluation ->
``DIR/report.md`` with Table 1's columns, the contact sheet, the sampling map, the distinctiveness maps
and the learning curves. It runs on :func:`pipeline.study.runner.run_study`, so a rerun reuses finished stages.

``--preset demo`` (default, CPU): the paper's dense angular grid (yaw 5°, pitch 0-15° step 3°) on a
60x60 m AOI at step 10 m, 80x60 images, a 0.7 M-parameter ResNet-18 at quarter width trained with the ``cpu``
preset (batch 64, 15 epochs); sized for about 10 minutes on 2 idle cores (measured times:
``docs/training-presets.md``). ``--preset paper``: 400x400 m at step 20 m, 160x120 images, ResNet-50, for a GPU.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Any

from citygeo.checks import arg_int, arg_positive
from citygeo.cliargs import add_common_arguments, add_output_argument, emit, show_progress
from citygeo.errors import CityGeoError
from citygeo.figures import add_format_argument, check_format
from citygeo.io import claim_dir, write_json
from citygeo.keys import check_keys
from citygeo.plots import sampling_map
from citygeo.settings import BERLIN_SAMPLE, SAMPLE_CENTER_XY, grid_preset, parse_range
from learn.evaluate import make_map
from learn.plots import learning_curves
from learn.runtime import cuda_available
from learn.settings import resolve_training
from pipeline.study import report
from pipeline.study import runner as study
from pipeline.study.keys import train_keys
from pipeline.study.runner import AOISpec, GridSpecEntry, StudyConfig
from render.camera import parse_image_size_px
from render.sheet import contact_sheet

logger = logging.getLogger("citygeo")

SAMPLE = BERLIN_SAMPLE
TILE_CENTER_XY = SAMPLE_CENTER_XY  # the sample is a 985 x 334 m strip: 400x400 m overhangs it
FIGURES = "figures"



def _from_grid_preset(name: str, center_xy: tuple[float, float], **extra: Any) -> dict[str, Any]:
    """A demo preset on the grid preset of that name (:data:`citygeo.settings.GRID_PRESETS`, its one owner)."""
    pre = grid_preset(name)
    return {"size": pre.size, "center_xy": center_xy, "step": pre.grid.step, "yaw_step": pre.grid.yaw_step,
            "pitch": pre.grid.pitch, "render_size": pre.image_size, **extra}


DEMO_PRESETS: dict[str, dict[str, Any]] = {
    "demo": _from_grid_preset("demo", SAMPLE_CENTER_XY, train="cpu", localize=40),
    "paper": _from_grid_preset("paper", TILE_CENTER_XY, train="gpu", localize=200),
}


def add_demo_arguments(p: argparse.ArgumentParser) -> None:
    add_output_argument(p, "demo folder; a rerun reuses its stages", default=Path("demo"))
    p.add_argument("--preset", choices=sorted(DEMO_PRESETS), default="demo",
                   help="demo: reduced area and network for a CPU, ~10 min on 2 cores (default); paper: "
                        "400x400 m, step 20, 160x120, ResNet-50 (for a GPU)")
    p.add_argument("--device", default="auto", help="training device: auto (CUDA when available), cpu, cuda")
    p.add_argument("--epochs", type=arg_int(1), default=None, help="training epochs (default: the preset's)")
    add_common_arguments(p)
    add_format_argument(p, "the report's figures", "png")
    # hidden overrides (tests, quick looks)
    for flag in ("--aoi-size", "--step", "--yaw-step"):
        p.add_argument(flag, type=arg_positive, default=None, help=argparse.SUPPRESS)
    p.add_argument("--pitch", default=None, help=argparse.SUPPRESS)
    p.add_argument("--render-size", default=None, help=argparse.SUPPRESS)
    p.add_argument("--train-option", action="append", default=[], metavar="KEY=VALUE", help=argparse.SUPPRESS)
    p.add_argument("--localize", type=arg_int(0), default=None, metavar="N", help=argparse.SUPPRESS)  # queries; 0: none


def demo_config(preset: str = "demo", *, device: str = "auto", epochs: int | None = None,
                aoi_size: float | None = None, step: float | None = None, yaw_step: float | None = None,
                pitch: tuple[float, ...] | None = None, render_size: tuple[int, int] | None = None,
                train: dict[str, Any] | None = None, localize: int | None = None) -> Any:
    """The demo as a one-dataset study config (``localize``: off-grid queries of the localization section,
    default the preset's; 0 leaves the section out)."""
    if preset not in DEMO_PRESETS:
        raise CityGeoError(f"unknown demo preset {preset!r}; use {' or '.join(DEMO_PRESETS)}")
    pre = DEMO_PRESETS[preset]
    size = (aoi_size, aoi_size) if aoi_size else pre["size"]
    tr: dict[str, Any] = {"preset": pre["train"], "device": device}  # epochs, batch, lr: the training preset's
    if epochs:
        tr["epochs"] = epochs
    rs = render_size or pre["render_size"]
    image_size = resolve_training(tr).get("image_size")
    if image_size:  # never train above the rendered size
        w, h = parse_image_size_px(str(image_size))
        if w > rs[0] or h > rs[1]:
            tr["image_size"] = None
    if train:
        check_keys(train, train_keys(), "--train-option")
    tr.update(train or {})
    n = pre["localize"] if localize is None else localize
    if n < 0:
        raise CityGeoError(f"--localize {n}: must be 0 or more")
    extras = {"localization": {"n": n}} if n else {}
    grid = GridSpecEntry(f"s{step or pre['step']:g}", step or pre["step"], yaw_step or pre["yaw_step"],
                         tuple(pitch) if pitch else pre["pitch"])
    return StudyConfig(
        name=f"demo ({preset})", sources={"berlin": [SAMPLE]},
        aois=[AOISpec("berlin", "berlin", size, center_xy=pre["center_xy"], label="Berlin Kreuzberg")],
        grids=[grid], inputs=["edges+faces"], tasks=["A", "B", "C"], seeds=[0], train=tr,
        render={"size": rs}, extras=extras,
        description="The demo on the Berlin LoD2 sample tile embedded in citygeo.")


def run_demo(args: argparse.Namespace) -> int:
    train: dict[str, Any] = {}
    for kv in args.train_option:
        k, sep, v = kv.partition("=")
        if not sep or not k:
            raise CityGeoError(f"--train-option {kv!r}: use KEY=VALUE")
        try:
            train[k] = json.loads(v)
        except ValueError:
            train[k] = v
    rs = None
    if args.render_size:
        rs = parse_image_size_px(args.render_size)
    cfg = demo_config(args.preset, device=args.device, epochs=args.epochs, aoi_size=args.aoi_size, step=args.step,
                      yaw_step=args.yaw_step, pitch=parse_range(args.pitch) if args.pitch else None,
                      render_size=rs, train=train, localize=args.localize)
    path = run(cfg, args.output, preset=args.preset, progress=show_progress(args), fmt=args.format or "png")
    emit(args, {"demo": str(args.output), "report": str(path), "preset": args.preset}, f"demo: report {path}")
    return 0


def run(cfg: Any, out: str | Path, *, preset: str = "demo", progress: bool = True, fmt: str = "png") -> Path:
    """Run the demo study in ``out`` and write ``out/report.md``; returns its path (figures as ``fmt``)."""
    t0 = time.perf_counter()
    load0 = _load()
    machine = machine_rate()
    out = Path(out)
    if preset == "paper" and not cuda_available() and cfg.train.get("device") != "cpu":
        logger.warning("demo: warning: --preset paper trains a ResNet-50 on 160x120 images; without a GPU this takes "
              "many hours (use the default preset on a CPU)")
    log = study.Log(not progress)
    out = claim_dir(out, study.STUDY_KIND, [SAMPLE])  # the output rule: before anything is written
    try:
        res = study.run_study(cfg, out, progress=progress, log=log)
        figs = figures(res, out / FIGURES, log, fmt)
    except BaseException as exc:  # keep the times of the stages that finished; a rerun resumes from them
        _timings(out, log.stages, time.perf_counter() - t0,
                 {"start": load0, "end": _load(), "cores": os.cpu_count()}, machine, failed=type(exc).__name__)
        raise
    seconds = time.perf_counter() - t0
    training_flops(out, log.stages)
    timings = _timings(out, log.stages, seconds, {"start": load0, "end": _load(), "cores": os.cpu_count()}, machine)
    path = out / "report.md"
    report.write_text(path, report.demo_markdown(res, figs, timings, preset))
    return path


def figures(res: Any, fig_dir: Path, log: Any, fmt: str = "png") -> dict[str, Path]:
    """The report's figures as ``fmt`` (png, pdf, svg), each redrawn only when missing or older than what it
    shows; keyed by their PNG names (the report's captions)."""
    import pandas as pd

    fig_dir.mkdir(parents=True, exist_ok=True)
    ds = res.datasets[0]
    row = res.rows[0]
    true_run, shuf_run = Path(row["runs"]["true"]), Path(row["runs"]["shuffled"])
    out: dict[str, Path] = {}

    fmt = check_format(fmt)

    def make(name: str, source: Path, draw: Any) -> None:
        path = fig_dir / f"{Path(name).stem}.{fmt}"
        t = time.perf_counter()
        fresh = path.is_file() and path.stat().st_mtime >= source.stat().st_mtime
        if not fresh:
            draw(path)
        out[name] = path
        log.stage(f"figure {name}", time.perf_counter() - t, fresh)

    import geopandas as gpd

    make("sampling_map.png", ds.dataset_dir / "poses.parquet",
         lambda p: sampling_map(gpd.read_parquet(ds.aoi_dir / "buildings.parquet"),
                                pd.read_parquet(ds.dataset_dir / "poses.parquet"), ds.aoi, p))
    make("contact_sheet.png", ds.dataset_dir / "render.json", lambda p: contact_sheet(ds.dataset_dir, p, n=16))
    make("contact_sheet_invalid.png", ds.dataset_dir / "render.json",
         lambda p: contact_sheet(ds.dataset_dir, p, n=8, invalid=True))
    make("distinctiveness_C.png", true_run / "eval_C.json",
         lambda p: make_map(true_run, p, split="test", aoi_dir=ds.aoi_dir))
    make("distinctiveness_A.png", true_run / "eval_A.json",
         lambda p: make_map(true_run, p, split="train", aoi_dir=ds.aoi_dir))
    for name, run in (("curves_true_poses.png", true_run), ("curves_shuffled_poses.png", shuf_run)):
        make(name, run / "metrics.jsonl", lambda p, run=run: _curves(run, p))
    return out


def _curves(run: Path, out: Path) -> None:
    """The run's learning curves: its own curves.png, redrawn from metrics.jsonl for another format."""
    if out.suffix == ".png" and (run / "curves.png").is_file():
        shutil.copyfile(run / "curves.png", out)
        return

    cfg = json.loads((run / "config.json").read_text())
    history = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    learning_curves(history, out, title=f"task {cfg.get('task')}: {cfg.get('arch')}, {cfg.get('input')}")


def _load() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def training_flops(out: Path, stages: list[dict[str, Any]]) -> None:
    """Each training stage's GFLOP per image (forward and backward, :func:`learn.models.training_gflop_per_image`)
    beside its images/s, so the report can say what share of the machine's matmul rate the training used."""
    from learn.models import training_gflop_per_image

    for st in stages:
        cfg_path = out / "runs" / st["stage"].removeprefix("train ") / "config.json"
        if st["stage"].startswith("train ") and st.get("images_per_s") and cfg_path.is_file():
            cfg = json.loads(cfg_path.read_text())
            st["gflop_per_image"] = round(training_gflop_per_image(cfg["arch"], int(cfg["in_channels"]),
                                                                   tuple(cfg["image_hw"])), 5)


def machine_rate() -> dict[str, Any]:
    """The machine's float32 matmul rate (GFLOP/s, 2048² on every core: :func:`learn.runtime.matmul_gflops`, about
    a second), so that the report's times compare across machines."""
    from learn.runtime import cpu_cores, matmul_gflops

    threads = cpu_cores()
    return {"matmul_gflops": round(matmul_gflops(threads), 1), "threads": threads}


def _timings(out: Path, stages: list[dict[str, Any]], seconds: float, load: dict[str, Any],
             machine: dict[str, Any] | None = None, failed: str | None = None) -> dict[str, Any]:
    """Append this call's stage times to ``timings.json`` (every call's, failed ones too); return them all."""
    path = out / "timings.json"
    doc = json.loads(path.read_text()) if path.is_file() else {"calls": []}
    if not out.is_dir():
        return doc
    doc["calls"].append({"seconds": round(seconds, 1), "stages": stages, "load_average": load, "failed": failed,
                         "machine": machine, "at": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())})
    write_json(path, doc)
    return doc
