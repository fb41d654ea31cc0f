"""``citygeo sheet``: a contact sheet of rendered views, like the paper's first figure.

Each view is shown as its three lean images side by side - edges (black on white), faces (building
surfaces dark) and depth (near dark, far and sky white; shown as the square root of the stored value so
that street-scale ranges are not all black at a 500 m far range) - under a caption with its pose (pose id, x, y in
the model CRS in metres, the frame of the sampling and distinctiveness maps, so a view can be found on them;
yaw, pitch) and its validity figures (edge count, share of sky in the top row, and the
reason when it is invalid).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from citygeo.errors import CityGeoError
from citygeo.io import FileKind
from render.store import open_dataset
from render.verify import verify_chunks

SHEET_FILE = FileKind("sheet", "a contact sheet")
"""The output rule's kind of ``citygeo sheet`` figures (:mod:`citygeo.io`: signed in their metadata)."""
PANEL_IN = 1.6  # width of one image, inches
CAPTION_IN = 0.5  # two caption lines
GAP_IN = 0.25  # between views
FOOTER_IN = 1.25  # the depth colour bar and the legend line
CAPTION_PT, LABEL_PT, TITLE_PT = 10, 9, 13
DPI = 130


def pick_views(poses: object, n: int, invalid: bool, seed: int) -> object:
    """Up to ``n`` rendered views, valid ones (or invalid ones), drawn with ``seed``, in view order."""
    p = poses
    rendered = p[p["view"] >= 0]  # type: ignore[index]
    pool = rendered[~rendered["valid"].astype(bool)] if invalid else rendered[rendered["valid"].astype(bool)]
    if len(pool) == 0:
        what = "invalid" if invalid else "valid"
        raise CityGeoError(f"the dataset has no {what} rendered views to show")
    rng = np.random.default_rng(seed)
    take = np.sort(rng.choice(len(pool), size=min(n, len(pool)), replace=False))
    return pool.iloc[take].sort_values("view")


def contact_sheet(dataset_dir: str | Path, out: str | Path, n: int = 16, invalid: bool = False,
                  seed: int = 0, per_row: int | None = None) -> Path:
    """Draw a contact sheet of a dataset's views: each view's edges, faces and depth under its caption.

    Parameters
    ----------
    dataset_dir : str or Path
        The dataset folder (``citygeo render``).
    out : str or Path
        The image file (png, pdf or svg by its suffix; written atomically).
    n : int
        How many views.
    invalid : bool
        Show invalid views (with their reasons) instead of valid ones.
    seed : int
        Which views are drawn (the same seed, the same views).
    per_row : int, optional
        Views per row (default: 1, 2, 3 or 4 as the views fill 1, 4, 9 or more cells).

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    CityGeoError
        Not a finished dataset, no such views to show, or a file format other than png, pdf, svg.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import FuncNorm

    from citygeo.figures import figure_path, save_figure

    out = figure_path(out)
    ds = open_dataset(dataset_dir)
    sel = pick_views(ds.poses, n, invalid, seed)
    views = sel["view"].to_numpy()
    verify_chunks(ds, ("edges", "faces", "depth"), views)
    edges, faces, depth = (ds.read(c, views) for c in ("edges", "faces", "depth"))
    h, w = edges.shape[1:]
    k = len(views)
    cols = per_row or (1 if k == 1 else 2 if k <= 4 else 3 if k <= 9 else 4)
    rows = -(-k // cols)
    aoi = ds.meta.get("aoi", {})
    crs = aoi.get("crs") or "model CRS"
    far = float(ds.meta.get("depth_far") or 1.0)
    dmax = float(np.iinfo(depth.dtype).max)
    norm = FuncNorm((np.sqrt, np.square), vmin=0.0, vmax=far)  # sqrt shading: street-scale ranges visible
    view_h = PANEL_IN * h / w + CAPTION_IN
    fig = plt.figure(figsize=(cols * (3 * PANEL_IN + GAP_IN), rows * (view_h + GAP_IN) + FOOTER_IN + 0.5),
                     layout="constrained")
    top, bottom = fig.subfigures(2, 1, height_ratios=[rows * (view_h + GAP_IN), FOOTER_IN])
    # the gap between views is GAP_IN of the figure (wspace and hspace are shares of a view's width and height),
    # well wider than constrained layout's padding between the three images of one view
    cells = top.subfigures(rows, cols, wspace=GAP_IN / (3 * PANEL_IN), hspace=GAP_IN / view_h, squeeze=False)
    for i, (_, row) in enumerate(sel.iterrows()):
        cell = cells[divmod(i, cols)]
        cell.set_facecolor("0.93")
        a = cell.subplots(1, 3)
        a[0].imshow(edges[i], cmap="gray_r", vmin=0, vmax=1, interpolation="nearest")
        a[1].imshow(faces[i], cmap="Greys", vmin=0, vmax=1.6, interpolation="nearest")
        a[2].imshow(depth[i] / dmax * far, cmap="gray", norm=norm, interpolation="nearest")
        for ax, label in zip(a, ("edges", "faces", "depth"), strict=True):
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_xlabel(label, fontsize=LABEL_PT, labelpad=1)
        ok = bool(row["valid"])
        status = "valid" if ok else f"INVALID: {row['reason']}"
        camera = "".join(f"  {name} {float(row[col]):.0f}\N{DEGREE SIGN}" for name, col in
                         (("roll", "roll_deg"), ("fov", "fov_deg")) if col in row.index and np.isfinite(row[col]))
        cell.suptitle(f"pose {int(row['pose'])}   x {row['x']:.0f}  y {row['y']:.0f}   "
                      f"yaw {row['yaw_deg']:.0f}\N{DEGREE SIGN}  pitch {row['pitch_deg']:.0f}\N{DEGREE SIGN}"
                      f"{camera}\n"
                      f"{status}   edges {int(row['edge_count'])}   sky top {row['sky_top_fraction']:.2f}",
                      fontsize=CAPTION_PT, color="black" if ok else "firebrick")
    for j in range(k, rows * cols):
        cells[divmod(j, cols)].set_facecolor("none")
    cax = bottom.add_axes((0.30, 0.70, 0.40, 0.12))
    cb = bottom.colorbar(ScalarMappable(norm=norm, cmap="gray"), cax=cax, orientation="horizontal")
    ticks = [t for t in (0, 5, 10, 20, 50, 100, 200, 500, 1000, 2000) if t < far] + [far]
    cb.set_ticks(ticks, labels=[f"{t:g}" for t in ticks[:-1]] + [f"{far:g} / sky"], fontsize=LABEL_PT)
    cb.set_label("depth: range along the ray [m] (square-root shading)", fontsize=LABEL_PT)
    legend = ("edges: black = an edge pixel;  faces: dark = a building surface;", f"x, y: metres in {crs}, as on "
              "the sampling and distinctiveness maps;", "yaw counter-clockwise from east")
    per_line = max(1, int(cols * (3 * PANEL_IN + GAP_IN) * 72 / (LABEL_PT * 0.55)))  # characters that fit a line
    lines = [""]
    for part in legend:  # wrapped to the figure's width, never cut off at its edges
        lines[-1:] = [lines[-1], part] if lines[-1] and len(lines[-1]) + len(part) + 2 > per_line else \
            [f"{lines[-1]}  {part}".strip()]
    bottom.text(0.5, 0.02, "\n".join(lines), ha="center", va="bottom", fontsize=LABEL_PT)
    fig.suptitle(f"{Path(ds.root).name}: {k} {'invalid' if invalid else 'valid'} views of {len(ds.poses)} "
                 f"poses ({w}x{h}, fov {ds.meta.get('fov_deg')}\N{DEGREE SIGN}, depth far {far:g} m)",
                 fontsize=TITLE_PT)
    return save_figure(fig, out, kind=SHEET_FILE.name, dpi=DPI)
