"""``citygeo study CONFIG.toml -o DIR``: run an experiment grid (see :mod:`pipeline.study`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from citygeo.checks import arg_int
from citygeo.cliargs import add_output_argument, add_quiet_argument, show_progress
from citygeo.errors import CityGeoError
from citygeo.figures import add_format_argument
from pipeline import study


def add_study_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", type=Path, help="study config (TOML), e.g. configs/cpu_table1.toml")
    add_output_argument(p, "study folder; a rerun reuses what it holds")
    p.add_argument("--source", action="append", default=[], metavar="NAME=PATH",
                   help="use these files for the config's source NAME (repeat for several files; a * pattern "
                        "is expanded), e.g. --source berlin=tiles/LoD2_33_391_5817_1_BE.gml")
    p.add_argument("--device", default=None, help="training device: auto, cpu, cuda (default: the config's)")
    p.add_argument("--epochs", type=arg_int(1), default=None, help="override the config's training epochs")
    p.add_argument("--dry-run", action="store_true", help="list the datasets and cells, run nothing")
    add_quiet_argument(p)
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
    if args.dry_run:
        settings = study.train_settings(cfg)
        for spec, grid in cfg.datasets():
            srcs = ", ".join(map(str, cfg.sources[spec.source]))
            print(f"dataset {study.dataset_label(spec, grid)} (yaw step {grid.yaw_step:g}, pitch "
                  f"{', '.join(f'{p:g}' for p in grid.pitch)}); sources {srcs}")
        print(f"{len(cfg.datasets()) * len(cfg.inputs) * len(cfg.seeds)} cells: inputs {', '.join(cfg.inputs)}, "
              f"seeds {cfg.seeds}, tasks {''.join(cfg.tasks)}; training {settings}")
        print(f"extras: {', '.join(k for k in cfg.extras if not k.startswith('_')) or 'none'}")
        return 0
    study.run_study(cfg, args.output, progress=show_progress(args), quiet=args.quiet,
                    figure_format=args.format or "png", inputs=[args.config])
    return 0
