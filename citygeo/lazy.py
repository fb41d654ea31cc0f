"""Lazy package exports: a package names its public functions in a table and imports their module on first use,
so ``import citygeo`` (and the CLI's start-up) stays fast however heavy the stages' dependencies are."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version
from typing import Any


def lazy_exports(package: str, table: dict[str, tuple[str, str]]
                 ) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: ``table`` maps an exported name to (module, attribute)."""

    def __getattr__(name: str) -> Any:
        if name not in table:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        module, attr = table[name]
        value = getattr(importlib.import_module(module), attr)
        globals_ = importlib.import_module(package).__dict__
        globals_[name] = value  # cached: the next lookup is a plain attribute
        return value

    def __dir__() -> list[str]:
        return sorted(set(importlib.import_module(package).__dict__) | set(table))

    return __getattr__, __dir__


def version(dist: str = "citygeo") -> str:
    """The installed distribution's version (``0+unknown`` when running from a tree that is not installed)."""
    try:
        return _version(dist)
    except PackageNotFoundError:
        return "0+unknown"


def __getattr__(name: str) -> Any:
    if name == "VERSION":  # computed on first use: importlib.metadata is not free
        return version()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
