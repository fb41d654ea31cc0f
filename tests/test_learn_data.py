"""Views, splits, shuffles and the batch-indexed torch Dataset over the store."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers.datasets import make_dataset

from citygeo.errors import CityGeoError
from learn import data
from render.store import open_dataset


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return open_dataset(make_dataset(tmp_path_factory.mktemp("syn") / "ds", chunk_views=64))


def test_parse_input():
    assert data.parse_input("edges+faces+depth") == ("edges", "faces", "depth")
    assert data.parse_input("depth") == ("depth",)
    for bad in ("edge", "edges+edges", "rgb", ""):
        with pytest.raises(CityGeoError, match="input type"):
            data.parse_input(bad)


def test_missing_channel_is_a_clear_error(tmp_path):
    ds = open_dataset(make_dataset(tmp_path / "nodepth", drop_channels=("depth",), invalid_every=0))
    assert data.check_channels(ds, "edges+faces") == ("edges", "faces")
    with pytest.raises(CityGeoError, match="needs 'depth' images.*has edges, faces"):
        data.check_channels(ds, "edges+faces+depth")


def test_only_valid_rendered_views(ds):
    v = data.select_views(ds, "train")
    assert len(v) > 0
    assert v["valid"].all() and (v["view"] >= 0).all() and (v["split"] == "train").all()
    p = ds.poses
    assert len(v) == int(((p["split"] == "train") & p["valid"] & (p["view"] >= 0)).sum())
    assert v["view"].is_monotonic_increasing
    assert (data.select_views(ds, "test")["split"] == "test").all()


def test_validation_split_and_shuffle_are_seeded():
    a, b, c = data.validation_mask(1000, 0.1, 3), data.validation_mask(1000, 0.1, 3), data.validation_mask(1000, 0.1, 4)
    assert a.sum() == 100 and np.array_equal(a, b) and not np.array_equal(a, c)
    assert data.validation_mask(5, 0.0, 0).sum() == 0 and data.validation_mask(5, 0.1, 0).sum() == 1
    p = data.shuffled_labels(500, 1)
    assert np.array_equal(np.sort(p), np.arange(500)) and np.array_equal(p, data.shuffled_labels(500, 1))
    assert (p == np.arange(500)).mean() < 0.05


def test_batch_plan():
    plan = data.batch_plan(103, 10, seed=1, epoch=0)
    assert len(plan) == 10 and all(len(b) == 10 for b in plan)  # the short tail is dropped
    assert len(np.unique(np.concatenate(plan))) == 100
    assert all(np.array_equal(x, y) for x, y in zip(plan, data.batch_plan(103, 10, 1, 0), strict=True))
    assert not np.array_equal(plan[0], data.batch_plan(103, 10, 1, 1)[0])
    assert sum(map(len, data.batch_plan(103, 10, 1, 0, shuffle=False, drop_last=False))) == 103
    chunk_of = np.arange(1000) // 100
    blocked = data.batch_plan(1000, 50, 0, 0, chunk_of=chunk_of, block_chunks=2)
    assert len(np.unique(np.concatenate(blocked))) == 1000
    assert max(len(np.unique(chunk_of[b])) for b in blocked) <= 4  # a batch spans at most two blocks


def test_cached_and_streamed_reads_agree(ds):
    views = data.select_views(ds, "train")["view"].to_numpy()
    labels = np.random.default_rng(0).random((len(views), 6)).astype(np.float32)
    chans = ("edges", "faces", "depth")
    a = data.LeanViews(ds, views, labels, chans, cache=True)
    b = data.LeanViews(ds, views, labels, chans, cache=False, lru_chunks=2)
    idx = np.random.default_rng(1).permutation(len(views))[:100]
    xa, ya, ia = a[idx]
    xb, yb, ib = b[idx]
    assert xa.shape == (100, 3, 48, 64) and xa.dtype == torch.float32
    assert torch.equal(xa, xb) and torch.equal(ya, yb) and torch.equal(ia, torch.from_numpy(idx))
    raw = ds.read("depth", views[idx])
    assert np.allclose(xa[:, 2].numpy(), raw / 65535.0)
    assert torch.equal(xa[:, 0], torch.from_numpy(ds.read("edges", views[idx]).astype(np.float32)))
    x1, y1, i1 = a[int(idx[0])]
    assert x1.shape == (3, 48, 64) and int(i1) == idx[0]


def test_reduced_size(ds):
    views = data.select_views(ds, "train")["view"].to_numpy()[:40]
    f = data.reduction_factor(data.store_size(ds), data.parse_image_size("32x24"))
    assert f == 2
    x, _, _ = data.LeanViews(ds, views, None, ("edges", "faces"), factor=f)[np.arange(40)]
    assert x.shape == (40, 2, 24, 32)
    edges = ds.read("edges", views).reshape(40, 24, 2, 32, 2).max(axis=(2, 4))
    faces = ds.read("faces", views).reshape(40, 24, 2, 32, 2).mean(axis=(2, 4))
    assert np.array_equal(x[:, 0].numpy(), edges)
    assert np.allclose(x[:, 1].numpy(), faces, atol=1 / 255)
    with pytest.raises(CityGeoError, match="divided by one integer"):
        data.reduction_factor((64, 48), (50, 24))


def test_worker_safe_loader(ds):
    """Loader workers open the store themselves and give the same batches as the main process."""
    views = data.select_views(ds, "train")["view"].to_numpy()
    lv = data.LeanViews(ds, views, np.zeros((len(views), 6), np.float32), ("edges", "faces"), cache=False)
    lv[np.arange(3)]  # opened in the parent: must not leak into the workers
    plan = data.batch_plan(len(views), 32, 0, 0, chunk_of=lv.chunk_of)
    loader = torch.utils.data.DataLoader(lv, batch_size=None, sampler=plan, num_workers=2)
    got = [x for x, _, _ in loader]
    want = [lv[b][0] for b in plan]
    assert len(got) == len(want) and all(torch.equal(g, w) for g, w in zip(got, want, strict=True))


def test_cache_decision():
    assert data.should_cache("auto", 1 << 20) and not data.should_cache("auto", 1 << 50)
    assert data.should_cache("on", 1 << 50) and not data.should_cache("off", 1)
    with pytest.raises(CityGeoError):
        data.should_cache("sometimes", 1)
