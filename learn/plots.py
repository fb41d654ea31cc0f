"""Pictures of a run: learning curves and the distinctiveness map (the paper's first figure).

Distinctiveness map: for each grid position, the share of its evaluated views localized correctly (1nn
for the training views, 2D ``D<1`` for the mid-point views by default), drawn as a cell of the grid's
step around the position, on a sequential colour map (``SHARE_CMAP``, dark = 0 to light = 1), with the
building footprints on top in the light grey of every map (:data:`citygeo.figures.BUILDING_FACE`); the
cell labels (share, number of views) sit above the buildings on opaque boxes, so a building never hides
one. Positions of the grid with no valid view are mid grey and hatched; outside the sampled grid the map
is left blank (a pale background), and a legend names the three. Axes: the model CRS in metres.
Footprints come from the AOI bundle's ``buildings.parquet`` (``aoi_dir`` in render.json, or given);
without them the map says so.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from citygeo.errors import CityGeoError
from citygeo.figures import BUILDING_EDGE, BUILDING_FACE, save_figure
from citygeo.io import FileKind

MAP_FILE = FileKind("map", "a distinctiveness map")
"""The output rule's kind of ``citygeo map`` figures (:mod:`citygeo.io`: signed in their metadata)."""
SHARE_CMAP = "viridis"  # sequential, perceptually uniform, readable in grey and by colour-blind readers
NO_VIEW = "0.55"  # grid positions without a valid view (hatched)
OUTSIDE = "0.96"  # beyond the sampled grid
MEASURES = {"1nn": ("nn1", None), "3nn": ("nn3", None), "D<1_2d": ("d2", 1), "D<3_2d": ("d2", 3),
            "D<1_4d": ("d4", 1), "D<3_4d": ("d4", 3)}


def _save(fig: Any, out: Path, kind: str = "figure") -> Path:
    """Save ``fig`` atomically as ``out`` (png, pdf or svg from its suffix; signed as ``kind``) and close it."""
    try:
        return save_figure(fig, out, kind=kind)
    finally:
        _plt().close(fig)


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def learning_curves(history: list[dict[str, Any]], out: Path, title: str = "") -> Path:
    """Train / validation loss (log scale) and the tasks' metrics per epoch."""
    plt = _plt()
    from matplotlib.ticker import MaxNLocator

    from citygeo.figures import plain_log_ticks

    h = pd.DataFrame(history)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    ep = h["epoch"]
    a1.plot(ep, h["train_loss"], "o-", ms=3, label="train")
    if "val_loss" in h:
        a1.plot(ep, h["val_loss"], "o-", ms=3, label="validation")
    if "best_epoch" in h and h["best_epoch"].notna().any():
        a1.axvline(float(h["best_epoch"].dropna().iloc[-1]), color="0.6", ls=":", lw=1, label="best (validation)")
    a1.set_yscale("log")
    a1.set_xlabel("epoch")
    a1.set_ylabel("loss, no unit (log scale):\nposition error in AOI sides + w × orientation error")
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3, which="both")
    labels = {"fit_1nn": "1nn, training views (A/B)", "fit_3nn": "3nn, training views",
              "val_1nn": "1nn, validation views", "test_D<1_2d": "D<1 2D, mid-points (C)",
              "test_D<3_2d": "D<3 2D, mid-points", "test_D<1_4d": "D<1 4D, mid-points",
              "test_D<3_4d": "D<3 4D, mid-points"}
    for key, lab in labels.items():
        if key in h and h[key].notna().any():
            a2.plot(ep, h[key], "o-" if "fit" in key or "val" in key else "s--", ms=3, label=lab)
    a2.set_ylim(-0.02, 1.02)
    a2.set_xlabel("epoch")
    for ax in (a1, a2):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    a2.set_ylabel("share of views")
    if a2.get_legend_handles_labels()[0]:  # no monitored shares (monitor_views 0): no empty legend
        a2.legend(fontsize=7, loc="best", framealpha=0.8)
    a2.grid(alpha=0.3)
    plain_log_ticks(a1.yaxis)  # 0.2, 0.5, 1 rather than 2x10^-1 ...
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, out)


def correct(pred: pd.DataFrame, measure: str) -> np.ndarray:
    """Per-view hit of ``measure`` from the outcome columns of predictions.parquet."""
    if measure not in MEASURES:
        raise CityGeoError(f"unknown measure {measure!r}; use one of {', '.join(MEASURES)}")
    col, below = MEASURES[measure]
    if col not in pred or pred[col].isna().all():
        raise CityGeoError(f"measure {measure} is not defined for these views (1nn/3nn need training views)")
    v = pred[col].to_numpy()
    return v.astype(bool) if below is None else v < below


def position_shares(pred: pd.DataFrame, measure: str) -> pd.DataFrame:
    """ix, iy, n, share of views correct, per position."""
    df = pred.assign(hit=correct(pred, measure))
    return df.groupby(["ix", "iy"]).agg(n=("hit", "size"), share=("hit", "mean")).reset_index()


def load_footprints(aoi_dir: str | Path | None) -> tuple[Any, str | None]:
    """(GeoDataFrame or None, a note when they cannot be had)."""
    if not aoi_dir:
        return None, "no footprints: the dataset's render.json names no aoi_dir (pass --aoi)"
    path = Path(aoi_dir) / "buildings.parquet"
    if not path.is_file():
        return None, f"no footprints: {path} not found"
    try:
        import geopandas as gpd

        return gpd.read_parquet(path), None
    except Exception as exc:  # noqa: BLE001 - a missing map layer must not stop the map
        return None, f"no footprints: {path} unreadable ({exc})"


def distinctiveness_map(pred: pd.DataFrame, aoi: dict[str, Any], out: Path, measure: str,
                        split: str, footprints: Any = None, note: str | None = None, title: str = "") -> Path:
    """Draw the map (see module doc) and save it as ``out``."""
    from matplotlib.colors import Normalize

    plt = _plt()
    shares = position_shares(pred, measure)
    (x0, y0), (w, h) = aoi["origin"], aoi["size"]
    step = float(aoi["grid"]["step"])
    off = 0.5 * step if split == "test" else 0.0
    nx, ny = int(shares["ix"].max()) + 1, int(shares["iy"].max()) + 1
    img = np.full((ny, nx), np.nan)
    img[shares["iy"].to_numpy(), shares["ix"].to_numpy()] = shares["share"].to_numpy()
    from matplotlib import patheffects as pe
    from matplotlib.patches import Patch, Rectangle

    fig, ax = plt.subplots(figsize=(8, 7.2 * max(0.4, min(2.0, h / w if w else 1.0))), dpi=120)
    ax.set_facecolor(OUTSIDE)
    extent = (x0 + off - step / 2, x0 + off + (nx - 0.5) * step, y0 + off - step / 2, y0 + off + (ny - 0.5) * step)
    ax.add_patch(Rectangle((extent[0], extent[2]), extent[1] - extent[0], extent[3] - extent[2], facecolor=NO_VIEW,
                           hatch="///", edgecolor="0.75", lw=0, zorder=0.5))  # shows through the NaN cells
    im = ax.imshow(img, origin="lower", extent=extent, cmap=SHARE_CMAP, norm=Normalize(0, 1),
                   interpolation="nearest", zorder=1)
    if footprints is not None and len(footprints):
        footprints.plot(ax=ax, facecolor=BUILDING_FACE, edgecolor=BUILDING_EDGE, linewidth=0.5, zorder=2)
    if nx * ny <= 400:  # small grids: each position's share and view count written in its cell
        for r in shares.itertuples():
            cx, cy = x0 + off + r.ix * step, y0 + off + r.iy * step
            ax.text(cx, cy, f"{r.share:.2f}\n{r.n}", ha="center", va="center", zorder=5,
                    fontsize=max(5.0, min(9.0, 90.0 / max(nx, ny))), color="k",
                    bbox={"boxstyle": "round,pad=0.15", "facecolor": "w", "alpha": 0.9, "edgecolor": "0.4",
                          "lw": 0.4})  # above the buildings and the AOI line
    aoi_line = {"color": "w", "lw": 1.0, "ls": "--",
                "path_effects": [pe.Stroke(linewidth=2.4, foreground="k"), pe.Normal()]}  # seen on dark and light
    ax.plot([x0, x0 + w, x0 + w, x0, x0], [y0, y0, y0 + h, y0 + h, y0], zorder=3, **aoi_line)
    pad = 0.6 * step
    ax.set_xlim(min(extent[0], x0) - pad, max(extent[1], x0 + w) + pad)
    ax.set_ylim(min(extent[2], y0) - pad, max(extent[3], y0 + h) + pad)
    ax.set_aspect("equal")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.set_xlabel(f"x [m, {aoi.get('crs', '')}]")
    ax.set_ylabel("y [m]")
    cb = fig.colorbar(im, ax=ax, shrink=0.8)
    cb.set_label(f"share of a position's views localized correctly ({measure})")
    overall = float(np.mean(correct(pred, measure)))
    ax.set_title((title + "\n" if title else "") + f"{measure} over {len(pred)} {split} views: {overall:.3f}"
                 + ("; cells: share, number of views" if nx * ny <= 400 else ""), fontsize=10)
    n_buildings = len(footprints) if footprints is not None else 0
    n_empty = int(np.isnan(img).sum())
    handles = [Patch(facecolor=BUILDING_FACE, edgecolor=BUILDING_EDGE, label=f"building ({n_buildings})"),
               Patch(facecolor=NO_VIEW, hatch="///", edgecolor="0.75",
                     label=f"no valid view ({n_empty} of {nx * ny} positions)"),
               Patch(facecolor=OUTSIDE, edgecolor="0.6", label="outside the sampled grid"),
               plt.Line2D([], [], label=f"AOI ({len(shares)} positions with views on and in it)", **aoi_line)]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=2, fontsize=9, frameon=False)
    if note:
        ax.text(0.01, 0.01, note, transform=ax.transAxes, fontsize=7, color="w", va="bottom",
                bbox={"facecolor": "0.1", "alpha": 0.7, "lw": 0})
    fig.tight_layout()
    return _save(fig, out, MAP_FILE.name)
