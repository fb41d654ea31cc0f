"""Figure files: one format switch (``--format png|pdf|svg``), atomic saving, plain log-axis ticks.

* :func:`figure_path`: the file a figure command writes, from ``-o`` and ``--format``: the format names the
  suffix (``-o sheet --format pdf`` writes ``sheet.pdf``); without ``--format`` the suffix of ``-o`` decides
  (``.png`` when it has none). A suffix that contradicts ``--format``, or one that is not png/pdf/svg, is
  one clear error.
* :func:`save_figure`: :func:`citygeo.io.write_figure` (a temporary file beside the target, renamed into
  place) for a checked path; the figure is closed. PDF and SVG keep text as text and the images as embedded rasters.
* :data:`BUILDING_FACE` / :data:`BUILDING_EDGE`: the colour of buildings on every map.
* :func:`plain_log_ticks`: tick labels on a log axis as plain numbers (0.2, 0.5, 1, 2) instead of
  matplotlib's ``2×10⁰``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from citygeo import io
from citygeo.errors import CityGeoError

FORMATS = ("png", "pdf", "svg")
BUILDING_FACE = "0.8"  # building footprints on every map (sampling, distinctiveness): one light grey
BUILDING_EDGE = "0.3"


def add_format_argument(p: argparse.ArgumentParser, what: str = "the figure",
                        default: str = "the suffix of -o, else png") -> None:
    p.add_argument("--format", choices=FORMATS, default=None, help=f"file format of {what} (default: {default})")


def check_format(fmt: str | None) -> str:
    fmt = (fmt or "png").lower().lstrip(".")
    if fmt not in FORMATS:
        raise CityGeoError(f"unknown figure format {fmt!r}; use {', '.join(FORMATS)}")
    return fmt


def figure_path(out: str | Path, fmt: str | None = None) -> Path:
    """The path to write (see the module doc)."""
    out = Path(out)
    if not out.name or out.is_dir():  # -o /, -o a folder: the figure needs a file name
        raise CityGeoError(f"{out}: is a folder; give the name of the figure file to write (e.g. {out / 'figure.png'})")
    suffix = out.suffix.lower().lstrip(".")
    if fmt is None:
        if not suffix:
            return out.with_name(out.name + ".png")
        if suffix not in FORMATS:
            raise CityGeoError(f"{out}: cannot draw a .{suffix} file; use .png, .pdf or .svg (or --format)")
        return out
    fmt = check_format(fmt)
    if not suffix:
        return out.with_name(f"{out.name}.{fmt}")
    if suffix != fmt:
        raise CityGeoError(f"-o {out} and --format {fmt} disagree; give -o {out.with_suffix('.' + fmt)}")
    return out


def save_figure(fig: Any, out: str | Path, **savefig: Any) -> Path:
    """Save ``fig`` atomically as ``out`` (png, pdf or svg by its suffix; :func:`citygeo.io.write_figure`) and
    close it; an unwritable place is one :class:`CityGeoError`."""
    import matplotlib.pyplot as plt

    out = figure_path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        io.write_figure(fig, out, **savefig)
    except OSError as exc:
        raise CityGeoError(f"{out}: cannot write ({exc.strerror or exc})") from exc
    finally:
        plt.close(fig)
    return out


def _plain(v: float) -> str:
    return f"{v:.10g}" if v >= 1e-4 else f"{v:.1e}"


def plain_log_ticks(axis: Any) -> None:
    """Plain-number labels on a log-scaled axis (``ax.yaxis``): decades always, 2 and 5 between them when the
    axis spans less than two decades (so a short loss curve still has labelled ticks)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    lo, hi = sorted(axis.get_view_interval())
    axis.set_major_locator(LogLocator(base=10))
    axis.set_major_formatter(FuncFormatter(lambda v, _: _plain(v)))
    if lo > 0 and hi / lo < 100:
        axis.set_minor_locator(LogLocator(base=10, subs=(2.0, 5.0)))
        axis.set_minor_formatter(FuncFormatter(lambda v, _: _plain(v)))
    else:
        axis.set_minor_locator(LogLocator(base=10, subs=tuple(range(2, 10))))
        axis.set_minor_formatter(NullFormatter())
