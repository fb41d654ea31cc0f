"""Maps of an AOI: the sampling map of the paper's figure of sampling positions."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from citygeo.figures import BUILDING_EDGE, BUILDING_FACE, save_figure


def _axes(meta: dict[str, Any], title: str):  # -> (Figure, Axes)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w, h = meta["size"]
    aspect = h / w if w else 1.0
    fig, ax = plt.subplots(figsize=(8, max(3.0, min(12.0, 8 * aspect)) + 0.6), dpi=120)
    ax.set_title(title, fontsize=10)
    ax.set_aspect("equal")
    ax.set_xlabel(f"x [m, {meta.get('crs')}]")
    ax.set_ylabel("y [m]")
    ax.ticklabel_format(useOffset=False, style="plain")
    return fig, ax


def draw_footprints(ax: Any, buildings: Any, meta: dict[str, Any], facecolor: str = BUILDING_FACE) -> None:
    """Footprints (in the model CRS), zoomed to the AOI plus a little context."""
    if buildings is not None and len(buildings):
        buildings.plot(ax=ax, facecolor=facecolor, edgecolor=BUILDING_EDGE, linewidth=0.5, zorder=1)
    (x0, y0), (w, h) = meta["origin"], meta["size"]
    pad = 0.08 * max(w, h) + 5
    ax.plot([x0, x0 + w, x0 + w, x0, x0], [y0, y0, y0 + h, y0 + h, y0], color="k", lw=0.8, ls="--", zorder=2)
    ax.set_xlim(x0 - pad, x0 + w + pad)
    ax.set_ylim(y0 - pad, y0 + h + pad)


def sampling_map(buildings: Any, poses: pd.DataFrame, meta: dict[str, Any], out: Path,
                 title: str | None = None) -> Path:
    """Footprints with training (green valid / red invalid) and test (blue / orange) positions.

    A position counts as valid when any of its poses is valid; with render validity, the marker size
    grows with the share of valid views at the position.
    """
    fig, ax = _axes(meta, title or _title(meta, poses))
    draw_footprints(ax, buildings, meta)
    g = poses.groupby(["split", "ix", "iy"], observed=True).agg(x=("x", "first"), y=("y", "first"),
                                                                share=("valid", "mean")).reset_index()
    step = meta["grid"]["step"]
    base = max(4.0, min(40.0, 900.0 * step / max(meta["size"])))
    for split, ok_c, bad_c, marker in (("train", "tab:green", "tab:red", "o"), ("test", "tab:blue", "orange", "s")):
        s = g[g["split"] == split]
        ok = s["share"] > 0
        ax.scatter(s.loc[ok, "x"], s.loc[ok, "y"], s=base * np.sqrt(s.loc[ok, "share"]).clip(0.3), c=ok_c,
                   marker=marker, lw=0, zorder=3, label=f"{split} valid ({int(ok.sum())})")
        ax.scatter(s.loc[~ok, "x"], s.loc[~ok, "y"], s=base * 0.6, c=bad_c, marker="x" if split == "train" else "+",
                   lw=1, zorder=3, label=f"{split} invalid ({int((~ok).sum())})")
    # below the axes, so it never hides positions
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=4, fontsize=7, frameon=False)
    fig.tight_layout()
    return save_figure(fig, out, bbox_inches="tight")  # closes the figure


def _title(meta: dict[str, Any], poses: pd.DataFrame) -> str:
    g = meta["grid"]
    w, h = meta["size"]
    return (f"Sampling positions: {w:g}x{h:g} m AOI, step {g['step']:g} m, yaw step {g['yaw_step']:g}°, "
            f"{len(g['pitch'])} pitches\n{int(poses['valid'].sum())} of {len(poses)} poses valid")
