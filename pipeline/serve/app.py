"""The HTTP app of ``citygeo serve`` (Starlette): the map page, ``/health``, ``/map`` and ``/locate``.

* ``GET /``: the page (``static/index.html``: footprints as SVG vectors, no tiles, no internet; drop a label
  map or masks, see the answer as a point, a view cone and the alternatives, the query beside a render from
  the answer).
* ``GET /health``: ``{"status": "ok", ...}`` once every worker holds the map (503 ``loading`` before).
* ``GET /map``: the map's kind, extent (model CRS and WGS84), CRS, camera and footprints (GeoJSON, WGS84).
* ``POST /locate``, multipart: the fields of :data:`pipeline.serve.engine.FIELDS`; answers the single-query
  JSON of ``citygeo locate MAP ...`` (:meth:`locate.api.Located.as_json`).

Errors are one line of JSON, ``{"error": "..."}``, never a traceback: 400 for a bad query (not an image, a
wrong label set, a NaN field, a prior whose disc misses the map), 413 for a body over ``max_body`` bytes, 503
with ``Retry-After`` when every worker is busy and the queue is full, 404/405 for other paths. Each request
is one log line (``serve: POST /locate 200 812 ms, 1 of 3 in``).
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.exceptions import HTTPException
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from pipeline.serve.engine import FILE_FIELDS
from pipeline.serve.workers import Busy, Pool

STATIC = Path(__file__).resolve().parent / "static"
MAX_BODY = 32 << 20
"""The largest request body (bytes) by default: a 4000x3000 photo and its label map fit."""
log = logging.getLogger("citygeo")


def error(status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    """One line of JSON: ``{"error": message}``."""
    return JSONResponse({"error": " ".join(str(message).split())}, status_code=status, headers=headers)


class TooBig(Exception):
    """The request body is over the limit."""


async def _body(request: Request, limit: int) -> bytes:
    """The request body, read at most ``limit`` bytes far (:class:`TooBig` past it)."""
    size = request.headers.get("content-length")
    if size is not None and size.isdigit() and int(size) > limit:
        raise TooBig()
    parts, n = [], 0
    async for chunk in request.stream():
        n += len(chunk)
        if n > limit:
            raise TooBig()
        parts.append(chunk)
    return b"".join(parts)


def create_app(pool: Pool, *, max_body: int = MAX_BODY) -> Starlette:
    """The app over a :class:`pipeline.serve.workers.Pool` (started on the app's start-up, closed on its end)."""

    @contextlib.asynccontextmanager
    async def lifespan(app: Starlette) -> Any:
        t0 = time.perf_counter()
        pids = await pool.warm_up()
        log.info(f"serve: {pool.map_info['kind']} map {pool.map_info['path']} ready in {len(pids)} worker "
                 f"process(es) after {time.perf_counter() - t0:.1f} s")
        try:
            yield
        finally:
            pool.close()

    async def page(request: Request) -> Response:
        return FileResponse(STATIC / "index.html", media_type="text/html")

    async def health(request: Request) -> Response:
        body = {"status": "ok" if pool.ready else "loading", "workers": pool.workers, "threads": pool.threads,
                "pending": pool.pending, "capacity": pool.capacity, "served": pool.served}
        if pool.ready:
            body.update(map=pool.map_info["path"], kind=pool.map_info["kind"])
        return JSONResponse(body, status_code=200 if pool.ready else 503)

    async def map_info(request: Request) -> Response:
        if not pool.ready:
            return error(503, "the map is still loading", {"Retry-After": "5"})
        return JSONResponse(pool.map_info)

    async def locate(request: Request) -> Response:
        if not request.headers.get("content-type", "").startswith(("multipart/form-data",
                                                                     "application/x-www-form-urlencoded")):
            return error(415, "POST /locate takes multipart/form-data (files: labels, or edges and faces; fields)")
        limit = getattr(request.app.state, "max_body", max_body)
        try:
            request._body = await _body(request, limit)  # noqa: SLF001 - the form parser reads it from there
        except TooBig:
            size = f"{limit >> 20} MiB" if limit >= 1 << 20 else f"{limit} bytes"
            return error(413, f"the request is over {size} (the service's --max-upload-mb)")
        fields: dict[str, str] = {}
        files: dict[str, bytes] = {}
        try:
            async with request.form(max_files=len(FILE_FIELDS), max_fields=64, max_part_size=1 << 16) as form:
                for key, value in form.multi_items():
                    if key in fields or key in files:
                        return error(400, f"field {key!r} given twice")
                    if isinstance(value, str):
                        fields[key] = value
                    else:
                        files[key] = await value.read()
        except HTTPException as exc:
            return error(400, f"unreadable form: {exc.detail}")
        except Exception as exc:  # noqa: BLE001 - a malformed multipart body
            return error(400, f"unreadable form: {type(exc).__name__}")
        try:
            status, body = await pool.locate(fields, files)
        except Busy:
            wait = max(1, math.ceil(pool.pending / max(1, pool.workers)))
            return error(503, f"busy: {pool.pending} requests in, the queue holds {pool.capacity}; retry later",
                         {"Retry-After": str(wait)})
        return JSONResponse(body, status_code=status)

    async def not_found(request: Request, exc: HTTPException) -> Response:
        return error(exc.status_code, f"{request.method} {request.url.path}: {exc.detail}")

    async def internal(request: Request, exc: Exception) -> Response:
        log.exception("serve: internal error")
        return error(500, f"internal error: {type(exc).__name__}")

    routes = [Route("/", page), Route("/health", health), Route("/map", map_info),
              Route("/locate", locate, methods=["POST"]), Mount("/static", StaticFiles(directory=STATIC))]
    return Starlette(routes=routes, lifespan=lifespan, middleware=[Middleware(OneLine, pool=pool)],
                     exception_handlers={HTTPException: not_found, Exception: internal})


class OneLine:
    """One log line per request: method, path, status, milliseconds, the requests in (ASGI middleware)."""

    def __init__(self, app: Any, pool: Pool) -> None:
        self.app = app
        self.pool = pool

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = [500]

        async def sent(message: Any) -> None:
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, sent)
        finally:
            log.info(f"serve: {scope['method']} {scope['path']} {status[0]} "
                     f"{1e3 * (time.perf_counter() - t0):.0f} ms, {self.pool.pending} of {self.pool.capacity} in")
