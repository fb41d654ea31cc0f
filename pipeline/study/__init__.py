"""``citygeo study``: experiment grids, the paper's Table 1 from one TOML file, and the study's extras.

* :mod:`pipeline.study.runner`: the config (AOIs, grids, inputs, training) and the stage runner (AOI, render,
  train, eval), resumable cell by cell; :func:`~pipeline.study.runner.run_study`;
* :mod:`pipeline.study.keys` and :mod:`pipeline.study.checks`: every key and value of a config checked before
  anything runs (``--dry-run``);
* :mod:`pipeline.study.cli`: the command line;
* the extras, one module each: :mod:`pipeline.study.experiments` (LoD swap, transfer),
  :mod:`pipeline.study.cross_model` (queries from one model located in another), :mod:`pipeline.study.localization`
  (localizing unseen views; the demo's section too) and :mod:`pipeline.study.citywide` (an index over the sample);
* :mod:`pipeline.study.report`: ``results.md`` / ``results.csv`` laid out like the paper's Table 1 (the demo's
  report too).

The demo (:mod:`pipeline.demo`) is a study of the embedded sample; it sits beside this package.
"""
