"""Self-describing image store: the dimension names and attributes that make ``images.zarr`` xarray-ready.

Every image array has the dimensions ``("view", "y", "x")`` (zarr v3 ``dimension_names``, set when the
array is created) and CF-style attributes (``long_name``, ``units``; for ``depth`` the ``scale_factor``
``depth_far / 65535`` that turns the stored uint16 into metres and the ``sky_value`` 65535). The group's
attributes say where a view's pose is: row ``view == i`` of ``../poses.parquet`` describes view ``i``.
:func:`describe_store` writes them once a dataset is complete and consolidates the metadata, so that::

    import xarray as xr
    ds = xr.open_zarr("DATASET/images.zarr")   # depth decoded to metres (sky = depth_far)

opens without warnings; ``xr.open_zarr(..., mask_and_scale=False)`` keeps the raw uint16.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

DIMS = ("view", "y", "x")
DEPTH_MAX = 65535  # render.lean.DEPTH_MAX (uint16), repeated here so the store module stays import-light
STORE = "images.zarr"  # render.store.IMAGES and CHANNELS, repeated: render.store imports this module
ARRAYS = ("edges", "faces", "depth")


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
    """Write the array and group attributes into ``root/images.zarr`` and consolidate its metadata."""
    import zarr
    from zarr.errors import ZarrUserWarning

    store = Path(root) / STORE
    group = zarr.open_group(store, mode="r+")
    for name in ARRAYS:
        if name in group:
            group[name].attrs.update(array_attributes(name, depth_far))
    group.attrs.update(group_attributes(depth_far))
    with warnings.catch_warnings():  # consolidated metadata is a zarr-python extension of format 3
        warnings.simplefilter("ignore", ZarrUserWarning)
        zarr.consolidate_metadata(store)
