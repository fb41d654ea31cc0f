"""Strict settings tables: a key nobody reads is an error that names it and the closest valid key."""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Mapping
from typing import Any

from citygeo.errors import CityGeoError


def closest(key: str, valid: Iterable[str]) -> str | None:
    """The valid key most like ``key`` (difflib ratio at least 0.6), or None."""
    found = difflib.get_close_matches(key, sorted(valid), n=1, cutoff=0.6)
    return found[0] if found else None


def unknown_key_message(key: str, valid: Iterable[str], where: str) -> str:
    """``unknown key 'epochz' in [train]; did you mean 'epochs'? (valid: ...)``."""
    valid = sorted(valid)
    near = closest(key, valid)
    hint = f"; did you mean {near!r}?" if near else ""
    return f"unknown key {key!r} in {where}{hint} (valid: {', '.join(valid)})"


def check_keys(table: Mapping[str, Any], valid: Iterable[str], where: str) -> None:
    """Raise :class:`CityGeoError` for the first key of ``table`` (in file order) not in ``valid``."""
    valid = set(valid)
    for key in table:
        if key not in valid:
            raise CityGeoError(unknown_key_message(str(key), valid, where))
