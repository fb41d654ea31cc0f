"""Argument helpers shared by every command's CLI module (the ``citygeo`` CLI convention).

* ``-o/--output`` for what a command writes (older spellings such as ``--out`` kept as hidden aliases).
* The output convention (:func:`add_common_arguments`, on every command): human text (status lines, the
  summary of what was done) goes to stderr through the ``citygeo`` logger; ``--json`` prints one JSON object, the
  command's result, on stdout (:func:`emit`); a command whose answer is data (``info --json``, the single-query
  ``locate``) prints that answer on stdout. ``-q/--quiet``: warnings only and no progress bars (the older
  ``--no-progress``, hidden: no bars, text still shown); ``-v/--verbose``: debug lines too (:func:`log_level`).
* :data:`EXIT_CODES`: what the exit status means (``citygeo --help`` and the README list them).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Defaults shown where they say something: not for flags, ``None`` or help that names its default."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if action.default in (None, False, True, [], argparse.SUPPRESS) or "default" in text:
            return text
        return super()._get_help_string(action)


def add_output_argument(p: argparse.ArgumentParser, help: str, *, aliases: tuple[str, ...] = (), dest: str = "output",
                        **kwargs: Any) -> None:
    """``-o/--output PATH`` (required unless ``default`` or ``required=False`` is given); ``aliases`` are older
    spellings, accepted but not shown in ``--help``."""
    kwargs.setdefault("type", Path)
    kwargs.setdefault("required", "default" not in kwargs)
    required = kwargs.pop("required")
    if aliases:  # an alias must be able to stand in for -o, so the requirement is checked after parsing
        p.add_argument("-o", "--output", dest=dest, help=help + (" (required)" if required else ""), **kwargs)
        for alias in aliases:
            p.add_argument(alias, dest=dest, help=argparse.SUPPRESS, **{k: v for k, v in kwargs.items()
                                                                         if k != "default"})
        if required:
            p.set_defaults(**{f"_required_{dest}": "-o/--output"})
    else:
        p.add_argument("-o", "--output", dest=dest, required=required, help=help, **kwargs)


def check_required(args: argparse.Namespace, parser: argparse.ArgumentParser | None = None) -> None:
    """The requirement :func:`add_output_argument` could not leave to argparse (an alias was given)."""
    for key, flag in vars(args).items():
        if key.startswith("_required_") and getattr(args, key.removeprefix("_required_"), None) is None:
            msg = f"the following arguments are required: {flag}"
            if parser is not None:
                parser.error(msg)
            raise SystemExit(msg)


def add_table_format_argument(p: argparse.ArgumentParser, what: str) -> None:
    """``--format parquet|gpkg`` of a command that writes pose or prediction tables: ``gpkg`` also writes each as
    a GeoPackage beside its GeoParquet file (:func:`citygeo.geoparquet.gpkg_beside`)."""
    p.add_argument("--format", choices=("parquet", "gpkg"), default="parquet",
                   help=f"gpkg: also write {what} as a GeoPackage beside the GeoParquet file (same name, .gpkg), "
                        "for GIS tools whose GDAL has no Parquet driver (default: parquet only)")


EXIT_CODES = {
    0: "success",
    1: "an unexpected internal error (a bug: Python prints its traceback; please report it), or the status of a "
       "failed worker process (`train --ddp`)",
    2: "a usage or data error: a bad flag or value, an unreadable or invalid input, an output that cannot be "
       "written (one `citygeo: error: ...` line on stderr)",
    130: "interrupted (Ctrl-C): finished outputs are kept, unfinished ones are not written as complete",
    141: "stdout was closed by its reader (`citygeo info F --json | head -1`), as for any Unix tool",
}
"""The exit statuses of ``citygeo`` (:func:`pipeline.cli.main`)."""

JSON_HELP = "print the result as one JSON object on stdout (human text stays on stderr)"


def add_common_arguments(p: argparse.ArgumentParser, json_help: str = JSON_HELP) -> None:
    """``--json``, ``-q/--quiet``, ``-v/--verbose`` (and the hidden ``--no-progress``) on a command's parser.

    Every command of the ``citygeo`` registry gets them (:func:`pipeline.cli.build_parser` calls this after the
    command's own arguments); an option the command already defines is left as it is, so calling it twice is
    harmless.
    """
    options: list[tuple[tuple[str, ...], dict[str, Any]]] = [
        (("--json",), {"action": "store_true", "help": json_help}),
        (("-q", "--quiet"), {"action": "store_true", "help": "no progress bars, no status lines (warnings only)"}),
        (("-v", "--verbose"), {"action": "count", "default": 0,
                               "help": "more detail on stderr: the citygeo logger's debug lines (-vv: every "
                                       "library's too)"}),
        (("--no-progress",), {"dest": "no_progress", "action": "store_true", "help": argparse.SUPPRESS}),
    ]
    for flags, kwargs in options:
        with contextlib.suppress(argparse.ArgumentError):  # the command defines it already (its own --json help)
            p.add_argument(*flags, **kwargs)


def add_quiet_argument(p: argparse.ArgumentParser) -> None:
    """The log-level and output options of a command: the same as :func:`add_common_arguments` (the older name)."""
    add_common_arguments(p)


def log_level(args: argparse.Namespace) -> int:
    """The ``citygeo`` logger's level of parsed arguments: WARNING with ``-q``, DEBUG with ``-v``, else INFO."""
    if getattr(args, "quiet", False):
        return logging.WARNING
    return logging.DEBUG if getattr(args, "verbose", 0) else logging.INFO


def emit(args: argparse.Namespace, result: dict[str, Any], text: str | Callable[[], str] | None = None) -> None:
    """A command's result: ``text`` (human lines) to stderr through the ``citygeo`` logger, and with ``--json``
    ``result`` as one JSON object on stdout. ``text`` may be a function, called only when the text is shown."""
    logger = logging.getLogger("citygeo")
    if text is not None and logger.isEnabledFor(logging.INFO):
        for line in (text() if callable(text) else text).splitlines():
            logger.info(line)
    if getattr(args, "json", False):
        print(json.dumps(result, default=_plain))
        sys.stdout.flush()


def _plain(obj: Any) -> Any:
    """JSON for what :func:`json.dumps` does not know: paths as strings, numpy scalars and arrays as numbers."""
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "item"):
        return obj.item()
    return str(obj)


def show_progress(args: argparse.Namespace) -> bool:
    """Whether progress bars may be drawn (they also switch off by themselves when stderr is not a terminal)."""
    return not (getattr(args, "quiet", False) or getattr(args, "no_progress", False))


class _StderrHandler(logging.StreamHandler):
    """A stream handler on whatever ``sys.stderr`` is when it writes (tests and tqdm swap it)."""

    @property  # type: ignore[override]
    def stream(self) -> object:
        return sys.stderr

    @stream.setter
    def stream(self, _value: object) -> None:
        pass


def setup_logging(quiet: bool = False, verbose: int = 0) -> None:
    """The ``citygeo`` logger: status lines to stderr; INFO, WARNING with ``quiet``, DEBUG with ``verbose``
    (``verbose >= 2``: the root logger too, so every library's debug lines show)."""
    logger = logging.getLogger("citygeo")
    if not any(getattr(h, "_citygeo", False) for h in logger.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(message)s"))
        handler._citygeo = True  # type: ignore[attr-defined]
        logger.addHandler(handler)
    ns = argparse.Namespace(quiet=quiet, verbose=verbose)
    logger.setLevel(log_level(ns))
    every = verbose >= 2 and not quiet
    logger.propagate = not every  # -vv: the root logger shows the libraries; citygeo's lines once, by its handler
    if every:
        logging.basicConfig(level=logging.DEBUG, format="%(name)s: %(message)s", stream=sys.stderr)
        logging.getLogger().setLevel(logging.DEBUG)
