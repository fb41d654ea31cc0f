"""Command-line layer of the learn stages (``citygeo train``, ``citygeo eval``, ``citygeo map``).

``add_*_arguments(parser)`` fills an argparse parser; ``run_*(args)`` runs the stage and returns the exit
status (errors are raised as :class:`citygeo.errors.CityGeoError`, which the caller prints and turns into
status 2). The train options are the :class:`learn.train.TrainConfig` fields (same names, ``-`` for ``_``;
their defaults are the dataclass's), and :func:`train_config` reads them back by those fields.
``python -m learn`` runs ``citygeo train`` alone (the module torchrun starts for DDP: :mod:`learn.ddp`).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import MISSING, asdict, fields
from pathlib import Path
from typing import Any

from citygeo.checks import arg_int, arg_non_negative, arg_positive, arg_range
from citygeo.cliargs import (
    HelpFormatter,
    add_common_arguments,
    add_output_argument,
    add_table_format_argument,
    check_required,
    emit,
    setup_logging,
    show_progress,
)
from citygeo.errors import CityGeoError
from citygeo.figures import add_format_argument, figure_path
from citygeo.geoparquet import gpkg_beside
from citygeo.io import check_output_file
from learn import ddp, evaluate, train
from learn.data import INPUTS
from learn.labels import ORIENTATIONS
from learn.optim import LOSSES, OPTIMIZERS, SCHEDULES
from learn.plots import MAP_FILE
from learn.runs import SELECTIONS, TASKS
from learn.settings import resolve_training
from learn.train import TrainConfig
from learn.training_presets import NO_PRESET, NOT_FROM_PRESET, TRAINING_PRESETS

INPUT_HELP = f"lean image type(s): {', '.join(INPUTS)}"
DEFAULTS: dict[str, Any] = {f.name: f.default for f in fields(TrainConfig) if f.default is not MISSING}
PRESET_KEYS = tuple(sorted({k for p in TRAINING_PRESETS.values() for k in p} - set(NOT_FROM_PRESET)))
"""The settings some preset holds: their flags default to None, so one given on the command line always wins
over the preset (even where it equals a built-in default); :func:`learn.settings.resolve_training` merges."""


def add_train_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p, d = parser, {**DEFAULTS, **{k: None for k in PRESET_KEYS}}  # None: the preset's value
    p.add_argument("dataset", type=Path, help="dataset folder written by `citygeo render`")
    add_output_argument(p, "run folder to write", aliases=("--run-dir",), dest="run_dir")
    p.add_argument("--task", choices=(*TASKS, *(t.lower() for t in TASKS)), default=d["task"],
                   help="A: true poses, keep the last epoch (geo-matching); B: poses shuffled among the views "
                        "(the control); C: true poses, keep the best epoch on validation (geo-interpolation)")
    p.add_argument("--input", default=d["input"], help=INPUT_HELP)
    p.add_argument("--preset", choices=[*sorted(TRAINING_PRESETS), NO_PRESET], default=None,
                   help="training settings to start from; the flags given override it (default: cpu-demo on a "
                        "CPU, paper on CUDA; none: the built-in defaults; see learn/training_presets.py)")
    p.add_argument("--arch", default=d["arch"],
                   help="resnet18, resnet34, resnet50, resnet50-c4 (ResNet-50 through conv4_x, 8.5 M parameters: "
                        "the paper's size), optionally with a width multiplier (resnet18-w0.25); default: the "
                        "preset's (resnet50-c4 for paper, resnet18-w0.25 for the CPU presets)")
    p.add_argument("--epochs", type=arg_int(1), default=d["epochs"], help="training epochs (default: the preset's)")
    p.add_argument("--batch-size", type=arg_int(2), default=d["batch_size"],
                   help="global batch size (default: the preset's)")
    p.add_argument("--lr", type=arg_positive, default=d["lr"], help="peak learning rate (default: the preset's)")
    p.add_argument("--weight-decay", type=arg_non_negative, default=d["weight_decay"],
                   help="weight decay (not on biases, norms)")
    p.add_argument("--optimizer", choices=OPTIMIZERS, default=d["optimizer"],
                   help="optimizer (default: the preset's, else adamw)")
    p.add_argument("--schedule", choices=SCHEDULES, default=d["schedule"],
                   help="learning-rate schedule (default: the preset's)")
    p.add_argument("--warmup", type=arg_range(0, 1, hi_open=True), default=d["warmup"],
                   help="share of the steps spent warming up")
    p.add_argument("--loss", choices=LOSSES, default=d["loss"],
                   help="l2: |Δposition| + |Δorientation| (the paper); mse: squared errors")
    p.add_argument("--orientation-weight", type=arg_positive, default=d["orientation_weight"],
                   help="weight of the orientation loss (1: the paper's unweighted sum; default: the preset's)")
    p.add_argument("--orientation", choices=ORIENTATIONS, default=d["orientation"],
                   help="quaternion: the paper's w>=0 quaternion (jumps at yaw 180); circle: continuous "
                        "(cos, sin) of yaw and pitch (default: the preset's)")
    p.add_argument("--image-size", default=d["image_size"], metavar="WxH",
                   help="train at a reduced size in pixels, e.g. 80x60 from 160x120 (default: the preset's, else "
                        "the stored size)")
    p.add_argument("--val-fraction", type=arg_range(0, 1, hi_open=True), default=d["val_fraction"],
                   help="share of views for validation")
    p.add_argument("--seed", type=arg_int(0), default=d["seed"],
                   help="initialization, data order; splits and shuffles too")
    p.add_argument("--split-seed", type=arg_int(0), default=d["split_seed"], help="validation split (default: --seed)")
    p.add_argument("--label-seed", type=arg_int(0), default=d["label_seed"],
                   help="task B's label shuffle (default: --seed)")
    p.add_argument("--select", choices=SELECTIONS, default=d["select"],
                   help="checkpoint to evaluate: auto = best on validation for C, last for A and B")
    p.add_argument("--device", default=d["device"], help="auto, cpu, cuda or cuda:N")
    p.add_argument("--amp", choices=("auto", "bf16", "fp16", "off"), default=d["amp"],
                   help="mixed precision on CUDA (auto: bf16 where supported)")
    p.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=d["channels_last"],
                   help="channels-last memory format (default: on; faster on CPU and CUDA)")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the model (on the CPU it needs a C++ compiler: without one it trains eagerly)")
    p.add_argument("--cache", choices=("auto", "on", "off"), default=d["cache"],
                   help="keep the images in memory (auto: when they take at most a third of free memory)")
    p.add_argument("--workers", type=arg_int(0), default=d["workers"],
                   help="data loader worker processes (default: 0 on the CPU, up to 8 on CUDA)")
    p.add_argument("--threads", type=arg_int(1), default=d["threads"],
                   help="torch CPU threads (default: the cores other processes leave free)")
    p.add_argument("--init", type=Path, default=d["init"],
                   help="checkpoint or run folder to start from (transfer learning)")
    p.add_argument("--resume", action="store_true", help="continue the run in the folder from its last epoch")
    p.add_argument("--monitor-views", type=arg_int(0), default=d["monitor_views"],
                   help="views scored each epoch for the curves")
    add_common_arguments(p)
    p.add_argument("--stop-after", type=arg_int(1), default=d["stop_after"], help="stop after N epochs (resume later)")
    p.add_argument("--eval", dest="evaluate", action="store_true",
                   help="evaluate after training (the run's own split)")
    p.add_argument("--augment", default=None, metavar="edge-drop=P,edge-add=P,occluders=K,photo=P",
                   help="corrupt the training images on the fly (learn.augment), e.g. "
                        "edge-drop=0.2,edge-add=0.01,occluders=1; photo=P: a share P of the views as label maps "
                        "through random cameras (fov 40-90, roll ±10°, segmenter damage)")
    p.add_argument("--ddp", type=arg_int(1), default=None, metavar="N",
                   help="train with DistributedDataParallel on N processes of this machine (runs torchrun; "
                        "--batch-size stays the global batch). Across machines start `torchrun ... -m "
                        "learn` on each (see docs/scale-out.md)")
    return p


def train_config(args: argparse.Namespace) -> dict[str, Any]:
    """The training settings of parsed ``citygeo train`` arguments (by the :class:`TrainConfig` fields)."""
    cfg = {f.name: getattr(args, f.name) for f in fields(TrainConfig) if hasattr(args, f.name)}
    for key in ("dataset", "run_dir", "init"):
        if cfg.get(key) is not None:
            cfg[key] = str(cfg[key])
    cfg["progress"] = show_progress(args)
    cfg["task"] = str(cfg.get("task", "A")).upper()
    cfg = {**cfg, **resolve_training(flags=cfg)}  # an option not given and held by no preset stays None
    for key in PRESET_KEYS:  # held by other presets, not this one: the built-in default
        if cfg.get(key) is None:
            cfg[key] = DEFAULTS.get(key)
    return cfg


def run_train(args: argparse.Namespace) -> int:
    cfg = train_config(args)
    if getattr(args, "ddp", None) is not None and not ddp.launched_by_torchrun():
        status = ddp.relaunch(args.ddp, ddp.train_argv(cfg))
        if status != 0:
            return status
        out: dict[str, Any] = {"run_dir": str(cfg["run_dir"]), "ddp": args.ddp}
        if getattr(args, "evaluate", False) and cfg.get("stop_after") is None:
            m = evaluate.evaluate_run(cfg["run_dir"], device=args.device)
            out["metrics"] = m
            emit(args, out, lambda: metrics_text(m))
        else:
            emit(args, out, f"{cfg['run_dir']}: trained on {args.ddp} processes")
        return 0
    result = train.train_run(TrainConfig.from_dict(cfg))
    if not ddp.is_rank_zero():
        return 0
    last = result.history[-1] if result.history else {}
    summary: dict[str, Any] = {**{k: v for k, v in asdict(result).items() if k != "history"},
                               "finished": result.finished, "last_epoch": last}
    text = (f"{result.run_dir}: {result.epochs_done}/{result.epochs} epochs in {result.seconds:.0f} s"
            + (f", {result.images_per_s:.0f} images/s" if result.images_per_s else "")
            + (f", best epoch {result.best_epoch} (val loss {result.best_val_loss:.4f})" if result.best_epoch else "")
            + (f", last train loss {last['train_loss']:.4f}" if last else ""))
    if getattr(args, "evaluate", False) and result.finished:
        m = evaluate.evaluate_run(result.run_dir, device=args.device)
        summary["metrics"] = m
        text += "\n" + metrics_text(m)
    emit(args, summary, text)
    return 0


def add_eval_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p = parser
    p.add_argument("run_dir", type=Path, help="run folder written by `citygeo train`")
    p.add_argument("--dataset", type=Path, default=None,
                   help="dataset folder (default: the one the run was trained on)")
    p.add_argument("--split", choices=("train", "test"), default=None,
                   help="train: the training views (tasks A, B: 1nn/3nn); test: the mid-point views (task C: "
                        "D<1/D<3). Default: the run's task's. A run trained with true poses can be evaluated "
                        "both ways.")
    p.add_argument("--checkpoint", default=None, help="best, last or a path (default: the run's selection)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--batch-size", type=arg_int(1), default=256, help="inference batch size")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object on stdout")
    add_table_format_argument(p, "RUN/predictions.parquet")
    add_common_arguments(p)
    return p


def _fov_of(run_dir: Path, dataset: Path | None) -> float | None:
    """The evaluated dataset's horizontal field of view (the view cones of a GeoPackage), None if unknown."""
    from learn.runs import read_config
    from render.store import dataset_camera, open_dataset

    try:
        return float(dataset_camera(open_dataset(evaluate.dataset_path(read_config(run_dir), dataset))).fov_deg)
    except Exception:  # noqa: BLE001 - a missing camera leaves the cones out, never the table
        return None


def run_eval(args: argparse.Namespace) -> int:
    m = evaluate.evaluate_run(args.run_dir, dataset=args.dataset, split=args.split, checkpoint=args.checkpoint,
                      device=args.device, batch_size=args.batch_size, progress=show_progress(args))
    if args.format == "gpkg":
        gpkg_beside(Path(args.run_dir) / "predictions.parquet", _fov_of(args.run_dir, args.dataset))
    emit(args, m, lambda: metrics_text(m))
    return 0


def metrics_text(m: dict[str, Any]) -> str:
    """The paper's metrics of an evaluation (:func:`learn.evaluate.evaluate_run`) as lines of text."""
    keys = ("1nn", "3nn", "D<1_2d", "D<3_2d", "D<1_4d", "D<3_4d", "xy_err_median_m", "yaw_err_median_deg",
            "pitch_err_median_deg")
    base = m.get("baseline", {})
    lines = [f"task {m['task']} ({m['split']} views, n={m['n']}, {m['checkpoint']} epoch {m['checkpoint_epoch']}):"]
    for k in keys:
        if m.get(k) is not None:
            b = base.get(k)
            lines.append(f"  {k:22s} {m[k]:8.3f}" + (f"   (constant prediction {b:.3f})" if b is not None else ""))
    lines.append(f"  inference              {m['inference_ms_per_image']:.3f} ms/image on {m['device']}")
    return "\n".join(lines)


def add_map_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p = parser
    p.add_argument("run_dir", type=Path, help="run folder written by `citygeo train`")
    add_output_argument(p, "image to write (.png, .pdf or .svg)")
    add_format_argument(p, "the map")
    p.add_argument("--split", choices=("train", "test"), default=None,
                   help="train or test views (default: the run's task's)")
    p.add_argument("--measure", default=None, help="1nn, 3nn, D<1_2d, D<3_2d, D<1_4d or D<3_4d "
                                                    "(default: 1nn on training views, D<1_2d on mid-points)")
    p.add_argument("--aoi", type=Path, default=None,
                   help="AOI bundle folder for the footprints (default: render.json's)")
    p.add_argument("--dataset", type=Path, default=None,
                   help="dataset folder (default: the one the run was trained on)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    add_common_arguments(p)
    return p


def run_map(args: argparse.Namespace) -> int:
    path = check_output_file(figure_path(args.output, args.format), MAP_FILE,
                             [args.run_dir, args.aoi, args.dataset])
    out = evaluate.make_map(args.run_dir, path, split=args.split,
                            measure=args.measure, aoi_dir=args.aoi,
                            dataset=args.dataset, device=args.device)
    emit(args, {"map": str(out), "split": args.split, "measure": args.measure}, f"map: wrote {out}")
    return 0


def train_main(argv: Sequence[str] | None = None) -> int:
    """``python -m learn``: ``citygeo train`` on its own (what torchrun starts on each process)."""
    parser = argparse.ArgumentParser(prog="python -m learn", description="train the pose-regression network",
                                     formatter_class=HelpFormatter)
    add_train_arguments(parser)
    args = parser.parse_args(argv)
    check_required(args, parser)
    setup_logging(args.quiet, args.verbose)
    try:
        return run_train(args)
    except CityGeoError as exc:
        print(f"citygeo: error: {exc}", file=sys.stderr)
        return 2
