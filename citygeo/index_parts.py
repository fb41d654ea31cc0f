"""The parts of a localization index, tied together: what ``index.json`` records of each, and the checks.

A **part** is a file or a folder inside the index (a relative path: ``tiles``, ``descriptor/model.pt``,
``database/descriptors.npy``, ...). The build records each in ``index.json`` under ``parts`` (a list, one
entry per part, :func:`describe_part`)::

    {"path": "database/descriptors.npy", "kind": "file", "index": "<the index id>", "bytes": 148608,
     "files": 1, "sha256": "<hex>", "shape": [290, 128], "dtype": "float32", "finite": true}

* ``kind``: ``file`` or ``folder``; ``files``: how many files it holds (1 for a file); ``bytes``: their sizes;
* ``sha256``: the content digest: a file's own SHA-256 (what ``sha256sum`` prints); a folder's is the SHA-256
  of the lines ``<relative path>\\0<file sha256>\\n`` of its files in sorted order (citygeo's temporary files
  left beside them are not part of it);
* ``index``: the ``id`` of the index the part was built for;
* where the format says: ``shape`` and ``dtype`` (a ``.npy`` array, read from its header), ``rows`` and
  ``columns`` (a ``.parquet`` table, from its footer), ``finite`` (every float in it is finite);
* anything else a stage adds (``describe_part(..., tiles=2)``).

``index.json`` itself carries ``digest``, the SHA-256 of its other fields as sorted JSON (:func:`seal`): an
edited or swapped ``index.json`` is refused like a changed part.

Nothing here knows a part by name: a stage that adds a part (skylines, a photo descriptor) records it with
:func:`describe_part` and the checks follow. :data:`REQUIRED_PARTS` are those the localizer cannot work
without; ``index.json`` must list them.

Checks (:func:`check_parts`): the **open** level (every time an index is opened) checks that each part
exists, holds the recorded number of files and bytes, has the recorded shape, dtype, rows and columns,
belongs to this index (its ``index`` is the index's ``id``), that arrays recorded finite still are, and
digests every part under :data:`OPEN_DIGEST_BYTES`; the **full** level (``citygeo check INDEX``) digests
every part. Each problem is one line naming the part.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.io import sha256

OPEN_DIGEST_BYTES = 64 << 20
"""Parts smaller than this are digested every time the index is opened; ``citygeo check`` digests all."""
REQUIRED_PARTS = ("tiles", "descriptor/model.pt", "database/descriptors.npy", "database/views.parquet")
"""The parts the localizer reads; an index whose ``index.json`` does not record them is refused."""
FINITE_BLOCK = 1 << 22
"""Values checked for finiteness at a time (a memory-mapped array is never read whole)."""


def _is_temporary(name: str) -> bool:
    """citygeo's own temporaries (``.x.abc.tmp``, ``.x.partial-abc``, ``.x.old-1``): never part of a part."""
    return name.startswith(".") and (name.endswith(".tmp") or ".partial-" in name or ".old-" in name)


def part_files(path: Path) -> list[str]:
    """The files of a part, relative to it, sorted (a file part: ``[""]``)."""
    if path.is_file():
        return [""]
    out = []
    for dirpath, dirnames, filenames in os.walk(path):
        dirnames[:] = sorted(d for d in dirnames if not _is_temporary(d))
        rel = os.path.relpath(dirpath, path)
        for f in filenames:
            if not _is_temporary(f):
                out.append(f if rel == "." else f"{rel}/{f}")
    return sorted(out)


def part_bytes(path: Path, files: list[str] | None = None) -> int:
    """The bytes of a part's files."""
    files = part_files(path) if files is None else files
    return int(sum((path / f if f else path).stat().st_size for f in files))


def part_digest(path: Path, files: list[str] | None = None) -> str:
    """The content digest of a part (see the module doc), reusing :func:`citygeo.io.sha256` per file."""
    files = part_files(path) if files is None else files
    if files == [""]:
        return sha256(path)
    h = hashlib.sha256()
    for f in files:
        h.update(f"{f}\0{sha256(path / f)}\n".encode())
    return h.hexdigest()


def _npy_header(path: Path) -> tuple[list[int], str]:
    """(shape, dtype) from a ``.npy`` header; ValueError when it is none."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read(f)
    if dtype.hasobject:
        raise ValueError("an array of Python objects")
    return [int(v) for v in shape], str(dtype)


def _parquet_footer(path: Path) -> tuple[int, list[str]]:
    import pyarrow.parquet as pq

    f = pq.ParquetFile(path)
    return int(f.metadata.num_rows), [str(n) for n in f.schema_arrow.names]


def _npy_finite(path: Path) -> bool:
    a = np.load(path, mmap_mode="r", allow_pickle=False)
    if a.dtype.kind not in "fc":
        return True
    flat = a.reshape(-1)
    return all(bool(np.isfinite(flat[i:i + FINITE_BLOCK]).all()) for i in range(0, len(flat), FINITE_BLOCK))


def _parquet_finite(path: Path) -> bool:
    import pyarrow.parquet as pq

    t = pq.read_table(path)
    for col in t.columns:
        if col.type.num_fields == 0 and str(col.type).startswith(("float", "double", "halffloat")):
            a = col.to_numpy(zero_copy_only=False)
            if not np.isfinite(a).all():
                return False
    return True


def table_facts(path: Path) -> dict[str, Any]:
    """What a part's format tells of it: ``shape``, ``dtype`` (``.npy``), ``rows``, ``columns`` (``.parquet``),
    and ``finite``; empty for other formats and folders."""
    if not path.is_file():
        return {}
    if path.suffix == ".npy":
        shape, dtype = _npy_header(path)
        return {"shape": shape, "dtype": dtype, "finite": _npy_finite(path)}
    if path.suffix == ".parquet":
        rows, columns = _parquet_footer(path)
        return {"rows": rows, "columns": columns, "finite": _parquet_finite(path)}
    return {}


def describe_part(root: str | Path, rel: str, index_id: str | None = None, **extra: Any) -> dict[str, Any]:
    """The ``parts`` entry of the part ``rel`` of the index ``root`` as it is now (see the module doc)."""
    path = Path(root) / rel
    files = part_files(path)
    rec: dict[str, Any] = {"path": rel, "kind": "file" if path.is_file() else "folder",
                           "bytes": part_bytes(path, files), "files": len(files), "sha256": part_digest(path, files),
                           **table_facts(path), **extra}
    if index_id is not None:
        rec["index"] = index_id
    return rec


def describe_parts(root: str | Path, *rels: str) -> list[dict[str, Any]]:
    """:func:`describe_part` of each existing part of ``rels`` (a stage's hook: ``parts=describe_parts(...)``)."""
    return [describe_part(root, r) for r in rels if (Path(root) / r).exists()]


def stamp_parts(parts: list[dict[str, Any]], index_id: str) -> list[dict[str, Any]]:
    """The entries with the index's ``id`` (the build knows it once every stage has run), sorted by path."""
    return sorted(({**p, "index": index_id} for p in parts), key=lambda p: p["path"])


def _safe_rel(rel: Any) -> bool:
    if not isinstance(rel, str) or not rel or "\0" in rel or rel.startswith(("/", "\\")):
        return False
    return ".." not in Path(rel).parts and not Path(rel).is_absolute()


def check_part(root: Path, rec: Any, index_id: str, *, digest: bool | None = None) -> str | None:
    """The problem of one recorded part, or None when it is whole. ``digest``: None digests it when smaller
    than :data:`OPEN_DIGEST_BYTES`, True always, False never."""
    if not isinstance(rec, dict) or not _safe_rel(rec.get("path")):
        return f"a parts entry that is not a part of the index ({str(rec)[:80]})"
    rel = rec["path"]
    path = root / rel
    if rec.get("index") != index_id:
        return f"{rel}: belongs to the index {rec.get('index')!r}, not to this one ({index_id!r})"
    if not path.exists():
        return f"{rel}: missing"
    kind = "file" if path.is_file() else "folder"
    if kind != rec.get("kind"):
        return f"{rel}: a {kind}, index.json recorded a {rec.get('kind')}"
    try:
        files = part_files(path)
        size = part_bytes(path, files)
        if len(files) != rec.get("files"):
            return f"{rel}: holds {len(files)} files, index.json recorded {rec.get('files')}"
        if size != rec.get("bytes"):
            return f"{rel}: {size} bytes, index.json recorded {rec.get('bytes')} (truncated or changed since the build)"
        for key, value in _facts_to_check(path, rec).items():
            if key == "finite" and not value:
                return f"{rel}: holds values that are not finite (NaN or infinite), index.json recorded them finite"
            if value != rec.get(key):
                return f"{rel}: {key} {value}, index.json recorded {rec.get(key)}"
        if (digest or (digest is None and size < OPEN_DIGEST_BYTES)) and part_digest(path, files) != rec.get("sha256"):
            return f"{rel}: its content changed since the build (sha256 differs from index.json's)"
    except (OSError, ValueError, EOFError) as exc:
        text = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        return f"{rel}: unreadable ({text})"
    except Exception as exc:  # noqa: BLE001 - pyarrow's ArrowInvalid, numpy's format errors: a damaged file
        return f"{rel}: damaged ({type(exc).__name__}: {str(exc)[:100]})"
    return None


def _facts_to_check(path: Path, rec: dict[str, Any]) -> dict[str, Any]:
    """The recorded format facts of a part, read again (only those the entry records)."""
    if not path.is_file() or not any(k in rec for k in ("shape", "dtype", "rows", "columns", "finite")):
        return {}
    if path.suffix == ".npy":
        shape, dtype = _npy_header(path)
        out: dict[str, Any] = {"shape": shape, "dtype": dtype}
        if rec.get("finite"):
            out["finite"] = _npy_finite(path)
        return {k: v for k, v in out.items() if k in rec}
    if path.suffix == ".parquet":
        rows, columns = _parquet_footer(path)
        out = {"rows": rows, "columns": columns}
        if rec.get("finite"):
            out["finite"] = _parquet_finite(path)
        return {k: v for k, v in out.items() if k in rec}
    return {}


def check_parts(root: str | Path, meta: dict[str, Any], *, full: bool = False,
                required: tuple[str, ...] = REQUIRED_PARTS) -> list[str]:
    """The problems of the index's parts, one line each (empty when whole): the open level, or ``full``
    (every part digested)."""
    root = Path(root)
    parts = meta.get("parts")
    if not isinstance(parts, list):
        return ["index.json records no parts (an index built before citygeo checked its parts); build it again"]
    index_id = str(meta.get("id"))
    problems = []
    seen = set()
    for rec in parts:
        problem = check_part(root, rec, index_id, digest=True if full else None)
        if isinstance(rec, dict) and isinstance(rec.get("path"), str):
            if rec["path"] in seen:
                problem = problem or f"{rec['path']}: recorded twice in index.json"
            seen.add(rec["path"])
        if problem:
            problems.append(problem)
    problems += [f"{rel}: not recorded in index.json's parts" for rel in required if rel not in seen]
    return problems


SEAL = "digest"
"""The field of ``index.json`` that holds the SHA-256 of the rest of it (:func:`seal`)."""


def meta_digest(meta: dict[str, Any]) -> str:
    """The SHA-256 of ``index.json``'s fields as sorted JSON, less :data:`SEAL` and the reader's ``root``."""
    import json

    body = {k: v for k, v in meta.items() if k not in (SEAL, "root")}
    return hashlib.sha256(json.dumps(body, sort_keys=True, allow_nan=True).encode()).hexdigest()


def seal(meta: dict[str, Any]) -> dict[str, Any]:
    """``meta`` with its :data:`SEAL` set: any later change of ``index.json`` (a threshold edited, another index's
    file copied over) is refused at open."""
    return {**meta, SEAL: meta_digest(meta)}


def seal_problem(meta: dict[str, Any]) -> str | None:
    """The problem of an ``index.json`` whose seal does not match its fields (None when it does)."""
    if meta.get(SEAL) != meta_digest(meta):
        return "index.json: changed since the build (its digest does not match its fields)"
    return None


def part(meta: dict[str, Any], rel: str) -> dict[str, Any]:
    """The ``parts`` entry of ``rel`` (empty when not recorded)."""
    return next((p for p in meta.get("parts") or [] if isinstance(p, dict) and p.get("path") == rel), {})


__all__ = ["OPEN_DIGEST_BYTES", "REQUIRED_PARTS", "SEAL", "check_part", "check_parts", "describe_part",
           "describe_parts", "meta_digest", "part", "part_digest", "part_files", "seal", "seal_problem", "stamp_parts",
           "table_facts"]
