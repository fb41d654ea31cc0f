"""Figures of localization: a query, its best hypothesis and the score landscape around the truth.

:func:`locate_figure` draws one query (edges over faces), the rendered lean image of the answer, and the
render-and-compare score over a grid of positions around the true pose (the truth's yaw and pitch, or the
answer's when the truth is unknown), with the truth, the network's answer (prior) and the final answer
marked. The landscape grows to show every marker up to :data:`MAX_HALF_M` from its centre; a marker farther away
is drawn as an arrow at the panel's edge pointing at it, its distance in the legend (never a legend entry
without a mark). :func:`figure_from_outputs` does it for one view of a ``citygeo locate`` output folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from citygeo.bundle import read_bundle
from citygeo.errors import CityGeoError
from citygeo.figures import save_figure
from citygeo.io import FileKind
from locate.search import Refiner, full_poses
from render.camera import CameraPoses
from render.store import dataset_camera, open_dataset

LOCATE_FILE = FileKind("locate-figure", "a localization figure")
"""The output rule's kind of the figure (:mod:`citygeo.io`: a rerun replaces it, nothing else)."""
MAX_HALF_M = 20.0
"""The landscape's largest half-width (m): markers farther from its centre are arrows at the panel's edge."""
POINTS = 25
"""Scored positions per side of the landscape (its step is its width / (POINTS - 1))."""


def _overlay(edges: np.ndarray, faces: np.ndarray) -> np.ndarray:
    img = np.ones((*edges.shape, 3), np.float32)
    img[faces > 0] = (0.62, 0.74, 0.9)
    img[edges > 0] = (0.05, 0.05, 0.1)
    return img


def landscape(refiner: Refiner, edges: np.ndarray, faces: np.ndarray, centre: np.ndarray, half: float = 6.0,
              step: float = 0.5, unknown: np.ndarray | None = None,
              sky: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scores (ny, nx) over x, y within ``±half`` m of ``centre`` (a full pose: x, y, yaw, pitch, z, roll, fov)
    and the axes, scored as the search scores its answer (its mode, the query's unknown and sky masks)."""
    q = refiner.prepare(1, edges, faces, unknown, sky, refiner.score_mode(sky))
    xs = centre[0] + np.arange(-half, half + 1e-9, step)
    ys = centre[1] + np.arange(-half, half + 1e-9, step)
    gx, gy = np.meshgrid(xs, ys)
    hyp = np.tile(np.asarray(centre, float)[None], (gx.size, 1))
    hyp[:, 0], hyp[:, 1] = gx.ravel(), gy.ravel()
    return refiner.score(1, q, hyp).reshape(gx.shape), xs, ys


def locate_figure(refiner: Refiner, edges: np.ndarray, faces: np.ndarray, answer: np.ndarray, out: str | Path, *,
                  truth: np.ndarray | None = None, prior: np.ndarray | None = None, half: float = 6.0,
                  step: float = 0.5, title: str | None = None, area: Any = None, unknown: np.ndarray | None = None,
                  sky: np.ndarray | None = None) -> Path:
    """Draw one query's localization figure: the query, the best hypothesis and the score landscape.

    Parameters
    ----------
    refiner : Refiner
        The search (its scene and camera render the hypothesis and score the landscape).
    edges : numpy.ndarray
        The query's (h, w) edges image, 0/1.
    faces : numpy.ndarray
        The query's (h, w) faces image, 0/1.
    answer : numpy.ndarray
        The answer's pose (x, y, yaw, pitch[, z]); the landscape's centre when ``truth`` is None.
    out : str or Path
        The image file (png, pdf or svg by its suffix; written atomically).
    truth : numpy.ndarray, optional
        The true pose: the landscape is centred on it (at its yaw and pitch).
    prior : numpy.ndarray, optional
        The network's answer.
    half : float
        The landscape's smallest half-width in metres; it grows to show the markers up to :data:`MAX_HALF_M`,
        and a marker farther away is an arrow at the panel's edge (its distance in the legend).
    step : float
        The landscape's smallest grid step in metres (at most :data:`POINTS` positions a side).
    title : str, optional
        The figure's title.
    area : (locate.api.Map, locate.api.Located), optional
        A fourth panel: the map's area (footprints) with the candidates, the verified places, the prior's
        disc, the truth and the answer (:func:`located_figure`).

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    CityGeoError
        A file format other than png, pdf, svg, or a place that cannot be written.
    """
    import matplotlib  # loaded, and set to its file backend, only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def full(p: np.ndarray | None) -> np.ndarray | None:  # (x, y, yaw, pitch[, z, roll, fov]) -> POSE_COLUMNS
        if p is None:
            return None
        return full_poses(np.asarray(p, float), refiner.camera_height, refiner.camera.fov_deg)[0]

    answer, truth, prior = full(answer), full(truth), full(prior)
    found = bool(np.all(np.isfinite(answer[:4])))
    centre = truth if truth is not None else answer
    if not np.all(np.isfinite(centre[:4])):
        raise CityGeoError("no answer and no truth: nothing to centre the figure on")
    marks = [(p, m, c, label) for p, m, c, label in ((truth, "*", "w", "truth"), (prior, "o", "orange", "network"),
                                                    (answer, "X", "w", "answer")) if p is not None]
    dist = [float(np.hypot(*(p[:2] - centre[:2]))) for p, *_ in marks if np.all(np.isfinite(p[:2]))]
    near = max([d for d in dist if d + 1.0 <= MAX_HALF_M], default=0.0)
    half = float(max(half, np.ceil(near + 1.0)))  # grown to show the markers up to the cap; farther ones: arrows
    step = max(step, 2 * half / (POINTS - 1))
    s, xs, ys = landscape(refiner, edges, faces, centre, half, step, unknown, sky)
    n = 4 if area is not None else 3
    fig, ax = plt.subplots(1, n, figsize=(13 + 4.5 * (n - 3), 4.2),
                           gridspec_kw={"width_ratios": [1.3, 1.3, 1, 1.3][:n]})
    ax[0].imshow(_overlay(edges, faces), interpolation="nearest")
    ax[0].set_title("query (edges over faces)")
    if found:
        be, bf = refiner.scorer(1).render(CameraPoses.from_array(answer[None], refiner.bundle.origin,
                                                                 refiner.ground(answer[None, 0], answer[None, 1])))
        ax[1].imshow(_overlay(be[0], bf[0]), interpolation="nearest")
        ax[1].set_title("best hypothesis")
    else:
        ax[1].set_title("no answer")
    for a in ax[:2]:
        a.set_xticks([])
        a.set_yticks([])
    ox, oy = centre[0], centre[1]
    lim = half + step / 2
    im = ax[2].imshow(s, origin="lower", extent=(xs[0] - ox - step / 2, xs[-1] - ox + step / 2,
                                                  ys[0] - oy - step / 2, ys[-1] - oy + step / 2), cmap="viridis")
    fig.colorbar(im, ax=ax[2], fraction=0.046, label="score")
    for p, mark, colour, label in marks:
        dx, dy = float(p[0] - ox), float(p[1] - oy)
        if not np.isfinite(dx + dy):
            continue
        inside = max(abs(dx), abs(dy)) <= lim
        if inside:
            ax[2].plot(dx, dy, mark, color=colour, ms=11, mec="k", label=label, zorder=3)
            continue
        ex, ey = edge_point(dx, dy, lim * 0.93)  # on the panel, just inside its edge, towards the marker
        tail = 0.62 / 0.93
        ax[2].annotate("", xy=(ex, ey), xytext=(ex * tail, ey * tail), zorder=3,
                       arrowprops={"arrowstyle": "-|>", "color": colour, "lw": 2.2, "mutation_scale": 16})
        ax[2].plot(ex * tail, ey * tail, mark, color=colour, ms=9, mec="k", zorder=3,
                   label=f"{label}: {np.hypot(dx, dy):.1f} m away (arrow)")
    iy, ix = np.unravel_index(int(np.argmax(s)), s.shape)
    if np.hypot(xs[ix] - ox, ys[iy] - oy) > step / 2:  # the grid's best place is not the centre: say so
        ax[2].plot(xs[ix] - ox, ys[iy] - oy, "+", color="r", ms=12, mew=2, zorder=3,
                   label=f"grid maximum ({float(s.max()):.3f})")
    ax[2].set_xlim(-lim, lim)
    ax[2].set_ylim(-lim, lim)
    ax[2].set_xlabel("x − centre (m)")
    ax[2].set_ylabel("y − centre (m)")
    extra = "" if abs(centre[5]) < 1e-9 else f", roll {centre[5]:.1f}°"
    ax[2].set_title(f"score at yaw {centre[2]:.1f}°, pitch {centre[3]:.1f}°{extra}, fov {centre[6]:.0f}°",
                    fontsize=10)
    ax[2].legend(loc="best", fontsize=8, framealpha=0.7)
    if area is not None:
        _area_panel(ax[3], *area, truth)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, out, kind=LOCATE_FILE.name, dpi=110)


def edge_point(dx: float, dy: float, lim: float) -> tuple[float, float]:
    """Where the ray from the panel's centre towards (dx, dy) meets the square ``[-lim, lim]²``."""
    scale = lim / max(abs(dx), abs(dy), 1e-12)
    return dx * scale, dy * scale


def figure_from_outputs(aoi_dir: str | Path, queries_dir: str | Path, locate_dir: str | Path, out: str | Path,
                        view: int | None = None) -> Path:
    """The localization figure of one query of a ``citygeo locate`` output folder.

    Parameters
    ----------
    aoi_dir : str or Path
        The AOI bundle the queries were localized in.
    queries_dir : str or Path
        The query dataset.
    locate_dir : str or Path
        The locate output folder (``predictions.parquet``).
    out : str or Path
        The image file (png, pdf or svg by its suffix).
    view : int, optional
        The query's view (default: the query of median position error, or the first without truth).

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    CityGeoError
        No predictions, no prediction for ``view``, or a dataset or AOI that cannot be read.
    """
    pred = pd.read_parquet(Path(locate_dir) / "predictions.parquet")
    if len(pred) == 0:
        raise CityGeoError(f"{locate_dir}: no predictions")
    has_truth = "x" in pred.columns
    if view is None:
        if has_truth:
            err = np.hypot(pred.pred_x - pred.x, pred.pred_y - pred.y).to_numpy()
            row = pred.iloc[int(np.argsort(err)[len(err) // 2])]
        else:
            row = pred.iloc[0]
    else:
        sel = pred[pred.view == view]
        if len(sel) == 0:
            raise CityGeoError(f"{locate_dir}: no prediction for view {view}")
        row = sel.iloc[0]
    ds = open_dataset(queries_dir)
    refiner = Refiner(read_bundle(aoi_dir), dataset_camera(ds))
    v = int(row["view"])
    e, f = ds.read("edges", [v])[0], ds.read("faces", [v])[0]
    cols = ("x", "y", "yaw_deg", "pitch_deg")
    truth = row[list(cols)].to_numpy(float) if has_truth else None
    if truth is not None and "z" in ds.poses.columns:
        z = float(ds.poses.set_index("view").loc[v, "z"])
        truth = np.append(truth, z)
    answer = row[[f"pred_{c}" for c in cols]].to_numpy(float)
    prior = row[[f"network_{c}" for c in cols]].to_numpy(float)
    err = f", error {np.hypot(*(answer[:2] - truth[:2])):.2f} m" if truth is not None else ""
    return locate_figure(refiner, e, f, answer, out, truth=truth, prior=prior,
                         title=f"view {v}: score {row['score']:.3f}{err}")


def _arrow(ax: Any, x: float, y: float, yaw: float, color: str, length: float = 12.0) -> None:
    a = np.deg2rad(yaw)
    ax.annotate("", (x + length * np.cos(a), y + length * np.sin(a)), (x, y),
                arrowprops={"arrowstyle": "->", "color": color, "lw": 1.6})


def _area_panel(ax: Any, m: Any, located: Any, truth: np.ndarray | None) -> None:
    """The map's area: footprints, candidates (darker = better ranked), verified places (rings), the prior's
    disc, the truth and the answer with their viewing directions; the title the confidence and verdict."""
    import matplotlib.pyplot as plt

    b = m.footprints_wgs84()
    if m.crs is not None and len(b):
        b = b.to_crs(m.crs)
    if len(b):
        b.plot(ax=ax, color="0.82", edgecolor="0.55", linewidth=0.4)
        ax.fill([], [], color="0.82", ec="0.55", lw=0.4, label=f"buildings ({len(b)})")
    r = located.result
    c = r.candidates.poses
    if len(c):
        ax.scatter(c[:, 0], c[:, 1], c=-np.arange(len(c)), cmap="Greens", s=10, label=f"candidates ({len(c)})",
                   zorder=3)
    if len(r.places):
        ax.scatter(r.places[:, 0], r.places[:, 1], facecolors="none", edgecolors="tab:orange", s=60,
                   label=f"verified places ({len(r.places)})", zorder=4)
    if r.prior is not None:
        ax.add_patch(plt.Circle((r.prior.x, r.prior.y), r.prior.radius_m, fill=False, ls="--", color="tab:purple",
                                label="prior disc"))
    conf = "—" if located.confidence is None else f"{located.confidence:.2f}"
    title = f"confidence {conf} ({'localized' if located.localized else 'not localized'})"
    p = r.pose
    if truth is not None:
        ax.plot(truth[0], truth[1], "*", color="tab:blue", ms=14, label="truth", zorder=5)
        _arrow(ax, truth[0], truth[1], truth[2], "tab:blue")
        if r.found:
            title = f"error {np.hypot(p[0] - truth[0], p[1] - truth[1]):.2f} m, " + title
    if r.found:
        ax.plot(p[0], p[1], "o", color="tab:red", ms=7, label="answer", zorder=6)
        _arrow(ax, p[0], p[1], p[2], "tab:red")
    x0, y0, x1, y1 = m.extent_xy
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.ticklabel_format(useOffset=False, style="plain")  # 5817850, never "5.8179 1e6"
    ax.tick_params(labelsize=7)
    ax.set_xlabel(f"x ({m.crs_label}, m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper left", fontsize=7, framealpha=0.8)


def located_figure(m: Any, located: Any, out: str | Path, truth: np.ndarray | None = None,
                   title: str | None = None) -> Path:
    """The localization figure of one located query over any map (:class:`locate.api.Map`): the query, the
    best hypothesis, the score landscape and the map's area (:func:`locate_figure` with its ``area``)."""
    r, q = located.result, located.query
    ref = m.refiner_of(located) if r.found else m.backend.refiner(0 if m.kind == "aoi" else max(
        int(m.backend.tile_of(np.array([truth[0]]), np.array([truth[1]]))[0]), 0) if truth is not None else 0, q)
    if title is None:
        title = "query: " + (f"score {r.score:.3f}" if np.isfinite(r.score) else (located.reason or "no answer"))
    return locate_figure(ref, q.edges, q.faces, np.asarray(r.pose, float), out, unknown=q.unknown, sky=q.sky,
                         truth=None if truth is None else np.asarray(truth, float),
                         prior=None if r.network is None else np.asarray(r.network[:4], float), title=title,
                         area=(m, located))


def citywide_figure(loc: Any, edges: np.ndarray, faces: np.ndarray, answer: Any, path: str | Path,
                    truth: np.ndarray | None = None, span_m: float | None = None) -> Path:
    """:func:`located_figure` of one query located by an index's ``CityLocalizer`` (``answer``: its
    ``CityAnswer``); ``truth`` (x, y, yaw[, pitch]) where known (``span_m``: kept for
    callers; the area panel shows the index's whole area)."""
    from locate.api import Located, Map
    from locate.plots import located_figure

    m = Map(loc.root, "index", loc)
    q = loc.lean_query(edges, faces)
    located: Located = m.located(answer.result, q)
    t = None
    if truth is not None:
        t = np.asarray(truth, float)
        if len(t) < 4:
            t = np.append(t, answer.pose[3] if np.isfinite(answer.pose[3]) else 0.0)
    return located_figure(m, located, path, truth=t)
