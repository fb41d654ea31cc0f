"""Command-line layer of the learn stages (``citygeo train``, ``citygeo eval``, ``citygeo map``).

Import-light: torch is imported only when a command runs. ``add_*_arguments(parser)`` fills an argparse
parser; ``run_*(args)`` runs the stage and returns the exit status (errors are raised as
:class:`citygeo.errors.CityGeoError`, which the caller prints and turns into status 2).
"""

from __future__ import annotations

import argparse
import json
import sys

from learn.labels import ORIENTATIONS
from learn.presets import PRESETS as PRESET_NAMES

INPUT_HELP = "lean image type(s): edges, faces, depth, edges+faces, edges+faces+depth"


def add_train_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p = parser
    p.add_argument("dataset", help="dataset folder written by `citygeo render`")
    p.add_argument("-o", "--output", "--run-dir", dest="run_dir", required=True, help="run folder to write")
    p.add_argument("--task", choices=("A", "B", "C", "a", "b", "c"), default="A",
                   help="A: true poses, keep the last epoch (geo-matching); B: poses shuffled among the views "
                        "(the control); C: true poses, keep the best epoch on validation (geo-interpolation)")
    p.add_argument("--input", default="edges", help=INPUT_HELP + " (default edges)")
    p.add_argument("--preset", choices=sorted(PRESET_NAMES), default=None,
                   help="training settings to start from; the flags below override it (default: cpu-demo on a "
                        "CPU, paper on CUDA; see learn/presets.py)")
    # the settings a preset holds default to None here: given on the command line, a flag always wins
    p.add_argument("--arch", default=None,
                   help="resnet18, resnet34, resnet50, resnet50-c4 (ResNet-50 through conv4_x, 8.5 M parameters: "
                        "the paper's size), optionally with a width multiplier (resnet18-w0.25); default: the "
                        "preset's (resnet50-c4 for paper, resnet18-w0.25 for the CPU presets)")
    p.add_argument("--epochs", type=int, default=None, help="default: the preset's")
    p.add_argument("--batch-size", type=int, default=None, help="default: the preset's")
    p.add_argument("--lr", type=float, default=None, help="peak learning rate (default: the preset's)")
    p.add_argument("--weight-decay", type=float, default=None, help="default: the preset's, else 1e-4")
    p.add_argument("--optimizer", choices=("adamw", "adam"), default=None, help="default: the preset's")
    p.add_argument("--schedule", choices=("onecycle", "cosine", "constant"), default=None,
                   help="default: the preset's")
    p.add_argument("--loss", choices=("l2", "mse"), default=None,
                   help="l2: |Δposition| + |Δorientation| (the paper); mse: squared errors (default: the preset's)")
    p.add_argument("--orientation-weight", type=float, default=None,
                   help="weight of the orientation loss (1: the paper's unweighted sum; default: the preset's)")
    p.add_argument("--orientation", choices=ORIENTATIONS, default=None,
                   help="quaternion: the paper's w>=0 quaternion (jumps at yaw 180); circle: continuous "
                        "(cos, sin) of yaw and pitch (default: the preset's)")
    p.add_argument("--image-size", default=None, help="train at a reduced size, e.g. 80x60 from 160x120")
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--seed", type=int, default=0, help="initialization, data order; splits and shuffles too")
    p.add_argument("--split-seed", type=int, default=None, help="validation split (default: --seed)")
    p.add_argument("--label-seed", type=int, default=None, help="task B's label shuffle (default: --seed)")
    p.add_argument("--select", choices=("auto", "best", "last"), default="auto",
                   help="checkpoint to evaluate: auto = best on validation for C, last for A and B")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--amp", choices=("auto", "bf16", "fp16", "off"), default="auto",
                   help="mixed precision on CUDA (auto: bf16 where supported)")
    p.add_argument("--compile", action="store_true", help="torch.compile the model (CUDA)")
    p.add_argument("--cache", choices=("auto", "on", "off"), default="auto",
                   help="keep the images in memory (auto: when they take at most a third of free memory)")
    p.add_argument("--workers", type=int, default=None, help="data loader worker processes")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: the cores other processes leave free)")
    p.add_argument("--init", default=None, help="checkpoint or run folder to start from (transfer learning)")
    p.add_argument("--resume", action="store_true", help="continue the run in the folder from its last epoch")
    p.add_argument("--monitor-views", type=int, default=512, help="views scored each epoch for the curves")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.add_argument("--stop-after", type=int, default=None, help="stop after N epochs (resume later)")
    p.add_argument("--eval", dest="evaluate", action="store_true",
                   help="evaluate after training (the run's own split)")
    p.add_argument("--ddp", type=int, default=None, metavar="N",
                   help="train with DistributedDataParallel on N processes of this machine (runs torchrun; "
                        "--batch-size stays the global batch). Across machines start `torchrun ... -m "
                        "learn.train` on each (see docs/scale-out.md)")
    return p


def train_config(args: argparse.Namespace) -> dict:
    keys = ("dataset", "run_dir", "task", "input", "arch", "epochs", "batch_size", "lr", "weight_decay",
            "optimizer", "schedule", "loss", "orientation_weight", "orientation", "image_size", "val_fraction", "seed",
            "split_seed",
            "label_seed", "select", "device", "amp", "compile", "cache", "workers", "threads", "init", "resume",
            "monitor_views", "progress", "stop_after")
    cfg = {k: getattr(args, k) for k in keys if hasattr(args, k)}
    cfg["task"] = str(cfg.get("task", "A")).upper()
    from learn import presets

    return presets.apply(getattr(args, "preset", None), cfg.get("device"), cfg)


def run_train(args: argparse.Namespace) -> int:
    from learn import ddp, train

    cfg = train_config(args)
    if getattr(args, "ddp", None) is not None and not ddp.launched_by_torchrun():
        status = ddp.relaunch(args.ddp, ddp.train_argv(cfg))
        if status != 0:
            return status
        if getattr(args, "evaluate", False) and cfg.get("stop_after") is None:
            from learn import evaluate

            _print_metrics(evaluate.main(cfg["run_dir"], device=args.device))
        return 0
    result = train.main(train.TrainConfig.from_dict(cfg))
    if not ddp.is_rank_zero():
        return 0
    last = result.history[-1] if result.history else {}
    print(f"{result.run_dir}: {result.epochs_done}/{result.epochs} epochs in {result.seconds:.0f} s"
          + (f", {result.images_per_s:.0f} images/s" if result.images_per_s else "")
          + (f", best epoch {result.best_epoch} (val loss {result.best_val_loss:.4f})" if result.best_epoch else "")
          + (f", last train loss {last['train_loss']:.4f}" if last else ""))
    if getattr(args, "evaluate", False) and result.finished:
        from learn import evaluate

        _print_metrics(evaluate.main(result.run_dir, device=args.device))
    return 0


def add_eval_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p = parser
    p.add_argument("run_dir", help="run folder written by `citygeo train`")
    p.add_argument("--dataset", default=None, help="dataset folder (default: the one the run was trained on)")
    p.add_argument("--split", choices=("train", "test"), default=None,
                   help="train: the training views (tasks A, B: 1nn/3nn); test: the mid-point views (task C: "
                        "D<1/D<3). Default: the run's task's. A run trained with true poses can be evaluated "
                        "both ways.")
    p.add_argument("--checkpoint", default=None, help="best, last or a path (default: the run's selection)")
    p.add_argument("--device", default="auto")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    return p


def run_eval(args: argparse.Namespace) -> int:
    from learn import evaluate

    m = evaluate.main(args.run_dir, dataset=args.dataset, split=args.split, checkpoint=args.checkpoint,
                      device=args.device, batch_size=args.batch_size, progress=True)
    if args.json:
        print(json.dumps(m, indent=2))
    else:
        _print_metrics(m)
    return 0


def _print_metrics(m: dict) -> None:
    keys = ("1nn", "3nn", "D<1_2d", "D<3_2d", "D<1_4d", "D<3_4d", "xy_err_median_m", "yaw_err_median_deg",
            "pitch_err_median_deg")
    base = m.get("baseline", {})
    print(f"task {m['task']} ({m['split']} views, n={m['n']}, {m['checkpoint']} epoch {m['checkpoint_epoch']}):")
    for k in keys:
        if m.get(k) is not None:
            b = base.get(k)
            print(f"  {k:22s} {m[k]:8.3f}" + (f"   (constant prediction {b:.3f})" if b is not None else ""))
    print(f"  inference              {m['inference_ms_per_image']:.3f} ms/image on {m['device']}")
    sys.stdout.flush()


def add_map_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p = parser
    p.add_argument("run_dir", help="run folder written by `citygeo train`")
    p.add_argument("-o", "--output", required=True, help="PNG to write")
    p.add_argument("--split", choices=("train", "test"), default=None, help="default: the run's task's")
    p.add_argument("--measure", default=None, help="1nn, 3nn, D<1_2d, D<3_2d, D<1_4d or D<3_4d "
                                                    "(default: 1nn on training views, D<1_2d on mid-points)")
    p.add_argument("--aoi", default=None, help="AOI bundle folder for the footprints (default: render.json's)")
    p.add_argument("--dataset", default=None)
    p.add_argument("--device", default="auto")
    return p


def run_map(args: argparse.Namespace) -> int:
    from learn import evaluate

    out = evaluate.make_map(args.run_dir, args.output, split=args.split, measure=args.measure, aoi_dir=args.aoi,
                            dataset=args.dataset, device=args.device)
    print(out)
    return 0
