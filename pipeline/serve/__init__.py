"""``citygeo serve MAP``: localization as an HTTP service, with a map page (see :mod:`pipeline.serve.app`).

* :mod:`pipeline.serve.engine`: the one adapter over :mod:`locate.api` (every call into ``locate`` is there);
* :mod:`pipeline.serve.workers`: the worker processes, each holding one map, and the bounded queue;
* :mod:`pipeline.serve.app`: the Starlette app (``/``, ``/health``, ``/map``, ``/locate``);
* :mod:`pipeline.serve.cli`: ``citygeo serve`` (uvicorn on 127.0.0.1 by default).
"""
