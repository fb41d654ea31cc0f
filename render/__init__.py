"""Rendering lean images of AOI bundles with Mitsuba 3 (see :mod:`render.run`).

Importing the package points ``DRJIT_LIBLLVM_PATH`` at a working libLLVM (>= 16) if none is set, so that
Dr.Jit, whoever imports it first, never loads one it aborts on (see :mod:`render.variant`).

The stage functions, imported on first use (Mitsuba and zarr load only then)::

    import render
    meta = render.render_aoi("aoi", "dataset", image_size_px=(160, 120))   # render.run.render_aoi
    ds = render.open_dataset("dataset")                          # images lazily from images.zarr
    images = render.open_images("dataset")                       # xarray: depth float32 m, poses as coords
    render.contact_sheet("dataset", "sheet.png", n=16)

Each export keeps its module's own name (``render.merge.merge_shards``, ``render.corrupt.corrupt_dataset``, ...).
"""

from citygeo.lazy import lazy_exports
from render.variant import prepare_environment as _prepare_environment

_prepare_environment()

EXPORTS: dict[str, tuple[str, str]] = {
    "render_aoi": ("render.run", "render_aoi"),
    "merge_shards": ("render.merge", "merge_shards"),
    "render_distributed": ("render.distributed", "render_distributed"),
    "contact_sheet": ("render.sheet", "contact_sheet"),
    "open_dataset": ("render.store", "open_dataset"),
    "open_images": ("render.store", "open_images"),
    "LeanDataset": ("render.store", "LeanDataset"),
    "describe_store": ("render.store_attrs", "describe_store"),
    "Camera": ("render.camera", "Camera"),
    "dataset_camera": ("render.store", "dataset_camera"),
    "CameraPoses": ("render.camera", "CameraPoses"),
    "corrupt_dataset": ("render.corrupt", "corrupt_dataset"),
    "HypothesisScorer": ("render.compare", "HypothesisScorer"),
}
__all__ = list(EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, EXPORTS)
