"""Whether two rendered datasets are the same: every zarr chunk file byte for byte, and the pose tables.

Used for the in-process and ``--dask local:2`` index builds of docs/scale-out.md section 6:
``.venv/bin/python bench/views_equal.py INDEX_A/views INDEX_B/views`` prints one JSON object.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import pandas as pd


def main() -> None:
    a, b = Path(sys.argv[1]), Path(sys.argv[2])
    t0 = time.time()
    fa = sorted(p.relative_to(a) for p in (a / "images.zarr").rglob("*") if p.is_file())
    fb = sorted(p.relative_to(b) for p in (b / "images.zarr").rglob("*") if p.is_file())
    diff = [str(p) for p in fa if (b / p).is_file() and (a / p).read_bytes() != (b / p).read_bytes()]
    pa = pd.read_parquet(a / "poses.parquet").drop(columns=["geometry"], errors="ignore")
    pb = pd.read_parquet(b / "poses.parquet").drop(columns=["geometry"], errors="ignore")
    print(json.dumps({"files": len(fa), "same_file_names": fa == fb, "files_differing": len(diff),
                      "first_diffs": diff[:5], "poses_rows": len(pa), "poses_equal": bool(pa.equals(pb)),
                      "views": int((pa["view"] >= 0).sum()), "valid": int(pa["valid"].sum()),
                      "seconds": round(time.time() - t0, 1)}))


if __name__ == "__main__":
    main()
