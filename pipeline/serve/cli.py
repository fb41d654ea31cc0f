"""``citygeo serve MAP [--host 127.0.0.1] [--port 8765] [--workers N] [--threads T] [--queue Q] [--search S]``.

MAP is a training run folder (an AOI's map) or a localization index. uvicorn serves
:func:`pipeline.serve.app.create_app` on ``host:port`` (127.0.0.1 by default: only this machine), with
``--workers`` processes that each hold the map (:mod:`pipeline.serve.workers`). Nothing is written to MAP.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from citygeo.checks import arg_int
from citygeo.errors import CityGeoError

SEARCHES = ("default", "fast", "wide")
log = logging.getLogger("citygeo")


def add_serve_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("map_dir", metavar="MAP", type=Path,
                   help="training run folder (citygeo train) or localization index (citygeo index)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1: this machine only; 0.0.0.0 exposes it)")
    p.add_argument("--port", type=arg_int(0, 65535), default=8765, help="port (default 8765; 0: any free one)")
    p.add_argument("--workers", type=arg_int(0, 256), default=1, metavar="N",
                   help="worker processes, each holding the map (default 1; 0: answer in the server process)")
    p.add_argument("--threads", type=arg_int(1, 1024), default=None, metavar="T",
                   help="Dr.Jit and torch threads of each worker (default: the cores shared out among them)")
    p.add_argument("--queue", type=arg_int(0, 10000), default=None, metavar="Q",
                   help="requests waiting beyond those being answered before a 503 (default 2 per worker)")
    p.add_argument("--search", choices=SEARCHES, default=None,
                   help="the refinement's schedule (default: the map's, as citygeo locate)")
    p.add_argument("--max-upload-mb", type=arg_int(1, 1024), default=32, metavar="MB",
                   help="the largest request body (default 32 MiB)")


def _check_port(host: str, port: int) -> None:
    """One error line where the address cannot be listened on (in use, not this machine's), before the map loads."""
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        with socket.socket(infos[0][0], socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(infos[0][4])
    except OSError as exc:
        raise CityGeoError(f"serve: cannot listen on {host}:{port}: {exc.strerror or exc}") from None


def run_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from locate.api import map_kind
    from pipeline.serve.app import create_app
    from pipeline.serve.workers import Pool

    kind = map_kind(args.map_dir)  # a wrong MAP is one error line before anything starts
    _check_port(args.host, args.port)
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning(f"serve: listening on {args.host}: other machines can reach the service")
    pool = Pool(args.map_dir, workers=args.workers, threads=args.threads, queue=args.queue, search=args.search)
    app = create_app(pool, max_body=args.max_upload_mb << 20)
    log.info(f"serve: {kind} map {args.map_dir} on http://{args.host}:{args.port}/ ({args.workers} worker(s), "
             f"{pool.threads or 'default'} thread(s) each, {pool.capacity} requests at most)")
    try:
        uvicorn.run(app, host=args.host, port=args.port, log_level="warning", access_log=False,
                    timeout_graceful_shutdown=5)
    except OSError as exc:
        raise CityGeoError(f"serve: cannot listen on {args.host}:{args.port}: {exc.strerror or exc}") from None
    return 0
