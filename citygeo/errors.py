"""Errors that end a command with one clear message instead of a traceback."""

from __future__ import annotations

from pathlib import Path


class CityGeoError(Exception):
    """A user-facing error: the CLI prints its message and exits with status 2."""


class SourceError(CityGeoError):
    """A city model file that cannot be read: names the file and the problem."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class CRSError(CityGeoError):
    """A missing or unknown coordinate reference system."""


def os_error_message(exc: OSError) -> str:
    """One line for an error of the operating system: the file (where known) and the reason."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    where = exc.filename if exc.filename is not None else None
    text = f"{where}: {reason}" if where is not None else reason
    if exc.filename2 is not None:
        text += f" (-> {exc.filename2})"
    return " ".join(str(text).split())  # one line whatever the library put in it
