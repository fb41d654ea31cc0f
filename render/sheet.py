"""``citygeo sheet``: a contact sheet of rendered views, like the paper's first figure.

Each view is shown as its three lean images side by side - edges (black on white), faces (building
surfaces dark) and depth (near dark, far and sky white; shown as the square root of the stored value so
that street-scale ranges are not all black at a 500 m far range) - under a caption with its pose (pose id, local
x, y in metres, yaw, pitch) and its validity figures (edge count, share of sky in the top row, and the
reason when it is invalid).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from citygeo.errors import CityGeoError
from citygeo.io import save_figure
from render.store import open_dataset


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
    """Write the contact sheet PNG and return its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ds = open_dataset(dataset_dir)
    sel = pick_views(ds.poses, n, invalid, seed)
    views = sel["view"].to_numpy()
    edges, faces, depth = (ds.read(c, views) for c in ("edges", "faces", "depth"))
    h, w = edges.shape[1:]
    k = len(views)
    cols = per_row or (1 if k == 1 else 2 if k <= 4 else 3 if k <= 9 else 4)
    rows = -(-k // cols)
    aoi = ds.meta.get("aoi", {})
    origin = aoi.get("origin", [0.0, 0.0])
    panel_w = 1.9
    fig, axes = plt.subplots(rows, 3 * cols, figsize=(3 * cols * panel_w, rows * (panel_w * h / w + 0.45) + 0.4),
                             squeeze=False, layout="constrained")
    fig.get_layout_engine().set(h_pad=0.04, w_pad=0.02, hspace=0.02, wspace=0.03)
    dmax = float(np.iinfo(depth.dtype).max)
    for ax in axes.ravel():
        ax.axis("off")
    for i, (_, row) in enumerate(sel.iterrows()):
        r, c = divmod(i, cols)
        a = axes[r, 3 * c:3 * c + 3]
        a[0].imshow(edges[i], cmap="gray_r", vmin=0, vmax=1, interpolation="nearest")
        a[1].imshow(faces[i], cmap="Greys", vmin=0, vmax=1.6, interpolation="nearest")
        a[2].imshow(np.sqrt(depth[i] / dmax), cmap="gray", vmin=0, vmax=1, interpolation="nearest")
        ok = bool(row["valid"])
        status = "valid" if ok else f"INVALID: {row['reason']}"
        title = (f"pose {int(row['pose'])}  x {row['x'] - origin[0]:.0f} y {row['y'] - origin[1]:.0f} m  "
                 f"yaw {row['yaw_deg']:.1f}\N{DEGREE SIGN} pitch {row['pitch_deg']:.1f}\N{DEGREE SIGN}\n"
                 f"{status}  edges {int(row['edge_count'])}  sky top {row['sky_top_fraction']:.2f}")
        a[1].set_title(title, fontsize=7, color="black" if ok else "firebrick")
        for j, label in enumerate(("edges", "faces", "depth (sqrt)")):
            a[j].text(2, h - 3, label, fontsize=5, color="tab:blue", va="bottom",
                      bbox={"facecolor": "white", "edgecolor": "none", "pad": 0.6, "alpha": 0.8})
    far = ds.meta.get("depth_far")
    fig.suptitle(f"{Path(ds.root).name}: {k} {'invalid' if invalid else 'valid'} views of {len(ds.poses)} "
                 f"poses ({w}x{h}, fov {ds.meta.get('fov_deg')}\N{DEGREE SIGN}, depth far {far} m)",
                 fontsize=9)
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        save_figure(fig, out, dpi=110)
    except OSError as exc:
        raise CityGeoError(f"{out}: cannot write ({exc.strerror or exc})") from exc
    finally:
        plt.close(fig)
    return out
