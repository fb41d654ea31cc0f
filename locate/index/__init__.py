"""A localization index over a whole city model (``citygeo index`` / ``citygeo locate INDEX``).

:mod:`locate.index.build` (the build, stage by stage: :mod:`locate.index.stages`), :mod:`locate.index.settings`
(presets), :mod:`locate.index.citywide` (searching it), :mod:`locate.index.run` (a query set over it),
:mod:`locate.index.plots` and :mod:`locate.index.cli`.
"""
