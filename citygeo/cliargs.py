"""Argument helpers shared by every command's CLI module (the ``citygeo`` CLI convention).

``-o/--output`` for what a command writes (older spellings such as ``--out`` kept as hidden aliases) and
``-q/--quiet`` for no progress bars and no status lines (the older ``--no-progress``, hidden, for no bars), and the
``citygeo`` logger every stage writes its status lines to (:func:`setup_logging`: stderr, INFO; ``-q``: WARNING).
"""

from __future__ import annotations

import argparse
import logging
import sys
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


def add_quiet_argument(p: argparse.ArgumentParser) -> None:
    """``-q/--quiet``: no progress bars, warnings only. The older ``--no-progress`` (hidden) keeps its meaning:
    no progress bars, status lines still shown."""
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars, no status lines (warnings only)")
    p.add_argument("--no-progress", dest="no_progress", action="store_true", help=argparse.SUPPRESS)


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


def setup_logging(quiet: bool) -> None:
    """The ``citygeo`` logger: status lines to stderr (INFO), warnings only with ``-q``."""
    logger = logging.getLogger("citygeo")
    if not any(getattr(h, "_citygeo", False) for h in logger.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(message)s"))
        handler._citygeo = True  # type: ignore[attr-defined]
        logger.addHandler(handler)
    logger.setLevel(logging.WARNING if quiet else logging.INFO)
