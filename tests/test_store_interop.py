"""Third-party readers of the outputs: the zarr store in xarray, GeoParquet in one encoding with a heading."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import xarray as xr
from helpers.bundles import berlin_bundle

from citygeo.angles import heading_from_yaw
from render.merge import merge_shards
from render.run import render_aoi
from render.store import open_dataset

OPTS = {"image_size_px": (48, 36), "split": "test", "limit": 24, "chunk_views": 16, "progress": False}


@pytest.fixture(scope="module")
def aoi(tmp_path_factory):
    return berlin_bundle(tmp_path_factory)


@pytest.fixture(scope="module")
def dataset(aoi, tmp_path_factory):
    out = tmp_path_factory.mktemp("interop") / "ds"
    render_aoi(aoi, out, depth_far=300.0, **OPTS)
    return open_dataset(out)


def geo_meta(path):
    return json.loads(pq.read_schema(path).metadata[b"geo"])


def test_xarray_opens_the_store_with_dimensions_units_and_decoded_depth(dataset):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "missing dimension_names", no "consolidated metadata" warning
        ds = xr.open_zarr(dataset.root / "images.zarr")
    n = dataset.meta["views"]
    assert dict(ds.sizes) == {"view": n, "y": 36, "x": 48}
    for name in ("edges", "faces", "depth"):
        assert ds[name].dims == ("view", "y", "x")
        assert ds[name].attrs["long_name"] and "units" in ds[name].attrs
    assert ds["depth"].attrs["units"] == "m"
    assert ds["depth"].encoding["scale_factor"] == pytest.approx(300.0 / 65535)
    assert ds["depth"].attrs["sky_value"] == 65535
    raw = dataset.array("depth")[:]
    metres = ds["depth"].values
    assert np.allclose(metres, raw * (300.0 / 65535))
    assert np.allclose(metres[raw == 65535], 300.0) and (raw == 65535).any()  # sky decodes to depth_far
    assert np.array_equal(ds["edges"].values, dataset.array("edges")[:])  # binary images are not masked
    assert ds["edges"].dtype == np.uint8
    raw_ds = xr.open_zarr(dataset.root / "images.zarr", mask_and_scale=False)
    assert raw_ds["depth"].dtype == np.uint16


def test_group_attributes_link_views_to_their_poses(dataset):
    ds = xr.open_zarr(dataset.root / "images.zarr")
    assert ds.attrs["poses"] == "../poses.parquet" and ds.attrs["poses_view_column"] == "view"
    poses = pd.read_parquet((dataset.root / "images.zarr" / ds.attrs["poses"]).resolve())
    rendered = poses[poses[ds.attrs["poses_view_column"]] >= 0].sort_values("view")
    assert rendered["view"].tolist() == list(range(ds.sizes["view"]))
    # the sky share of each view's top row, from the images, agrees with the table's sky_top_fraction
    top = ds["depth"].isel(y=0).values == 300.0
    assert np.allclose(top.mean(axis=1), rendered["sky_top_fraction"].to_numpy(), atol=1e-6)


def test_merged_shards_are_xarray_ready_too(aoi, tmp_path):
    parts = []
    for k in (1, 2):
        p = tmp_path / f"part{k}"
        render_aoi(aoi, p, **{**OPTS, "shard": (k - 1, 2)})
        parts.append(p)
    merge_shards(parts, tmp_path / "merged", progress=False)
    ds = xr.open_zarr(tmp_path / "merged" / "images.zarr", consolidated=True)  # consolidated: fails if absent
    assert ds["depth"].dims == ("view", "y", "x") and ds["depth"].attrs["units"] == "m"
    one = xr.open_zarr(tmp_path / "part1" / "images.zarr")
    assert np.array_equal(ds["camera_x"].values[:one.sizes["view"]], one["camera_x"].values)


def test_views_and_poses_are_coordinates_and_open_images_gives_float32(aoi, dataset, tmp_path):
    """``xr.open_zarr(...).sel(view=i)`` carries view i's camera (no pose-table lookup); render.open_images
    decodes depth to float32 metres; merged shards and corrupted copies get the same coordinates."""
    import render
    from render.store_attrs import POSE_COORDS

    ds = xr.open_zarr(dataset.root / "images.zarr")
    rows = dataset.poses[dataset.poses["view"] >= 0].set_index("view").sort_index()
    assert list(ds["view"].values) == list(range(len(rows)))
    for name, (col, *_) in POSE_COORDS.items():
        if col in rows.columns:
            assert name in ds.coords and ds[name].dims == ("view",), name
            assert np.array_equal(ds[name].values, rows[col].to_numpy()), name
    view = int(rows.index[5])
    one = ds.sel(view=view)
    assert float(one["camera_x"]) == rows.loc[view, "x"] and float(one["heading_deg"]) == rows.loc[view, "heading_deg"]
    assert one["edges"].shape == (36, 48)
    images = render.open_images(dataset.root)
    assert images["depth"].dtype == np.float32 and images["depth"].attrs["units"] == "m"
    assert np.allclose(images["depth"].values, ds["depth"].values, atol=1e-3)  # the same metres, in float32
    assert float(images["depth"].max()) == pytest.approx(300.0)  # sky = depth_far
    from render.corrupt import Corruption, corrupt_dataset

    corrupt_dataset(dataset.root, tmp_path / "bad", Corruption(0.2, 0.0, 0), seed=1)
    bad = xr.open_zarr(tmp_path / "bad" / "images.zarr")
    assert np.array_equal(bad["camera_y"].values, ds["camera_y"].values)


def test_every_geoparquet_file_is_wkb_with_a_heading(aoi, dataset):
    for path in (aoi / "poses.parquet", aoi / "buildings.parquet", dataset.root / "poses.parquet"):
        meta = geo_meta(path)
        for col, spec in meta["columns"].items():
            assert spec["encoding"] == "WKB", (path.name, col)
            assert spec["crs"]["id"]["code"] == 25833  # PROJJSON
    for path in (aoi / "poses.parquet", dataset.root / "poses.parquet"):
        t = pd.read_parquet(path)
        cols = list(t.columns)
        assert cols.index("heading_deg") == cols.index("yaw_deg") + 1
        assert np.allclose(t["heading_deg"], (90.0 - t["yaw_deg"]) % 360.0)
        assert t["heading_deg"].between(0, 360, inclusive="left").all()


def test_store_attrs_names_agree_with_the_store():
    from render import store, store_attrs

    assert store_attrs.ARRAYS == store.CHANNELS and store_attrs.STORE == store.IMAGES
    assert store_attrs.DEPTH_MAX == store.DEPTH_MAX


def test_query_poses_are_wkb_with_a_heading(aoi, tmp_path):
    from citygeo.bundle import read_bundle
    from citygeo.queries import write_poses

    bundle = read_bundle(aoi)
    x0, y0 = bundle.origin
    table = pd.DataFrame({"pose": [0, 1], "x": [x0 + 5, x0 + 9], "y": [y0 + 5, y0 + 7], "z": [1.7, 1.7],
                          "yaw_deg": [0.0, 135.0], "pitch_deg": [3.0, 6.0]})
    path = write_poses(table, bundle, tmp_path / "queries.parquet")
    assert geo_meta(path)["columns"]["geometry"]["encoding"] == "WKB"
    assert pd.read_parquet(path)["heading_deg"].tolist() == [90.0, 315.0]


def test_heading_convention():
    assert np.allclose(heading_from_yaw([0, 90, 180, 270, 45, 359]), [90, 0, 270, 180, 45, 91])


def test_store_carries_its_crs_the_cf_way(dataset, tmp_path):
    """``spatial_ref`` (CF grid mapping: ``crs_wkt``) is a coordinate that xarray opens and pyproj (and so
    rioxarray, which reads the same attributes) turns into the pose table's CRS; camera_x/y name it."""
    from pyproj import CRS

    ds = xr.open_zarr(dataset.root / "images.zarr")
    assert "spatial_ref" in ds.coords and ds["spatial_ref"].dims == ()
    crs = CRS.from_cf(ds["spatial_ref"].attrs)
    assert crs.to_epsg() == 25833 and CRS.from_wkt(ds["spatial_ref"].attrs["spatial_ref"]) == crs
    assert ds["camera_x"].attrs["grid_mapping"] == "spatial_ref"
    rio = pytest.importorskip("rioxarray", reason="rioxarray not installed: its reader is checked through pyproj")
    assert rio and ds.rio.crs.to_epsg() == 25833
