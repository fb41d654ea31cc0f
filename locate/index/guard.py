"""One build at a time per index folder, and nothing left behind by a build that was refused or failed.

* :class:`BuildLock`: ``INDEX/.build/lock.json`` (``{"pid", "host", "started"}``), locked (``flock``) before any
  stage runs and unlocked when the build ends, however it ends. A second build into the same folder while the
  first runs is refused in one line naming the folder and the pid; a lock left by a process that is gone
  (``kill -9``, a crash) is free, and taken over.
* :func:`clean_failed`: a build that created its folder (or found it empty) and then failed (a refusal, an
  error) removes what it wrote; one that was interrupted (Ctrl-C) keeps it, so a rerun resumes.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
from pathlib import Path

from citygeo.errors import CityGeoError

LOCK = "lock.json"


class BuildLock:
    """The lock of an index build in ``folder`` (``.build/lock.json``); a context manager.

    Exclusion is the kernel's (:func:`fcntl.flock` on the file, released when the process ends however it
    ends, so the lock of a dead pid is free and taken over); the file holds the holder's pid, host and start
    time for the message a second build gets. The file is never removed (removing a locked file would let a
    third build lock a new one beside it)."""

    def __init__(self, folder: Path, index: Path) -> None:
        self.path = Path(folder) / LOCK
        self.index = index
        self._fd: int | None = None

    def acquire(self) -> None:
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = json.loads(os.pread(fd, 4096, 0) or b"{}")
            except ValueError:
                holder = {}
            os.close(fd)
            pid = holder.get("pid", "?") if isinstance(holder, dict) else "?"
            raise CityGeoError(f"{self.index}: another `citygeo index` (pid {pid}) is building this index now; wait "
                               "for it to finish, or stop it and rerun to resume") from None
        except OSError:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}).encode(),
                  0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            import fcntl

            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> BuildLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def clean_failed(out: Path, before: list[str] | None, exc: BaseException) -> None:
    """After a failed build (not an interruption) remove what it created in ``out``: the whole folder when it
    made it (``before`` None), everything inside when the folder was empty; an earlier build's folder stays."""
    if isinstance(exc, KeyboardInterrupt) or not out.is_dir():
        return
    if before is None:
        shutil.rmtree(out, ignore_errors=True)
    elif not before or before == [".citygeo.json"]:
        for entry in os.listdir(out):
            p = out / entry
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
