"""Pose regression from lean images with torch: training, evaluation, maps, export.

The stage functions, imported on first use (torch loads only then)::

    import learn
    result = learn.train_run({"dataset": "dataset", "run_dir": "run", "task": "C", "epochs": 8})
    metrics = learn.evaluate_run("run", split="test")          # the paper's metrics, task C
    learn.make_map("run", "map_C.png", split="test")            # distinctiveness map
    learn.export_run("run")                                     # run/export: safetensors + config.json
    model, config = learn.load_exported("run/export")

``train_run`` is :func:`learn.train.main`, ``evaluate_run`` :func:`learn.evaluate.main`, ``export_run``
:func:`learn.export.export` and ``retrieval_run`` :func:`learn.retrieval.main` (a package attribute named
like its submodule ``train`` / ``evaluate`` / ``export`` would shadow it).
"""

from citygeo.lazy import lazy_exports

EXPORTS: dict[str, tuple[str, str]] = {
    "train_run": ("learn.train", "main"),
    "TrainConfig": ("learn.train", "TrainConfig"),
    "evaluate_run": ("learn.evaluate", "main"),
    "make_map": ("learn.evaluate", "make_map"),
    "load_model": ("learn.evaluate", "load_model"),
    "export_run": ("learn.export", "export"),
    "load_exported": ("learn.export", "load_exported"),
    "retrieval_run": ("learn.retrieval", "main"),
    "LabelCodec": ("learn.labels", "LabelCodec"),
}
__all__ = list(EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, EXPORTS)
