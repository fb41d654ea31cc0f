"""A localization index over a whole city model (``citygeo index`` / ``citygeo locate INDEX``).

:mod:`locate.index.build` (the build, stage by stage: :mod:`locate.index.stages`), :mod:`locate.index.settings`
(presets), :mod:`locate.index.candidates` (where to look: its retrieval channels, fused by rank),
:mod:`locate.index.citywide` (the index as a map of the one localizer, :mod:`locate.engine`),
:mod:`locate.index.run` (what the build's calibration reads) and :mod:`locate.index.cli` (``citygeo index``
and the prior flags). Locating over it is :mod:`locate.api` and :mod:`locate.run`, as for an AOI run.
"""
