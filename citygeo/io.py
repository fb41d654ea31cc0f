"""Atomic file and folder writes, JSON and hashes: the one place citygeo, render, learn and pipeline write files.

Every output is written to a temporary sibling (``.<name>.<random>.tmp`` in the same folder, so the final
rename is atomic) and renamed onto its name only when complete: a crash, an error or Ctrl-C leaves the old
file or nothing, never a half-written file under the final name, and the temporary file is removed.
Files get the mode ``open`` would give them (``0o666`` less the umask), not ``mkstemp``'s private 0600;
folders ``0o777`` less the umask.

``atomic_file`` (an open file object), ``atomic_path`` (a temporary name, for writers that take a file
name: ``torch.save``, ``to_parquet``), ``write_json``, ``write_text``, ``save_figure``, ``atomic_dir``
(a whole folder), ``replace`` (rename a finished file or folder into place), ``read_json``, ``sha256``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np

from citygeo.errors import CityGeoError


def umask() -> int:
    """The process umask (read without changing it for longer than two system calls)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """The mode ``open`` gives a new file: ``0o666`` less the umask."""
    return 0o666 & ~umask()


def _temp_name(path: Path) -> str:
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise CityGeoError(f"{path}: cannot write there ({exc.strerror or exc})") from exc
    os.close(fd)
    return tmp


@contextmanager
def atomic_path(path: str | Path, *, mode: int | None = None) -> Iterator[Path]:
    """A temporary file name beside ``path``; renamed onto ``path`` (with ``mode``, default
    :func:`file_mode`) when the block ends without error, removed otherwise."""
    path = Path(path)
    tmp = Path(_temp_name(path))
    try:
        yield tmp
        os.chmod(tmp, file_mode() if mode is None else mode)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextmanager
def atomic_file(path: str | Path, mode: str = "w", *, buffering: int = -1, file_mode: int | None = None,
                encoding: str | None = None) -> Iterator[IO[Any]]:
    """``open(path, mode)`` written atomically: the file appears under ``path`` only once the block succeeds."""
    with atomic_path(path, mode=file_mode) as tmp, open(tmp, mode, buffering=buffering, encoding=encoding) as f:
        yield f


def replace(src: str | Path, dst: str | Path) -> None:
    """Rename a finished file or folder onto ``dst`` (atomic on one file system; ``dst`` is replaced)."""
    os.replace(src, dst)


def json_default(o: Any) -> Any:
    """JSON for numpy scalars and arrays and paths."""
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON (numpy values and paths converted), atomically."""
    with atomic_file(path, encoding="utf-8") as f:
        json.dump(obj, f, indent=2, default=json_default)
        f.write("\n")


def write_text(path: str | Path, text: str) -> None:
    """Write a text file atomically (its folder is created if needed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path, encoding="utf-8") as f:
        f.write(text)


def save_figure(fig: Any, path: str | Path, **kwargs: Any) -> None:
    """``fig.savefig`` atomically; the format is the file name's suffix unless ``format`` is given."""
    path = Path(path)
    kwargs.setdefault("format", path.suffix.lstrip(".").lower() or "png")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, **kwargs)


@contextmanager
def atomic_dir(target: str | Path) -> Iterator[Path]:
    """Build a folder in a temporary sibling and move it to ``target`` only if the block succeeds.

    An existing ``target`` is replaced only at the very end; on any error (or Ctrl-C) the temporary
    folder is removed and ``target`` is left as it was.
    """
    target = Path(target)
    parent = target.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-", dir=parent))
        os.chmod(tmp, 0o777 & ~umask())
    except OSError as exc:
        raise CityGeoError(f"{target}: cannot write there ({exc.strerror or exc})") from exc
    try:
        yield tmp
        old = None
        if target.exists():
            old = parent / f".{target.name}.old-{os.getpid()}"
            os.replace(target, old)
        os.replace(tmp, target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def read_json(path: str | Path, *, missing_ok: bool = False) -> Any:
    """A JSON file; a clear :class:`CityGeoError` if it is unreadable (``None`` instead with ``missing_ok``,
    for "is this stage finished?" checks)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        if missing_ok:
            return None
        raise CityGeoError(f"{path}: unreadable ({exc})") from exc


def sha256(path: str | Path) -> str:
    """The SHA-256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
