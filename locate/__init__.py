"""Localizing unseen views over a map, an AOI run or a city index: the map's candidates, refined by render and
compare (the layer between :mod:`learn` and :mod:`pipeline`).

The front door (:mod:`locate.api`)::

    m = locate.open_map("index-or-run")
    a = m.locate(m.query_from_files(labels="l.png", label_set="cityscapes-train"))   # a.as_json()

One localizer for every map: a map supplies candidates (:mod:`locate.candidates`; an AOI run's network and
retrieval, :mod:`locate.localizer`; an index's retrieval, :mod:`locate.index.candidates`) and everything after
them is :mod:`locate.engine`; :mod:`locate.run` is the one run driver.

The modules, one job each: :mod:`locate.search` (the search schedule and the render-and-compare search, no
network), :mod:`locate.localizer` (a trained run: network prior and retrieval seeds, holding a search),
:mod:`locate.measures`, :mod:`locate.run` (a query dataset and its outputs), :mod:`locate.photo.query` (one query
from image files: masks or a label map of any size, EXIF), :mod:`locate.plots` and :mod:`locate.cli`
(``citygeo locate``). Exported, each imported on first use (torch and Mitsuba load only
when a network runs or a hypothesis is rendered)::

    import locate
    from render.store import dataset_camera, open_dataset

    located = locate.localize_dataset("run", "queries", "located")        # predictions.parquet, metrics.json
    loc = locate.Localizer("run", camera=dataset_camera(open_dataset("queries")))
    network, answer = loc.localize_view({"edges": edges, "faces": faces})   # one query's (h, w) images
    where = locate.localize_images("run", {"edges": edges, "faces": faces})  # x, y, lat, lon, heading_deg
"""

from citygeo.lazy import lazy_exports

EXPORTS: dict[str, tuple[str, str]] = {
    "open_map": ("locate.api", "open_map"),
    "Map": ("locate.api", "Map"),
    "Located": ("locate.api", "Located"),
    "Query": ("locate.engine", "Query"),
    "Candidates": ("locate.candidates", "Candidates"),
    "Prior": ("locate.priors", "Prior"),
    "locate_dataset": ("locate.run", "locate_dataset"),
    "locate_photos": ("locate.run", "locate_photos"),
    "Localizer": ("locate.localizer", "Localizer"),
    "run_camera": ("locate.localizer", "run_camera"),
    "localize_images": ("locate.api", "localize_images"),
    "localize_dataset": ("locate.run", "localize_dataset"),
    "select_queries": ("locate.run", "select_queries"),
    "write_outputs": ("locate.run", "write_outputs"),
    "Refiner": ("locate.search", "Refiner"),
    "SearchConfig": ("locate.search", "SearchConfig"),
    "SEARCH_PRESETS": ("locate.search", "SEARCH_PRESETS"),
    "search_preset": ("locate.search", "search_preset"),
    "Answer": ("locate.search", "Answer"),
    "locate_metrics": ("locate.measures", "locate_metrics"),
    "build_query": ("locate.photo.query", "build_query"),
    "parse_fov_range": ("locate.photo.query", "parse_fov_range"),
    "locate_figure": ("locate.plots", "locate_figure"),
    "figure_from_outputs": ("locate.plots", "figure_from_outputs"),
}
__all__ = list(EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, EXPORTS)
