"""Process-level test aids: a render callback that kills the process running it, once (a worker dying mid-job)."""

from __future__ import annotations

import os
import signal
from pathlib import Path


class KillOnce:
    """An ``on_chunk`` callback (:func:`render.distributed.render_distributed`, :func:`render.run.render_aoi`)
    that, after the first chunk rendered anywhere, SIGKILLs the process it runs in, once: the first caller
    creates ``marker`` (holding its pid) and dies; later callers find the marker and go on. A plain class, so
    Dask pickles it by reference for its workers."""

    def __init__(self, marker: str | Path) -> None:
        self.marker = str(marker)

    def __call__(self, _chunk: int) -> None:
        try:
            fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        os.kill(os.getpid(), signal.SIGKILL)
