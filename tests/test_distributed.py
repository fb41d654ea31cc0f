"""``citygeo render`` on Dask: a tiled AOI on a LocalCluster (also with a worker killed) equals the in-process run."""

from __future__ import annotations

import json
import logging
import os

import numpy as np
import pandas as pd
import pytest
import zarr
from helpers.processes import KillOnce

from citygeo.aoi import GridOptions
from citygeo.errors import CityGeoError
from citygeo.tiles import make_tiles
from pipeline.cli import main as cli
from render.distributed import DATASETS_JSON, PARTS, render_distributed
from render.run import render_aoi

pytest.importorskip("distributed")

BBOX = (391450.0, 5817830.0, 391530.0, 5817870.0)  # 2 x 1 tiles of 40 m in Kreuzberg
GRID = GridOptions(preset="demo", yaw_step=90.0, pitch=(0.0,), margin=80.0)
SIZE = ["--size", "40x30"]


@pytest.fixture(scope="module")
def tiles(berlin_sample, tmp_path_factory):
    out = tmp_path_factory.mktemp("dtiles") / "kreuzberg"
    make_tiles([berlin_sample], out, bbox=BBOX, tile=40.0, options=GRID)
    return out


@pytest.fixture(scope="module")
def reference(tiles, tmp_path_factory):
    """The tiled AOI rendered in this process (no scheduler), through the CLI."""
    out = tmp_path_factory.mktemp("dref") / "ref"
    assert cli(["render", str(tiles), "-o", str(out), *SIZE, "--shards", "2", "--quiet"]) == 0
    return out


def _images(d):
    g = zarr.open_group(d / "images.zarr", mode="r")
    return {k: g[k][:] for k in ("edges", "faces", "depth")}


def _table(d):
    return pd.read_parquet(d / "poses.parquet").drop(columns="geometry")


def _assert_same_dataset(a, b):
    ia, ib = _images(a), _images(b)
    for k in ia:
        assert ia[k].shape == ib[k].shape and np.array_equal(ia[k], ib[k]), k
    pd.testing.assert_frame_equal(_table(a), _table(b))


def test_in_process_tiles_join_the_plain_tile_renders(tiles, reference, tmp_path):
    meta = json.loads((reference / "render.json").read_text())
    t = _table(reference)
    assert not (reference / PARTS).exists()
    assert meta["distributed"]["workers"] == 0 and meta["distributed"]["units"] == 4  # 2 tiles x 2 shards
    assert meta["views"] == int((t["view"] >= 0).sum()) and meta["views"] > 100
    assert np.array_equal(np.sort(t.loc[t["view"] >= 0, "view"]), np.arange(meta["views"]))
    assert t["pose"].is_unique and set(t["tile"]) == {"tile_0_0", "tile_1_0"}
    train = t[t["split"] == "train"]
    assert not train.duplicated(["ix", "iy", "iyaw", "ipitch"]).any()  # shared border positions kept once
    assert sum(x["shared_border_poses_dropped"] for x in meta["tiles"]) > 0
    assert meta["aoi"]["size"] == [80.0, 40.0] and meta["aoi"]["origin"] == list(BBOX[:2])
    lat, lon = meta["aoi"]["center_lat_lon"]  # latitude first (docs/definitions.md), as in aoi.json
    assert 52.4 < lat < 52.6 and 13.3 < lon < 13.5 and meta["aoi"]["center_wgs84"] == [lat, lon]
    images = _images(reference)
    for name in ("tile_0_0", "tile_1_0"):  # every tile's rows are those of a plain render of its bundle
        plain = tmp_path / name
        render_aoi(tiles / name, plain, image_size_px=(40, 30), progress=False)
        pt = _table(plain).set_index("view")
        rows = t[(t["tile"] == name) & (t["view"] >= 0)]
        own = _images(plain)
        for k in images:
            assert np.array_equal(images[k][rows["view"].to_numpy()], own[k][rows["tile_view"].to_numpy()]), k
        ref_rows = pt.loc[rows["tile_view"].to_numpy()]
        assert np.allclose(rows[["x", "y", "yaw_deg"]].to_numpy(), ref_rows[["x", "y", "yaw_deg"]].to_numpy())
        assert np.array_equal(rows["valid"].to_numpy(), ref_rows["valid"].to_numpy())


def test_local_cluster_with_a_killed_worker_gives_the_same_views(tiles, reference, tmp_path, caplog, monkeypatch):
    marker, out = tmp_path / "killed", tmp_path / "dask"
    meta = render_distributed(tiles, out, dask="local:2", shards=2, image_size_px=(40, 30), chunk_views=8,
                              progress=False, on_chunk=KillOnce(marker))  # sent to the cluster's worker processes
    killed = int(marker.read_text())  # a worker died after rendering its first chunk
    d = meta["distributed"]
    assert d["workers"] == 2 and d["units"] == 4 and d["scheduler"].startswith("tcp://")
    assert killed not in d["unit_pids"] and os.getpid() not in d["unit_pids"]
    _assert_same_dataset(reference, out)
    assert not (out / PARTS).exists()
    # the same job again: nothing to do
    with caplog.at_level(logging.INFO, logger="citygeo"):  # a status line: the citygeo logger's
        again = render_distributed(tiles, out, image_size_px=(40, 30), chunk_views=8, shards=2, progress=True)
    assert again["distributed"]["fingerprint"] == d["fingerprint"]
    assert "already rendered by this job" in caplog.text


def test_cli_on_a_running_scheduler_equals_plain_renders(tiles, tmp_path):
    from distributed import LocalCluster

    bundles = [tiles / "tile_0_0", tiles / "tile_1_0"]
    for b in bundles:
        render_aoi(b, tmp_path / "plain" / b.name, image_size_px=(40, 30), limit=40, progress=False)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        one = ["render", str(bundles[0]), "-o", str(tmp_path / "d"), *SIZE, "--limit", "40", "--quiet"]
        assert cli([*one, "--scheduler", cluster.scheduler_address]) == 0
        both = ["render", *map(str, bundles), "-o", str(tmp_path / "m"), *SIZE, "--limit", "40", "--quiet"]
        assert cli([*both, "--scheduler", cluster.scheduler_address, "--shards", "2"]) == 0
    meta = json.loads((tmp_path / "d" / "render.json").read_text())
    assert meta["distributed"]["units"] == 4 and meta["distributed"]["workers"] == 2  # 4 shards, merged
    _assert_same_dataset(tmp_path / "plain" / "tile_0_0", tmp_path / "d")
    # several AOI folders: one dataset each, and an index written last
    index = json.loads((tmp_path / "m" / DATASETS_JSON).read_text())
    assert sorted(index["datasets"]) == ["tile_0_0", "tile_1_0"] and index["distributed"]["units"] == 4
    assert index["views"] == 80 and not (tmp_path / "m" / PARTS).exists()
    for b in bundles:
        _assert_same_dataset(tmp_path / "plain" / b.name, tmp_path / "m" / b.name)


def test_errors(tiles, tmp_path, capsys, monkeypatch):
    out = str(tmp_path / "o")
    for extra, msg in [(["--dask", "local:0"], "local:N with N >= 1"),
                       (["--dask", "2", "--scheduler", "tcp://x:1"], "not both"),
                       (["--dask", "local:2", "--shard", "1/2"], "--shards N"),
                       (["--shards", "0"], "at least one part")]:
        assert cli(["render", str(tiles), "-o", out, *SIZE, "--quiet", *extra]) == 2
        assert msg in capsys.readouterr().err
    assert cli(["render", str(tiles), str(tiles / "tile_0_0"), "-o", out, "--quiet"]) == 2
    assert "render it on its own" in capsys.readouterr().err
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(CityGeoError, match="not a citygeo dataset"):
        render_distributed(tiles, tmp_path / "mine", image_size_px=(40, 30), progress=False)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"
    monkeypatch.setattr("render.distributed.CONNECT_TIMEOUT_S", 1.0)
    assert cli(["render", str(tiles), "-o", out, "--scheduler", "tcp://127.0.0.1:9", "--quiet"]) == 2
    assert "cannot reach the Dask scheduler" in capsys.readouterr().err
