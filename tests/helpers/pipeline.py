"""One tiny real pipeline, built once per test session: the reproducers' set-up of issue 21.

``citygeo render A -o D --size 40x30 --limit 96; citygeo train D -o R --task A --input edges+faces
--epochs 1; citygeo queries A -o q.parquet --n 8; citygeo render A --poses q.parquet -o Q --size 40x30``
on the session's Berlin AOI (:func:`helpers.bundles.berlin_bundle`, shared with the render tests; the issue's
set-up builds a 36 m one the same way), the run with one thread and no monitoring views, so that it takes
seconds. Tests never change these folders: one that damages or writes near them copies them first
(:func:`copy`).
"""

from __future__ import annotations

import shutil
from pathlib import Path
from types import SimpleNamespace

from helpers.bundles import berlin_bundle
from pipeline.cli import main as cli

_CACHE: dict[str, SimpleNamespace] = {}


def tiny_pipeline(tmp_path_factory: object) -> SimpleNamespace:
    """``root``, ``aoi``, ``dataset``, ``run``, ``poses`` and ``queries`` of the set-up above."""
    if "p" not in _CACHE:
        root = tmp_path_factory.mktemp("pipeline")  # type: ignore[attr-defined]
        a = berlin_bundle(tmp_path_factory)
        d, r, q, qd = (root / n for n in ("D", "R", "q.parquet", "Q"))
        for argv in (["render", a, "-o", d, "--size", "40x30", "--limit", "96", "-q"],
                     ["train", d, "-o", r, "--task", "A", "--input", "edges+faces", "--epochs", "1",
                      "--threads", "1", "--monitor-views", "0", "--batch-size", "32", "-q"],
                     ["queries", a, "-o", q, "--n", "8", "-q"],
                     ["render", a, "--poses", q, "-o", qd, "--size", "40x30", "-q"]):
            assert cli([str(x) for x in argv]) == 0, argv
        _CACHE["p"] = SimpleNamespace(root=root, aoi=a, dataset=d, run=r, poses=q, queries=qd)
    return _CACHE["p"]


def copy(src: Path, dst: Path) -> Path:
    """A copy of a shared folder (or file) to damage or write beside."""
    if Path(src).is_dir():
        shutil.copytree(src, dst, symlinks=True)
    else:
        shutil.copy2(src, dst)
    return dst


def tree_digest(root: Path) -> dict[str, str]:
    """Every path under ``root`` (relative) with what it is: a link's target, a file's SHA-256, or ``dir``."""
    import hashlib

    out: dict[str, str] = {}
    root = Path(root)
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_symlink():
            out[rel] = "link:" + str(p.readlink())
        elif p.is_dir():
            out[rel] = "dir"
        else:
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out
