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
