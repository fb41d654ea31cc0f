"""``citygeo corrupt`` and the training augmentation built on it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers.datasets import make_dataset

from citygeo.errors import CityGeoError
from pipeline.cli import main as cli
from render.corrupt import Corruption, corrupt_batch, view_rngs


def _images(n: int = 6, h: int = 30, w: int = 40) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(5)
    faces = np.zeros((n, h, w), np.uint8)
    faces[:, 5:25, 8:30] = 1
    edges = (rng.random((n, h, w)) < 0.2).astype(np.uint8)
    depth = np.full((n, h, w), 1000, np.uint16)
    return edges, faces, depth


def test_deterministic_and_seed_dependent():
    e, f, d = _images()
    spec = Corruption(0.3, 0.02, 2)
    a = corrupt_batch(e, f, d, spec, view_rngs(1, np.arange(6)), depth_value=7)
    b = corrupt_batch(e, f, d, spec, view_rngs(1, np.arange(6)), depth_value=7)
    c = corrupt_batch(e, f, d, spec, view_rngs(2, np.arange(6)), depth_value=7)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], c[0])
    # per-view generators: a view's result does not depend on the batch it is in
    one = corrupt_batch(e[3:4], f[3:4], d[3:4], spec, view_rngs(1, [3]), depth_value=7)
    assert np.array_equal(one[0][0], a[0][3]) and np.array_equal(one[1][0], a[1][3])
    # the input is not modified; the identity changes nothing
    assert np.array_equal(e, _images()[0])
    same = corrupt_batch(e, f, d, Corruption(), view_rngs(1, np.arange(6)))
    assert np.array_equal(same[0], e) and np.array_equal(same[1], f)


def test_rates_and_occluders():
    e, f, d = _images(n=20)
    rng = np.random.default_rng(0)
    drop = corrupt_batch(e, f, None, Corruption(edge_drop=0.5), rng)[0]
    kept = drop[e > 0].mean()
    assert 0.45 < kept < 0.55 and not (drop[e == 0] > 0).any()
    add = corrupt_batch(e, f, None, Corruption(edge_add=0.1), rng)[0]
    assert 0.09 < add[e == 0].mean() < 0.11 and (add[e > 0] == 1).all()
    blank = np.zeros_like(e)
    e2, f2, d2 = corrupt_batch(blank, np.ones_like(f), d, Corruption(occluders=1), rng, depth_value=7)
    h = e.shape[1]
    for i in range(len(e2)):
        rows, cols = np.nonzero(d2[i] == 7)
        assert rows.min() >= h // 2  # in the lower half
        y0, y1, x0, x1 = rows.min(), rows.max(), cols.min(), cols.max()
        assert (f2[i][y0:y1 + 1, x0:x1 + 1] == 0).all() and f2[i].sum() == f2[i].size - len(rows)
        outline = e2[i][y0:y1 + 1, x0:x1 + 1].copy()
        assert outline[0].all() and outline[-1].all() and outline[:, 0].all() and outline[:, -1].all()
        assert not outline[1:-1, 1:-1].any() and e2[i].sum() == outline.sum()


def test_corruption_validates():
    for bad in ({"edge_drop": 1.5}, {"edge_add": -0.1}, {"occluders": -1}):
        with pytest.raises(CityGeoError):
            Corruption(**bad)


def test_corrupt_dataset_cli(tmp_path, capsys):
    from render.store import open_dataset

    src = make_dataset(tmp_path / "src", width=40, height=30)
    args = ["--edge-drop", "0.2", "--edge-add", "0.01", "--occluders", "1", "--seed", "3"]
    assert cli(["corrupt", str(src), "-o", str(tmp_path / "a"), *args]) == 0
    assert cli(["corrupt", str(src), "-o", str(tmp_path / "b"), *args]) == 0
    a, b, s = open_dataset(tmp_path / "a"), open_dataset(tmp_path / "b"), open_dataset(src)
    views = np.arange(int(s.meta["views"]))
    for ch in ("edges", "faces", "depth"):
        assert np.array_equal(a.read(ch, views), b.read(ch, views))
    assert not np.array_equal(a.read("edges", views), s.read("edges", views))
    assert a.poses.equals(s.poses)
    assert a.meta["corruption"]["edge_drop"] == 0.2 and a.meta["corruption"]["seed"] == 3
    capsys.readouterr()
    assert cli(["corrupt", str(src), "-o", str(tmp_path / "c"), "--edge-drop", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("citygeo: error:") and not (tmp_path / "c").exists()
    assert cli(["corrupt", str(src), "-o", str(src)]) == 2
    assert "input dataset" in capsys.readouterr().err


def test_augment_parse_and_views():
    import torch

    from learn.augment import AugmentedViews, parse_augment

    spec = parse_augment("edge-drop=0.2,edge-add=0.01,occluders=1")
    assert spec == Corruption(0.2, 0.01, 1)
    assert parse_augment(None) is None and parse_augment("edge-drop=0") is None
    for bad in ("foo=1", "edge-drop", "occluders=x", "edge-drop=3"):
        with pytest.raises(CityGeoError):
            parse_augment(bad)

    class Base:
        def __len__(self) -> int:
            return 8

        def __getitem__(self, idx):
            idx = np.atleast_1d(idx)
            e, f, _ = _images(len(idx))
            x = np.stack([e, f], 1).astype(np.float32)
            return torch.from_numpy(x), torch.zeros(len(idx), 6), torch.from_numpy(idx)

    aug = AugmentedViews(Base(), spec, ("edges", "faces"), seed=0)
    x1 = aug[np.arange(4)][0]
    x2 = aug[np.arange(4)][0]
    aug.epoch = 1
    x3 = aug[np.arange(4)][0]
    assert torch.equal(x1, x2) and not torch.equal(x1, x3)
    assert not torch.equal(x1, Base()[np.arange(4)][0])


def test_augment_photo_shows_views_as_label_maps():
    from learn.augment import PhotoAugment, augment_inputs, parse_augment
    from learn.descriptor import silhouette_edges

    spec = parse_augment("photo=1")
    assert spec == PhotoAugment(None, 1.0)
    assert parse_augment("edge-drop=0.2,photo=0.5") == PhotoAugment(Corruption(0.2), 0.5)
    with pytest.raises(CityGeoError):
        parse_augment("photo=2")
    e, f, _ = _images(6)
    x = np.stack([e, f], 1).astype(np.float32)
    out = augment_inputs(x.copy(), ("edges", "faces"), spec, np.random.default_rng(0))
    assert out.shape == x.shape and not np.array_equal(out, x)
    # edges are the building mask's own boundary: no edge inside a facade, none beside unknown pixels
    b = out[:, 1] > 0.5
    assert ((out[:, 0] > 0) <= silhouette_edges(b, None)).all()
    assert (out[:, 0] > 0).mean() < 0.5 * (x[:, 0] > 0).mean()  # the random edges inside are gone


def test_train_augment_is_wired(tmp_path, capsys):
    import torch

    from learn.train import train_run

    ds = make_dataset(tmp_path / "syn", width=32, height=24, yaw_step=60.0, pitch=(0.0,))
    fast = {"dataset": str(ds), "task": "A", "input": "edges+faces", "arch": "resnet18-w0.25", "epochs": 1,
            "batch_size": 16, "progress": False, "monitor_views": 0, "threads": 1}
    plain = train_run({**fast, "run_dir": str(tmp_path / "plain")})
    aug = train_run({**fast, "run_dir": str(tmp_path / "aug"), "augment": "edge-drop=0.3,occluders=1"})
    again = train_run({**fast, "run_dir": str(tmp_path / "again"), "augment": "edge-drop=0.3,occluders=1"})
    w = [torch.load(r.run_dir / "last.pt", weights_only=False)["model"] for r in (plain, aug, again)]
    assert not all(torch.equal(w[0][k], w[1][k]) for k in w[0])  # the corruption changed what was learned
    assert all(torch.equal(w[1][k], w[2][k]) for k in w[1])  # and is fixed by the seed
    assert json.loads((tmp_path / "aug" / "config.json").read_text())["augment"] == "edge-drop=0.3,occluders=1"
    assert cli(["train", str(ds), "-o", str(tmp_path / "bad"), "--augment", "edge-drop=7"]) == 2
    assert "edge-drop" in capsys.readouterr().err and not (tmp_path / "bad" / "config.json").exists()
