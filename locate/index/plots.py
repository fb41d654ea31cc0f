"""The figure of one query located over an index: the query, the answer on the area's map, the candidates.

:func:`citywide_figure` draws, left to right: the query's lean image (edges over faces); the lean image
rendered at the answer; and the map of the index's area (building footprints of its tiles) with the
retrieved candidate views (dots, darker = more similar), the places verified by render and compare
(rings), the prior's disc where there was one, the true pose (where known) and the answer, each with its
viewing direction; the title gives the error, the confidence and the verdict.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from citygeo.io import write_figure
from locate.index.citywide import CityAnswer, CityLocalizer
from render.compare import camera_inputs


def _overlay(edges: np.ndarray, faces: np.ndarray) -> np.ndarray:
    img = np.ones((*edges.shape, 3), np.float32)
    img[faces > 0] = (0.62, 0.74, 0.9)
    img[edges > 0] = (0.05, 0.05, 0.1)
    return img


def _arrow(ax: Any, x: float, y: float, yaw: float, color: str, length: float = 12.0) -> None:
    a = np.deg2rad(yaw)
    ax.annotate("", (x + length * np.cos(a), y + length * np.sin(a)), (x, y),
                arrowprops={"arrowstyle": "->", "color": color, "lw": 1.6})


def citywide_figure(loc: CityLocalizer, edges: np.ndarray, faces: np.ndarray, answer: CityAnswer, path: str | Path,
                    truth: np.ndarray | None = None, span_m: float | None = None) -> Path:
    """Write the figure of one located query (see the module doc); ``truth`` (x, y, yaw) where known; the map
    shows the whole area, or ``span_m`` around the answer."""
    import matplotlib

    matplotlib.use("Agg")
    import geopandas as gpd
    import matplotlib.pyplot as plt
    import pandas as pd

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8), gridspec_kw={"width_ratios": [1, 1, 1.6]})
    axes[0].imshow(_overlay(edges, faces))
    axes[0].set_title("query")
    p = answer.pose
    if np.isfinite(p[0]):
        t = int(loc.tiles.tile_of(p[:1], p[1:2])[0])
        ref = loc.refiner(max(t, 0))
        o, r = camera_inputs(p[None], ref.bundle.origin, 0.0)
        e, f = ref.scorer(1).render(o, r)
        axes[1].imshow(_overlay(e[0], f[0]))
    axes[1].set_title(f"rendered at the answer (score {answer.score:.3f})")
    for a in axes[:2]:
        a.set_xticks([])
        a.set_yticks([])
    ax = axes[2]
    frames = [loc.tiles.bundle(i).buildings() for i in range(len(loc.tiles.names))]
    b = gpd.GeoDataFrame(pd.concat(frames, ignore_index=True)).drop_duplicates("building_id")
    b.plot(ax=ax, color="0.82", edgecolor="0.55", linewidth=0.4)
    c = answer.candidates
    if len(c):
        ax.scatter(c[:, 0], c[:, 1], c=c[:, 4], cmap="Greens", s=10, vmin=float(c[:, 4].min()),
                   vmax=float(c[:, 4].max()), label=f"retrieved views ({len(c)})", zorder=3)
    if len(answer.places):
        ax.scatter(answer.places[:, 0], answer.places[:, 1], facecolors="none", edgecolors="tab:orange", s=60,
                   label="verified places", zorder=4)
    if answer.prior is not None:
        ax.add_patch(plt.Circle((answer.prior.x, answer.prior.y), answer.prior.radius_m, fill=False, ls="--",
                                color="tab:purple", label="prior disc"))
    title = f"confidence {answer.confidence:.2f} ({'localized' if answer.localized else 'not localized'})"
    if truth is not None:
        ax.plot(truth[0], truth[1], "*", color="tab:blue", ms=14, label="truth", zorder=5)
        _arrow(ax, truth[0], truth[1], truth[2], "tab:blue")
        title = f"error {np.hypot(p[0] - truth[0], p[1] - truth[1]):.2f} m, " + title
    if np.isfinite(p[0]):
        ax.plot(p[0], p[1], "o", color="tab:red", ms=7, label="answer", zorder=6)
        _arrow(ax, p[0], p[1], p[2], "tab:red")
    x0, y0, x1, y1 = loc.meta["extent"]["bbox"]
    if span_m is not None and np.isfinite(p[0]):
        x0, x1, y0, y1 = p[0] - span_m, p[0] + span_m, p[1] - span_m, p[1] + span_m
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_title(title)
    ax.set_xlabel(f"x ({loc.meta['crs']})")
    ax.legend(loc="upper left", fontsize=7, framealpha=0.8)
    fig.tight_layout()
    out = Path(path)
    write_figure(fig, out, dpi=110)
    plt.close(fig)
    return out
