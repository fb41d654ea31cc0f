"""Self-describing image store: the dimension names and attributes that make ``images.zarr`` xarray-ready.

Every image array has the dimensions ``("view", "y", "x")`` (zarr v3 ``dimension_names``, set when the
array is created) and CF-style attributes (``long_name``, ``units``; for ``depth`` the ``scale_factor``
``depth_far / 65535`` that turns the stored uint16 into metres and the ``sky_value`` 65535). The group's
attributes say where a view's pose is: row ``view == i`` of ``../poses.parquet`` describes view ``i``, and the
store carries that link itself: a ``view`` coordinate (0 .. n-1) and the camera of each view as coordinates
along it (:data:`POSE_COORDS`: ``camera_x``, ``camera_y`` in the model CRS, ``camera_z`` where the table has it,
``yaw_deg``, ``pitch_deg``, ``heading_deg``, ``pose``, ``valid``; named ``camera_*`` because ``x`` and ``y`` are
the image's column and row dimensions), and their CRS the CF way: a scalar ``spatial_ref`` variable with
``crs_wkt`` (:func:`write_spatial_ref`; ``ds.spatial_ref.attrs["crs_wkt"]``, and rioxarray's ``ds.rio.crs``).
:func:`describe_store` writes them once a dataset is complete and
consolidates the metadata, so that::

    import xarray as xr
    ds = xr.open_zarr("DATASET/images.zarr")   # depth decoded to metres (sky = depth_far)
    ds.sel(view=3).camera_x, ds.isel(view=ds.heading_deg.values < 90)

opens without warnings and needs no path arithmetic; ``xr.open_zarr(..., mask_and_scale=False)`` keeps the
raw uint16. xarray decodes depth to float64 there (it takes the decoded type from the Python type of the
``scale_factor`` attribute, and JSON attributes have no float32); :func:`render.store.open_images` opens the
same store with depth as float32 metres.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

DIMS = ("view", "y", "x")
DEPTH_MAX = 65535  # render.lean.DEPTH_MAX (uint16), repeated here so the store module stays import-light
STORE = "images.zarr"  # render.store.IMAGES and CHANNELS, repeated: render.store imports this module
ARRAYS = ("edges", "faces", "depth")
POSES_FILE = "poses.parquet"  # render.store.POSES, repeated for the same reason
SPATIAL_REF = "spatial_ref"
"""The CF grid-mapping variable: the CRS of ``camera_x``, ``camera_y`` (``crs_wkt``; xarray and rioxarray)."""
POSE_COORDS = {  # coordinate name: (poses.parquet column, long_name, units)
    "pose": ("pose", "pose id (row of the AOI's or the query pose table)", "1"),
    "camera_x": ("x", "camera easting in the model CRS", "m"),
    "camera_y": ("y", "camera northing in the model CRS", "m"),
    "camera_z": ("z", "camera z column of poses.parquet (height above the ground where given)", "m"),
    "yaw_deg": ("yaw_deg", "camera yaw, counter-clockwise from east", "degree"),
    "pitch_deg": ("pitch_deg", "camera pitch, up from the horizon", "degree"),
    "heading_deg": ("heading_deg", "camera heading, clockwise from north", "degree"),
    "valid": ("valid", "the view passes the validity rules", "1"),
}
"""The pose-table columns written into the store as coordinates along ``view`` (those the table has)."""


def array_attributes(name: str, depth_far: float) -> dict[str, Any]:
    """CF-style attributes of image array ``name`` (``edges``, ``faces`` or ``depth``)."""
    if name == "edges":
        return {"long_name": "edge pixel: its facet id differs from its right or lower neighbour's",
                "units": "1", "flag_values": [0, 1], "flag_meanings": "no_edge edge"}
    if name == "faces":
        return {"long_name": "building surface pixel (not ground, not sky)", "units": "1",
                "flag_values": [0, 1], "flag_meanings": "not_building building"}
    if name == "depth":
        return {"long_name": "range along the camera ray", "units": "m",
                "scale_factor": float(depth_far) / DEPTH_MAX, "add_offset": 0.0,
                "sky_value": DEPTH_MAX, "depth_far": float(depth_far),
                "comment": f"metres = value * scale_factor, clipped at depth_far ({float(depth_far):g} m); "
                           f"sky (no hit) = {DEPTH_MAX}, i.e. depth_far once decoded"}
    raise ValueError(f"unknown image array {name!r}")


def group_attributes(depth_far: float, poses: str = "../poses.parquet") -> dict[str, Any]:
    """Attributes of the ``images.zarr`` group: what it holds and how a view links to its pose."""
    return {"title": "citygeo lean images", "dimensions": list(DIMS),
            "poses": poses, "poses_view_column": "view",
            "comment": "view i of every array is the row of poses.parquet whose `view` column is i "
                       "(rows with view = -1 were not rendered); x, y, z, yaw_deg and heading_deg there "
                       "give the camera; y is the image row (0 at the top), x the column",
            "depth_far": float(depth_far)}


def describe_store(root: str | Path, depth_far: float) -> None:
    """Make a finished dataset's image store self-describing (xarray-ready).

    Parameters
    ----------
    root : str or Path
        The dataset folder: ``root/images.zarr`` is described, ``root/poses.parquet`` (when present) gives the
        ``view`` coordinate's pose columns.
    depth_far : float
        The depth normalization range in metres (the ``scale_factor`` of depth is ``depth_far / 65535``).

    Returns
    -------
    None
        The arrays' and the group's attributes are written, the ``view`` coordinate and the pose coordinates
        (:data:`POSE_COORDS`) added or replaced, and the metadata consolidated.

    Raises
    ------
    FileNotFoundError
        ``root/images.zarr`` is not a zarr group.
    """
    import zarr
    from zarr.errors import ZarrUserWarning

    store = Path(root) / STORE
    group = zarr.open_group(store, mode="r+")
    coords = write_view_coordinates(group, Path(root) / POSES_FILE)
    if write_spatial_ref(group, Path(root) / POSES_FILE):
        coords.append(SPATIAL_REF)
    for name in ARRAYS:
        if name in group:
            group[name].attrs.update({**array_attributes(name, depth_far),
                                      **({"coordinates": " ".join(coords)} if coords else {})})
    group.attrs.update(group_attributes(depth_far))
    with warnings.catch_warnings():  # consolidated metadata is a zarr-python extension of format 3
        warnings.simplefilter("ignore", ZarrUserWarning)
        zarr.consolidate_metadata(store)


def poses_crs(poses: Path) -> Any:
    """The CRS of a GeoParquet pose table (its ``geo`` metadata's PROJJSON), or None."""
    import json

    import pyarrow.parquet as pq
    from pyproj import CRS

    if not poses.is_file():
        return None
    geo = (pq.read_schema(poses).metadata or {}).get(b"geo")
    if not geo:
        return None
    meta = json.loads(geo)
    col = meta.get("columns", {}).get(meta.get("primary_column", "geometry"), {})
    return CRS.from_json_dict(col["crs"]) if col.get("crs") else None


def write_spatial_ref(group: Any, poses: Path) -> bool:
    """The CF grid mapping of the camera positions: a scalar ``spatial_ref`` variable with ``crs_wkt`` (and
    ``spatial_ref``, the attribute rioxarray and GDAL read) of the pose table's CRS, named by ``camera_x`` and
    ``camera_y`` as their ``grid_mapping``. False where the table has no CRS."""
    import numpy as np

    crs = poses_crs(poses)
    if crs is None:
        return False
    wkt = crs.to_wkt()
    if SPATIAL_REF in group:
        del group[SPATIAL_REF]
    arr = group.create_array(SPATIAL_REF, shape=(), dtype=np.int32, dimension_names=())
    arr[()] = 0
    attrs = {"crs_wkt": wkt, "spatial_ref": wkt, "long_name": f"coordinate reference system: {crs.name}"}
    try:
        cf = crs.to_cf()
        attrs.update({k: v for k, v in cf.items() if k not in attrs and isinstance(v, str | int | float)})
    except Exception:  # noqa: BLE001 - a CRS without a CF form keeps its WKT
        pass
    epsg = crs.to_epsg()
    if epsg:
        attrs["epsg_code"] = f"EPSG:{epsg}"
    arr.attrs.update(attrs)
    for name in ("camera_x", "camera_y"):
        if name in group:
            group[name].attrs.update({"grid_mapping": SPATIAL_REF})
    return True


def write_view_coordinates(group: Any, poses: Path) -> list[str]:
    """The ``view`` coordinate (0 .. n-1) and the pose columns of each view (:data:`POSE_COORDS`) as 1-D arrays
    of ``group`` along ``view``; returns the names of the pose coordinates written (none without a table)."""
    import numpy as np
    import pandas as pd
    import pyarrow.parquet as pq

    first = next((group[a] for a in ARRAYS if a in group), None)
    if first is None:
        return []
    n = int(first.shape[0])
    arrays = {"view": (np.arange(n, dtype=np.int64), {"long_name": "view index (the images' first axis)",
                                                      "units": "1"})}
    names: list[str] = []
    if poses.is_file():
        wanted = {"view"} | {col for col, *_ in POSE_COORDS.values()}
        table = pd.read_parquet(poses, columns=[c for c in pq.read_schema(poses).names if c in wanted])
        rows = table[table["view"] >= 0].set_index("view").sort_index()
        if len(rows) == n and (rows.index.to_numpy() == np.arange(n)).all():
            for name, (col, long_name, units) in POSE_COORDS.items():
                if col in rows.columns:
                    values = rows[col].to_numpy()
                    values = values.astype(bool) if col == "valid" else values
                    arrays[name] = (values, {"long_name": long_name, "units": units, "poses_column": col})
                    names.append(name)
    for name, (values, attrs) in arrays.items():
        if name in group:
            del group[name]
        arr = group.create_array(name, shape=values.shape, dtype=values.dtype, chunks=(max(1, n),),
                                 dimension_names=("view",))
        if n:
            arr[:] = values
        arr.attrs.update(attrs)
    return names
