"""The ``citygeo`` command line: the registry of every command, one per stage, over the layers' CLI modules.

Each command's arguments and runner sit next to each other in its own package's CLI module
(:mod:`citygeo.commands`, :mod:`render.cli`, :mod:`learn.cli`, :mod:`locate.cli`, :mod:`pipeline.demo`,
:mod:`pipeline.study.cli`); this module lists them and imports only the module of the command being run. The
stages keep torch, Mitsuba, Dr.Jit, zarr and matplotlib imports inside the functions that use them, so parsing
any command stays fast.

Conventions of every command: ``-o/--output`` for what it writes, paths as :class:`pathlib.Path`, every option
with a help text and its default shown. Human text (status lines, progress bars, the summary of what was done)
goes to stderr through the ``citygeo`` logger; ``--json`` prints the command's result as one JSON object on stdout;
a command whose answer is data (``info --json``, the single-query ``locate``) prints it on stdout.
``-q/--quiet``: warnings only, no bars; ``-v/--verbose``: debug lines (:mod:`citygeo.cliargs`, added to every
command here). A user's mistake ends in one ``citygeo: error: ...`` line and exit status 2, never a traceback;
the exit statuses are :data:`citygeo.cliargs.EXIT_CODES`.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
import textwrap
from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, version
from typing import NoReturn

from citygeo.cliargs import EXIT_CODES, HelpFormatter, add_common_arguments, check_required, setup_logging
from citygeo.errors import CityGeoError, os_error_message

# name: (CLI module, add-arguments function, run function, help). A command's module is imported only when
# that command is parsed: its stages import pandas, geopandas, shapely at import time (about 1.5 s), which
# ``citygeo --help`` and the other commands must not wait for.
COMMANDS: dict[str, tuple[str, str, str, str]] = {
    "info": ("citygeo.commands", "add_info_arguments", "run_info", "what a city model file holds"),
    "extrude": ("citygeo.commands", "add_extrude_arguments", "run_extrude",
                "extrude OSM or footprint files to a LoD1 CityJSON city"),
    "aoi": ("citygeo.commands", "add_aoi_arguments", "run_aoi",
            "build an AOI bundle (crop, pose grid, in-building mask) from city models"),
    "tiles": ("citygeo.commands", "add_tiles_arguments", "run_tiles",
              "split a large city model into AOI bundles on a regular grid"),
    "queries": ("citygeo.commands", "add_queries_arguments", "run_queries",
                "random off-grid camera poses over an AOI's free space (render them with --poses)"),
    "render": ("render.cli", "add_render_arguments", "run_render", "render the lean images of an AOI"),
    "render-merge": ("render.cli", "add_merge_arguments", "run_merge", "merge rendered shards into one dataset"),
    "sheet": ("render.cli", "add_sheet_arguments", "run_sheet", "contact sheet of rendered views"),
    "corrupt": ("render.cli", "add_corrupt_arguments", "run_corrupt",
                "degrade a dataset's lean images as a real photo's segmentation would (holes, noise, occluders)"),
    "train": ("learn.cli", "add_train_arguments", "run_train", "train the pose-regression network"),
    "eval": ("learn.cli", "add_eval_arguments", "run_eval", "evaluate a run: the paper's metrics"),
    "map": ("learn.cli", "add_map_arguments", "run_map", "distinctiveness map of a run"),
    "export": ("learn.export", "add_export_arguments", "run_export",
               "export a run's network as safetensors weights with its config beside them"),
    "index": ("locate.index.cli", "add_index_arguments", "run_index",
              "build a localization index over an area of a city model (tiles, views, learned descriptor)"),
    "check": ("locate.index.check", "add_check_arguments", "run_check",
              "check that an index is whole: every part digested, every field of index.json checked"),
    "locate": ("locate.cli", "add_locate_arguments", "run_locate",
               "localize query views: the network's answer refined by render and compare"),
    "serve": ("pipeline.serve.cli", "add_serve_arguments", "run_serve",
              "localization as an HTTP service with a map page (POST /locate, GET /map, /health)"),
    "demo": ("pipeline.demo", "add_demo_arguments", "run_demo",
             "the whole study on the embedded Berlin sample: AOI, render, train A/B/C, evaluate, report"),
    "study": ("pipeline.study.cli", "add_study_arguments", "run_study",
              "run an experiment grid from a TOML config and write the paper's tables"),
}


THREADED = frozenset({"render", "locate", "index", "serve"})
"""Commands with ``--threads N``: Dr.Jit's pool and torch's threads, sized once (:mod:`render.threads`)."""


class Parser(argparse.ArgumentParser):
    """argparse with one ``citygeo: error: ...`` line (exit 2) for a bad flag or value, like every other error."""

    def error(self, message: str) -> NoReturn:
        where = "" if self.prog == "citygeo" else f"{self.prog}: "
        self.exit(2, f"citygeo: error: {where}{message} (see {self.prog} --help)\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; the arguments of ``command`` only (every command's when it is ``"*"``)."""
    parser = Parser(prog="citygeo", formatter_class=TopHelpFormatter,
                    description="Camera geo-localization from city geometry alone: city models "
                                "-> AOI -> lean images -> pose network -> study.",
                    epilog=epilog())
    parser.add_argument("--version", action="version", version=f"citygeo {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, add, run, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_, formatter_class=HelpFormatter)
        if command in (name, "*"):
            mod = importlib.import_module(module)
            getattr(mod, add)(p)
            if name in THREADED:
                from render.threads import add_threads_argument

                add_threads_argument(p)
            add_common_arguments(p)
            p.set_defaults(_run=getattr(mod, run))
    return parser


class TopHelpFormatter(argparse.RawDescriptionHelpFormatter, HelpFormatter):
    """``citygeo --help``: the epilog's lines as written (:func:`epilog` wraps them)."""


def epilog(width: int = 100) -> str:
    """Where output goes and what the exit status means (the end of ``citygeo --help``)."""
    lines = textwrap.wrap("Every command: human text (status lines, progress, the summary) on stderr; --json "
                          "prints the result as one JSON object on stdout; -q: warnings only; -v: debug lines.",
                          width)
    lines += ["", "exit status:"]
    for code, text in EXIT_CODES.items():
        lines += textwrap.wrap(text, width, initial_indent=f"  {code:<5d}", subsequent_indent=" " * 7)
    return "\n".join(lines)


def _version() -> str:
    try:
        return version("citygeo")
    except PackageNotFoundError:  # running from a source tree
        return "dev"


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    parser = build_parser(next((a for a in argv if a in COMMANDS), None))
    try:
        args = parser.parse_args(argv)
        if getattr(args, "_run", None):
            check_required(args, parser)
    except SystemExit as exc:  # a bad flag (one error line printed), --help or --version
        return exc.code if isinstance(exc.code, int) else 2
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    setup_logging(bool(getattr(args, "quiet", False)), int(getattr(args, "verbose", 0) or 0))
    logger = logging.getLogger("citygeo")
    if logger.isEnabledFor(logging.DEBUG):
        logger.debug("citygeo %s (Python %s): %s %s", _version(), sys.version.split()[0], args.command,
                     {k: str(v) for k, v in vars(args).items() if not k.startswith("_") and k != "command"})
    try:
        if args.command in THREADED:
            from render.threads import configure

            configure(getattr(args, "threads", None))  # once, before the command's first kernel
        return int(args._run(args) or 0)
    except CityGeoError as exc:
        print(f"citygeo: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return _closed_pipe()
    except OSError as exc:  # the system refused (full disk, read-only folder, ...): say what and where
        print(f"citygeo: error: {os_error_message(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("citygeo: interrupted; finished outputs are kept, unfinished ones were not written "
              "as complete (rerun to resume)", file=sys.stderr)
        return 130


def _closed_pipe() -> int:
    """The reader of stdout went away (``citygeo info F --json | head -1``): stop quietly, as Unix tools do.

    stdout is pointed at /dev/null so the interpreter's final flush does not fail again; the status is
    the shell's for a process ended by SIGPIPE.
    """
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
    return 128 + 13


if __name__ == "__main__":
    sys.exit(main())
