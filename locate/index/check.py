"""``citygeo check INDEX``: is an index whole? Every part digested, every field of ``index.json`` checked.

Opening an index (:func:`citygeo.index_meta.read_index`) already checks counts, shapes, dtypes, ids and the
digests of the parts under 64 MB; ``check`` digests every part whatever its size, loads the descriptor
network (its weights finite), and reports every problem, one line each:

* whole: one status line with the parts, their bytes and how long the check took; exit 0;
* broken: one ``citygeo: error:`` line per broken part (``INDEX: database/views.parquet: ...``), exit 2;
* ``--json``: ``{"index", "whole", "parts", "bytes", "seconds", "problems"}`` on stdout (exit 2 when broken).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

from citygeo.cliargs import add_common_arguments
from citygeo.errors import CityGeoError
from citygeo.index_meta import AOI_JSON, agreement_problems, read_index_json, views_problems
from citygeo.index_parts import check_parts, seal_problem
from citygeo.index_schema import index_problems

logger = logging.getLogger("citygeo")


def check_index(path: str | Path) -> dict[str, Any]:
    """The full check of the index ``path`` (see the module doc): ``{"index", "whole", "parts", "bytes",
    "seconds", "problems"}``; a folder that is no index at all is a :class:`CityGeoError`."""
    t0 = time.perf_counter()
    root = Path(path)
    meta = read_index_json(root)
    problems: list[str] = []
    if meta.get("complete") is not True:
        problems.append("the build did not finish; rerun `citygeo index` with the same arguments to resume it")
    fields = index_problems(meta, complete=meta.get("complete") is True)
    problems += [f"index.json: {p}" for p in fields]
    parts = meta.get("parts") if isinstance(meta.get("parts"), list) else []
    if not fields:
        for t in meta["tiles"]:
            if not (root / t["path"] / AOI_JSON).is_file():
                problems.append(f"tile {t['name']}: missing ({t['path']})")
        broken = check_parts(root, meta, full=True)
        problems += broken + agreement_problems(meta)
        sealed = seal_problem(meta)
        problems += [sealed] if sealed else []
        if not problems:
            problems += views_problems(root, meta)
        if not any(p.startswith("descriptor/model.pt") for p in broken) and (root / "descriptor/model.pt").is_file():
            problems += _model_problems(root / "descriptor/model.pt")
    size = sum(int(p.get("bytes") or 0) for p in parts if isinstance(p, dict) and isinstance(p.get("bytes"), int))
    return {"index": str(root), "whole": not problems, "parts": len(parts), "bytes": size,
            "seconds": round(time.perf_counter() - t0, 3), "problems": problems}


def _model_problems(path: Path) -> list[str]:
    from learn.descriptor import load_descriptor

    try:
        load_descriptor(path)
    except CityGeoError as exc:
        return [f"descriptor/model.pt: {str(exc).removeprefix(str(path) + ': ')}"]
    return []


def add_check_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("index", type=Path, metavar="INDEX", help="the index folder (citygeo index) to check")
    add_common_arguments(p)


def run_check(args: argparse.Namespace) -> int:
    """``citygeo check INDEX`` (see the module doc)."""
    res = check_index(args.index)
    if getattr(args, "json", False):
        print(json.dumps(res))
    if res["whole"]:
        if not getattr(args, "json", False):
            logger.info(f"check {args.index}: whole: {res['parts']} parts, {res['bytes'] / 1e6:.1f} MB digested in "
                        f"{res['seconds']:.2f} s")
        return 0
    for problem in res["problems"]:
        print(f"citygeo: error: {args.index}: {problem}", file=sys.stderr)
    print(f"citygeo: error: {args.index}: broken ({len(res['problems'])} problems, checked in {res['seconds']:.2f} s); "
          "rebuild the index", file=sys.stderr)
    return 2
