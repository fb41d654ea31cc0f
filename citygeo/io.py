"""Atomic file and folder writes, JSON and hashes: the one place citygeo, render, learn and pipeline write files.

Every output is written to a temporary sibling (``.<name>.<random>.tmp`` in the same folder, so the final
rename is atomic) and renamed onto its name only when complete: a crash, an error or Ctrl-C leaves the old
file or nothing, never a half-written file under the final name, and the temporary file is removed.
Files get the mode ``open`` would give them (``0o666`` less the umask), not ``mkstemp``'s private 0600;
folders ``0o777`` less the umask.

``atomic_file`` (an open file object), ``atomic_path`` (a temporary name, for writers that take a file
name: ``torch.save``, ``to_parquet``), ``write_json``, ``write_text``, ``write_figure``, ``atomic_dir``
(a whole folder), ``replace`` (rename a finished file or folder into place), ``read_json``, ``sha256``.

**The output rule** (every command that writes calls it before it writes anything; docs/reliability.md):
a command writes a new path, or replaces a folder only when the folder carries citygeo's marker
(:data:`MARKER`, ``.citygeo.json``: ``{"format": "citygeo-output", "kind", "what", "version", "citygeo",
"holds"}``) of the same kind and holds nothing the marker does not list (``holds``: names or ``fnmatch``
patterns); a file only when it is an output of that kind (its :func:`signature` inside). Never inside or
onto an input of the same command, never onto ``/``, the home folder or a folder holding an input. Symlinks
are resolved first (the link stays, its target is written). Outputs made before markers existed are
recognised by their manifest (each :class:`OutputKind`'s ``legacy``). A refusal is one :class:`CityGeoError`
naming the folder and what is in the way, raised before anything is created.

``check_output_dir`` (check only), ``output_dir`` (check, then build the folder whole: :func:`atomic_dir`
with the marker), ``claim_dir`` (check, then create the folder with its marker, for outputs written piece
by piece), ``check_output_file`` (a file output), ``read_marker``.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache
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


FIGURE_METADATA_KEY = {"png": "Software", "pdf": "Creator", "svg": "Creator"}
"""Where :func:`write_figure` puts its signature (``citygeo-output:<kind>``) in each format's metadata."""


def signature(kind: str) -> str:
    """The text citygeo writes into a file of output kind ``kind`` (a figure's metadata, a table's schema)."""
    return f"citygeo-output:{kind}"


def write_figure(fig: Any, path: str | Path, *, kind: str = "figure", **kwargs: Any) -> None:
    """``fig.savefig`` atomically; the format is the file name's suffix unless ``format`` is given. The file's
    metadata carries :func:`signature` of ``kind`` (so a rerun may replace it, and nothing else)."""
    path = Path(path)
    kwargs.setdefault("format", path.suffix.lstrip(".").lower() or "png")
    key = FIGURE_METADATA_KEY.get(str(kwargs["format"]).lower())
    if key is not None:
        kwargs["metadata"] = {key: signature(kind), **(kwargs.get("metadata") or {})}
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


def json_digest(obj: Any, length: int = 8) -> str:
    """A short hex SHA-256 of ``obj`` as sorted JSON: the name of an output made from these settings."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:length]


def sha256(path: str | Path) -> str:
    """The SHA-256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# -- the output rule ---------------------------------------------------------------------------------------

MARKER = ".citygeo.json"
MARKER_FORMAT = "citygeo-output"
MARKER_VERSION = 1
SHOWN = 4
"""Entries named in a refusal (the count says how many more)."""
HEAD_BYTES = 1 << 20
TAIL_BYTES = 64 << 10
"""Where :func:`has_signature` looks: the first MiB and the last 64 KiB of a file (figure metadata, a GLB's
JSON chunk, a CityJSON document's first keys, a PDF's info dictionary)."""


@dataclass(frozen=True)
class OutputKind:
    """A kind of output folder: ``name`` (the marker's ``kind``), ``what`` (for messages: "an AOI bundle"),
    ``holds`` (the entries its folders hold: names or fnmatch patterns) and ``legacy`` (does a folder without
    a marker hold an output of this kind made before markers existed? Read its manifest)."""

    name: str
    what: str
    holds: tuple[str, ...]
    legacy: Callable[[Path], bool] | None = None


@dataclass(frozen=True)
class FileKind:
    """A kind of output file: ``name``, ``what`` and ``recognise`` (is this existing file one of ours?); by
    default: the file holds :func:`signature` of ``name``."""

    name: str
    what: str
    recognise: Callable[[Path], bool] | None = None

    def ours(self, path: Path) -> bool:
        return (self.recognise or (lambda p: has_signature(p, self.name)))(path)


@cache
def _citygeo_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("citygeo")
    except PackageNotFoundError:  # a source tree
        return "dev"


def has_signature(path: str | Path, kind: str) -> bool:
    """Whether the file holds :func:`signature` of ``kind`` in its first MiB or last 64 KiB (gzip: of its
    decompressed start)."""
    import gzip

    sig = signature(kind).encode()
    try:
        with open(path, "rb") as f:
            head = f.read(HEAD_BYTES)
            if head[:2] == b"\x1f\x8b":
                with gzip.open(path, "rb") as g:
                    return sig in g.read(HEAD_BYTES)
            if sig in head:
                return True
            size = f.seek(0, os.SEEK_END)
            f.seek(max(0, size - TAIL_BYTES))
            return sig in f.read(TAIL_BYTES)
    except (OSError, EOFError):
        return False


def read_marker(folder: str | Path) -> dict[str, Any] | None:
    """The folder's marker (None when it has none, or one that is not a citygeo marker)."""
    doc = read_json(Path(folder) / MARKER, missing_ok=True)
    if not isinstance(doc, dict) or doc.get("format") != MARKER_FORMAT or not isinstance(doc.get("kind"), str) \
            or not isinstance(doc.get("holds"), list) or not all(isinstance(h, str) for h in doc["holds"]):
        return None
    return doc


def write_marker(folder: str | Path, kind: OutputKind, holds: Iterable[str] | None = None) -> None:
    """Write the marker of a ``kind`` output into ``folder`` (``holds``: default the kind's patterns)."""
    write_json(Path(folder) / MARKER, {
        "format": MARKER_FORMAT, "kind": kind.name, "what": kind.what, "version": MARKER_VERSION,
        "citygeo": _citygeo_version(), "holds": sorted(set(holds if holds is not None else kind.holds))})


def add_to_marker(folder: str | Path, names: Iterable[str]) -> None:
    """List ``names`` (entries citygeo just wrote into a finished output folder: a GeoPackage copy, a figure)
    in the folder's marker, so a later run may replace them; a folder without a marker is left as it is."""
    marker = read_marker(folder)
    if marker is None:
        return
    write_json(Path(folder) / MARKER, {**marker, "holds": sorted({*marker["holds"], *names})})


def _listing(names: list[str]) -> str:
    more = f" and {len(names) - SHOWN} more" if len(names) > SHOWN else ""
    return ", ".join(names[:SHOWN]) + more


def _own_entry(name: str, holds: Iterable[str]) -> bool:
    """A listed entry, or a temporary file or folder citygeo leaves beside one (``.x.abc.tmp``,
    ``.x.partial-abc``, ``.x.old-123``)."""
    base = name
    if name.startswith("."):
        for sep in (".partial-", ".old-"):
            if sep in name[1:]:
                base = name[1:name.index(sep, 1)]
                break
        else:
            if name.endswith(".tmp") and name.count(".") >= 3:
                base = name[1:].rsplit(".", 2)[0]
    return any(fnmatch.fnmatchcase(n, h) for h in holds for n in {name, base})


def _resolve(out: str | Path) -> Path:
    """``out`` with every symlink resolved; a dangling link is refused (its target would be created where
    the user may not expect)."""
    given = Path(out).expanduser()
    try:
        if given.is_symlink() and not given.exists():
            raise CityGeoError(f"{given}: a symbolic link to {os.readlink(given)}, which does not exist; give "
                               "the target itself")
        return given.resolve()
    except (OSError, RuntimeError, ValueError) as exc:  # a loop of links, a NUL byte: no place to write
        raise CityGeoError(f"{given}: cannot resolve the path ({exc})") from None


Inputs = Iterable[str | Path | None] | Mapping[str, str | Path | None]
"""A command's inputs: paths, or paths by what they are (``{"the input dataset": path}``, for the messages)."""


def _check_place(given: Path, target: Path, inputs: Inputs) -> None:
    """Refuse ``/``, the home folder (and folders above it), an input, a folder inside an input or holding one."""
    shown = str(given) if Path(os.path.abspath(given)) == target else f"{given} (-> {target})"
    if target == Path(target.anchor):
        raise CityGeoError(f"{shown}: refusing to write to the root folder; give a new folder")
    try:
        homes = [Path.home().resolve()]
    except (RuntimeError, KeyError, OSError):  # no home folder known: nothing to protect there
        homes = []
    for home in homes:
        if target == home or target in home.parents:
            raise CityGeoError(f"{shown}: refusing to write to the home folder {home}; give a new folder inside it")
    pairs = inputs.items() if isinstance(inputs, Mapping) else ((None, i) for i in inputs)
    for label, inp in pairs:
        if inp is None:
            continue
        src = _resolve(inp)
        if target == src:
            raise CityGeoError(f"{shown}: is {label or 'an input of this command'}; write to another path")
        if src.is_relative_to(target):
            raise CityGeoError(f"{shown}: holds the input {inp}; write to a folder that does not hold the inputs")
        if target.is_relative_to(src):
            raise CityGeoError(f"{shown}: lies inside the input {inp}; write outside the inputs")


def check_output_dir(out: str | Path, kind: OutputKind, inputs: Inputs = (), *,
                     replace: bool = True) -> Path:
    """Refuse (:class:`CityGeoError`) unless ``out`` may be written as a ``kind`` output folder; returns it
    resolved. Creates nothing.

    ``replace``: the folder will be replaced whole, so it must hold nothing its marker does not list; without
    it (outputs written piece by piece, which touch only their own entries) a folder of the kind is enough.
    """
    given = Path(out).expanduser()
    target = _resolve(given)
    _check_place(given, target, inputs)
    if not target.exists():
        return target
    if not target.is_dir():
        raise CityGeoError(f"{given}: exists and is not a folder; {kind.what} is a folder: give a new path")
    try:
        entries = sorted(e for e in os.listdir(target) if e != MARKER)
    except OSError as exc:
        raise CityGeoError(f"{given}: cannot read the folder ({exc.strerror or exc})") from exc
    marker = read_marker(target)
    if marker is None and (target / MARKER).exists():
        raise CityGeoError(f"{given}: its {MARKER} is not a citygeo marker; choose another folder")
    if marker is None and not entries:
        return target  # an empty folder: nothing in it to lose
    if marker is not None:
        if marker["kind"] != kind.name:
            raise CityGeoError(f"{given}: holds {marker.get('what') or marker['kind']}, not {kind.what}; "
                               "choose another folder")
        holds: Iterable[str] = marker["holds"]
    elif kind.legacy is not None and _legacy(kind, target):
        holds = kind.holds
    else:
        raise CityGeoError(f"{given}: a non-empty folder that is not {kind.what} (it holds {_listing(entries)}); "
                           "write to a new or empty folder (one an older citygeo made: remove it first)")
    if replace:
        foreign = [e for e in entries if not _own_entry(e, holds)]
        if foreign:
            raise CityGeoError(f"{given}: {kind.what} that also holds {_listing(foreign)}, which citygeo did not "
                               "write and replacing the folder would delete; move them out or write elsewhere")
    return target


def _legacy(kind: OutputKind, folder: Path) -> bool:
    try:
        return bool(kind.legacy(folder))  # type: ignore[misc]
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return False


@contextmanager
def output_dir(out: str | Path, kind: OutputKind, inputs: Inputs = ()) -> Iterator[Path]:
    """:func:`check_output_dir`, then the folder built whole in a temporary sibling (:func:`atomic_dir`),
    its marker listing what it holds, and moved onto the (resolved) target when the block succeeds."""
    target = check_output_dir(out, kind, inputs, replace=True)
    with atomic_dir(target) as tmp:
        yield tmp
        write_marker(tmp, kind, os.listdir(tmp))


def claim_dir(out: str | Path, kind: OutputKind, inputs: Inputs = ()) -> Path:
    """:func:`check_output_dir` (not replacing), then the folder created with a marker of ``kind`` unless it
    has one; returns the resolved folder. For outputs written piece by piece (render, train, study)."""
    target = check_output_dir(out, kind, inputs, replace=False)
    try:
        target.mkdir(parents=True, exist_ok=True)
        marker = read_marker(target)
        if marker is None or not set(kind.holds) <= set(marker["holds"]):  # what this kind may write now
            write_marker(target, kind, [*kind.holds, *(marker or {}).get("holds", [])])
    except OSError as exc:
        raise CityGeoError(f"{out}: cannot write there ({exc.strerror or exc})") from exc
    return target


def check_output_file(out: str | Path, kind: FileKind, inputs: Inputs = ()) -> Path:
    """Refuse unless ``out`` may be written as a ``kind`` file: a new path, or a file of that kind (its
    signature inside); returns it resolved (write there: a symlink stays a link). Creates nothing."""
    given = Path(out).expanduser()
    target = _resolve(given)
    _check_place(given, target, inputs)
    if target.is_dir():
        raise CityGeoError(f"{given}: is a folder; give the name of the {kind.what} file to write")
    if target.exists() and not kind.ours(target):
        raise CityGeoError(f"{given}: exists and is not {kind.what} citygeo wrote; remove it or choose another name")
    return target
