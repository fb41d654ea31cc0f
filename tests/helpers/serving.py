"""The service's test map and queries: the session's tiny AOI run and label maps made from its query views."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np

from helpers.pipeline import tiny_pipeline

_CACHE: dict[str, SimpleNamespace] = {}
CITYSCAPES_BUILDING, CITYSCAPES_SKY, CITYSCAPES_ROAD, CITYSCAPES_CAR = 11, 23, 7, 26


def label_map(faces: np.ndarray, depth: np.ndarray, scale: int = 2) -> np.ndarray:
    """A Cityscapes label map of a rendered view (building, sky where the stored depth is the sky value 65535,
    road elsewhere, a parked car in the lower left corner), ``scale`` times the view's size: what a segmenter
    would give."""
    sky = depth >= 65535
    lab = np.full(faces.shape, CITYSCAPES_ROAD, np.uint8)
    lab[sky] = CITYSCAPES_SKY
    lab[faces > 0] = CITYSCAPES_BUILDING
    h, w = lab.shape
    lab[int(h * 0.8):, : max(1, w // 8)] = CITYSCAPES_CAR
    return np.kron(lab, np.ones((scale, scale), np.uint8))


def serving_files(tmp_path_factory: object) -> SimpleNamespace:
    """``run`` (the map), ``labels`` (three label-map PNGs of query views), ``edges`` / ``faces`` (masks of the
    first), ``views`` (their pose rows); built once per session."""
    if "s" not in _CACHE:
        from PIL import Image

        from render.store import open_dataset

        p = tiny_pipeline(tmp_path_factory)
        root = Path(tmp_path_factory.mktemp("serving"))  # type: ignore[attr-defined]
        ds = open_dataset(p.queries)
        rows = ds.poses[ds.poses["valid"].astype(bool) & (ds.poses["view"] >= 0)].head(3)
        labels, views = [], []
        for r in rows.itertuples():
            v = np.array([int(r.view)])
            lm = label_map(ds.read("faces", v)[0], ds.read("depth", v)[0])
            path = root / f"labels_{int(r.view)}.png"
            Image.fromarray(lm).save(path)
            labels.append(path)
            views.append(r)
        v = np.array([int(views[0].view)])
        edges, faces = root / "edges.png", root / "faces.png"
        Image.fromarray(ds.read("edges", v)[0] * 255).save(edges)
        Image.fromarray(ds.read("faces", v)[0] * 255).save(faces)
        _CACHE["s"] = SimpleNamespace(run=p.run, aoi=p.aoi, labels=labels, edges=edges, faces=faces, views=views,
                                      root=root)
    return _CACHE["s"]
