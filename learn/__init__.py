"""Pose regression from lean images with torch: training, evaluation, maps, export.

The stage functions, imported on first use (torch loads only then)::

    import learn
    result = learn.train_run({"dataset": "dataset", "run_dir": "run", "task": "C", "epochs": 8})
    metrics = learn.evaluate_run("run", split="test")          # the paper's metrics, task C
    learn.make_map("run", "map_C.png", split="test")            # distinctiveness map
    learn.export_run("run")                                     # run/export: safetensors + config.json
    model, config = learn.load_exported("run/export")

Each export keeps its module's own name (``learn.train.train_run``, ``learn.evaluate.evaluate_run``, ...).
Localizing unseen views with a trained run is the layer above: :mod:`locate`.
"""

from citygeo.lazy import lazy_exports

EXPORTS: dict[str, tuple[str, str]] = {
    "train_run": ("learn.train", "train_run"),
    "TrainConfig": ("learn.train", "TrainConfig"),
    "evaluate_run": ("learn.evaluate", "evaluate_run"),
    "make_map": ("learn.evaluate", "make_map"),
    "load_model": ("learn.evaluate", "load_model"),
    "export_run": ("learn.export", "export_run"),
    "load_exported": ("learn.export", "load_exported"),
    "retrieval_run": ("learn.retrieval", "retrieval_run"),
    "LabelCodec": ("learn.labels", "LabelCodec"),
    "resolve_training": ("learn.settings", "resolve_training"),
}
__all__ = list(EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, EXPORTS)
