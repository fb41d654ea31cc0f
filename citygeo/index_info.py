"""``citygeo info INDEX``: what a localization index holds (size on disk by part, settings, counts, retrieval).

An index is recognised by its output marker (``.citygeo.json`` of kind ``index``) or, for one made before
markers, by its ``index.json`` (format ``citygeo-index``). The sizes are measured on disk, not read from
``index.json``, so they say what is really there (``views`` appears only while the rendered views are kept).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from citygeo.errors import CityGeoError
from citygeo.index_meta import INDEX_FORMAT, INDEX_JSON
from citygeo.io import read_json, read_marker


def is_index(path: str | Path) -> bool:
    """Whether ``path`` is a folder holding a citygeo index (finished or not)."""
    p = Path(path)
    if not p.is_dir():
        return False
    marker = read_marker(p)
    if marker is not None:
        return marker.get("kind") == "index"
    meta = read_json(p / INDEX_JSON, missing_ok=True)
    return isinstance(meta, dict) and meta.get("format") == INDEX_FORMAT


def _bytes(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return int(sum(f.stat().st_size for f in path.rglob("*") if f.is_file()))


def index_info(path: str | Path) -> dict[str, Any]:
    """The index at ``path``: ``path``, ``complete``, ``size_bytes``, ``size_by_part`` (bytes of each top-level
    entry; files at the top together as ``files``), ``km2``, ``bytes_per_km2``, ``counts``, ``settings``,
    ``preset``, ``grid``, ``camera``, ``views`` (size, kept), ``database`` (dtype), ``retrieval``, ``crs``,
    ``extent``, ``build_seconds``, ``peak_memory_mb``, ``update`` (the last rebuild on a changed model)."""
    root = Path(path)
    if not is_index(root):
        raise CityGeoError(f"{root}: not a citygeo index (no index marker or {INDEX_JSON})")
    meta = read_json(root / INDEX_JSON, missing_ok=True) or {}
    if not isinstance(meta, dict) or meta.get("format") != INDEX_FORMAT:
        raise CityGeoError(f"{root / INDEX_JSON}: not a citygeo index's index.json")
    parts: dict[str, int] = {}
    for p in sorted(root.iterdir()):
        name = p.name if p.is_dir() else "files"
        parts[name] = parts.get(name, 0) + _bytes(p)
    total = int(sum(parts.values()))
    bb = (meta.get("extent") or {}).get("bbox")
    km2 = (bb[2] - bb[0]) * (bb[3] - bb[1]) / 1e6 if bb else None
    views = dict(meta.get("views") or {})
    views["kept"] = (root / "views" / "render.json").is_file()
    return {
        "path": str(root), "complete": bool(meta.get("complete")), "stage": meta.get("stage"),
        "size_bytes": total, "size_by_part": parts, "km2": round(km2, 4) if km2 else None,
        "bytes_per_km2": int(total / km2) if km2 else None,
        "counts": meta.get("counts"), "preset": meta.get("preset"), "settings": meta.get("settings"),
        "grid": meta.get("grid"), "camera": meta.get("camera"), "views": views,
        "database": meta.get("database") or {"dtype": "float32"}, "retrieval": meta.get("retrieval"),
        "crs": meta.get("crs"), "extent": bb, "build_seconds": meta.get("build_seconds"),
        "peak_memory_mb": meta.get("peak_memory_mb"), "update": meta.get("update"),
    }


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def format_index_info(info: dict[str, Any]) -> str:
    lines = [f"{info['path']}: citygeo index" + ("" if info["complete"] else f" (unfinished: {info['stage']})")]
    size = f"  size        {_mb(info['size_bytes'])}"
    if info["bytes_per_km2"]:
        size += f" ({_mb(info['bytes_per_km2'])} per km² over {info['km2']:g} km²)"
    lines.append(size)
    for name, n in sorted(info["size_by_part"].items(), key=lambda kv: -kv[1]):
        lines.append(f"    {name:<12}{_mb(n):>12}")
    c = info["counts"] or {}
    if c:
        lines.append("  counts      " + ", ".join(f"{k} {v}" for k, v in c.items()))
    g, cam, v = info["grid"] or {}, info["camera"] or {}, info["views"]
    if g:
        lines.append(f"  grid        {g.get('step')} m, yaw every {g.get('yaw_step')}°, pitch {g.get('pitch')}, "
                     f"height {g.get('camera_height')} m")
    if cam:
        lines.append(f"  camera      {cam.get('width')}x{cam.get('height')}, fov {cam.get('fov_deg')}°; views "
                     f"{v.get('width')}x{v.get('height')} ({'kept' if v.get('kept') else 'not kept'})")
    r = info["retrieval"] or {}
    if r:
        extra = ", ".join(f"{k} {r[k]}" for k in ("nlist", "nprobe", "pq_m") if r.get(k) is not None)
        lines.append(f"  retrieval   {r.get('backend')}" + (f" ({extra})" if extra else "")
                     + f"; descriptors stored as {info['database'].get('dtype')}")
    if info["preset"]:
        lines.append(f"  preset      {info['preset']}; built in {info['build_seconds']} s, peak memory "
                     f"{info['peak_memory_mb']} MB")
    s = info["settings"] or {}
    if s:
        lines.append("  settings    " + ", ".join(f"{k}={json.dumps(val)}" for k, val in s.items()))
    u = info["update"]
    if u:
        lines.append(f"  followed    its changed model: rebuilt {u['tiles_rebuilt']} of {u['tiles']} tiles")
    return "\n".join(lines)


def index_info_report(path: str | Path, as_json: bool = False) -> str:
    info = index_info(path)
    return json.dumps(info, indent=2) if as_json else format_index_info(info)
