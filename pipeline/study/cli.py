"""``citygeo study CONFIG.toml -o DIR``: run an experiment grid (see :mod:`pipeline.study.runner`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from citygeo.checks import arg_int
from citygeo.cliargs import add_common_arguments, add_output_argument, emit, show_progress
from citygeo.errors import CityGeoError
from citygeo.figures import add_format_argument
from pipeline.study import runner as study


def add_study_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", type=Path, help="study config (TOML), e.g. configs/cpu_table1.toml")
    add_output_argument(p, "study folder; a rerun reuses what it holds")
    p.add_argument("--source", action="append", default=[], metavar="NAME=PATH",
                   help="use these files for the config's source NAME (repeat for several files; a * pattern "
                        "is expanded), e.g. --source berlin=tiles/LoD2_33_391_5817_1_BE.gml")
    p.add_argument("--device", default=None, help="training device: auto, cpu, cuda (default: the config's)")
    p.add_argument("--epochs", type=arg_int(1), default=None, help="override the config's training epochs")
    p.add_argument("--dry-run", action="store_true", help="list the datasets and cells, run nothing")
    add_common_arguments(p)
    add_format_argument(p, "the plots of the extras (transfer, LoD swap)", "png")


def run_study(args: argparse.Namespace) -> int:
    sources: dict[str, list[str]] = {}
    for kv in args.source:
        name, sep, path = kv.partition("=")
        if not sep or not name or not path:
            raise CityGeoError(f"--source {kv!r}: use NAME=PATH")
        sources.setdefault(name, []).append(path)
    cfg = study.load_config(args.config, sources)
    if args.device:
        cfg.train["device"] = args.device
    if args.epochs is not None:
        if args.epochs < 1:
            raise CityGeoError(f"--epochs {args.epochs}: must be at least 1")
        cfg.train["epochs"] = args.epochs
    extras = [k for k in cfg.extras if not k.startswith("_")]
    if args.dry_run:
        settings = study.train_settings(cfg)
        lines, datasets = [], []
        for spec, grid in cfg.datasets():
            srcs = [str(s) for s in cfg.sources[spec.source]]
            datasets.append({"label": study.dataset_label(spec, grid), "yaw_step": grid.yaw_step,
                             "pitch": list(grid.pitch), "sources": srcs})
            lines.append(f"dataset {datasets[-1]['label']} (yaw step {grid.yaw_step:g}, pitch "
                         f"{', '.join(f'{p:g}' for p in grid.pitch)}); sources {', '.join(srcs)}")
        cells = len(cfg.datasets()) * len(cfg.inputs) * len(cfg.seeds)
        lines.append(f"{cells} cells: inputs {', '.join(cfg.inputs)}, seeds {cfg.seeds}, tasks {''.join(cfg.tasks)}; "
                     f"training {settings}")
        lines.append(f"extras: {', '.join(extras) or 'none'}")
        emit(args, {"dry_run": True, "datasets": datasets, "cells": cells, "inputs": list(cfg.inputs),
                    "seeds": list(cfg.seeds), "tasks": list(cfg.tasks), "training": settings, "extras": extras},
             "\n".join(lines))
        return 0
    res = study.run_study(cfg, args.output, progress=show_progress(args), quiet=args.quiet,
                          figure_format=args.format or "png", inputs=[args.config])
    emit(args, {"study": str(res.root), "results": str(Path(res.root) / "results.md"), "rows": res.rows,
                "extras": extras, "seconds": res.seconds})  # the study logs its own closing line
    return 0
