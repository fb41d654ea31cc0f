"""Data-only files checked field by field: checkpoints, run configs, exported models.

A checkpoint (``.pt``), a run's ``config.json`` and an export folder may come from anywhere: copied from
another machine, edited by hand, damaged on disk or crafted. Each reader checks every field it will use
(keys, types, ranges, tensor shapes) before using it, and a file that fails is **one** :class:`CityGeoError`
naming the file and every bad field, never a ``KeyError``, ``RuntimeError`` or a traceback from torch or
safetensors later on.

* :func:`check_checkpoint` (``learn.checkpoint.load_checkpoint_file`` calls it), :func:`check_run_config`
  (``learn.runs.read_config``), :func:`check_export_config` and :func:`read_safetensors` (``learn.export``:
  the header parsed and bounded before the weights are read, the SHA-256 of ``config.json`` checked, the
  weights file inside the export folder);
* :func:`load_weights`: a state dict into a model, every key and shape compared first; :func:`require`: the
  fields a reader needs (a checkpoint of an early version names no channels).
"""

from __future__ import annotations

import json
import math
import re
import struct
from pathlib import Path
from typing import Any

from citygeo.errors import CityGeoError
from citygeo.io import sha256
from learn.labels import ORIENTATIONS
from render.store import CHANNELS

TASKS = ("A", "B", "C")
"""The paper's tasks (a run's ``task``); :mod:`learn.runs` re-exports them."""
MAX_CONFIG_BYTES = 16 << 20
"""Largest run or export config.json read (a real one is a few KiB)."""
MAX_HEADER_BYTES = 100 << 20
"""Largest safetensors header (safetensors' own limit)."""
DTYPE_BYTES = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1, "U8": 1,
               "BOOL": 1}
SHOWN = 6


class Problems:
    """The bad fields of one file, raised together as one error."""

    def __init__(self, where: str, what: str) -> None:
        self.where, self.what, self.items = where, what, []  # type: ignore[var-annotated]

    def add(self, key: str, problem: str) -> None:
        self.items.append(f"{key}: {problem}")

    def raise_any(self) -> None:
        if self.items:
            more = f"; and {len(self.items) - SHOWN} more" if len(self.items) > SHOWN else ""
            raise CityGeoError(f"{self.where}: {self.what} ({'; '.join(self.items[:SHOWN])}{more})")


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _is_int(v: Any, lo: int = 0) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= lo


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _pair(v: Any, positive: bool) -> bool:
    return isinstance(v, list | tuple) and len(v) == 2 and all(_is_num(x) and (x > 0 or not positive) for x in v)


def _channels(p: Problems, key: str, v: Any) -> None:
    if not (isinstance(v, list | tuple) and v and all(isinstance(c, str) and c in CHANNELS for c in v)
            and len(set(v)) == len(v)):
        p.add(key, f"not a list of distinct lean image types ({', '.join(CHANNELS)}), got {_short(v)}")


def _image_hw(p: Problems, key: str, v: Any) -> None:
    if not (isinstance(v, list | tuple) and len(v) == 2 and all(_is_int(x, 1) and x <= 1 << 16 for x in v)):
        p.add(key, f"not two whole numbers of pixels (height, width), got {_short(v)}")


def _aoi(p: Problems, key: str, v: Any) -> None:
    if not (isinstance(v, dict) and _pair(v.get("origin"), False) and _pair(v.get("size"), True)):
        p.add(key, f"not an AOI frame with origin [x, y] and a positive size [w, h], got {_short(v)}")


def _arch(p: Problems, key: str, v: Any) -> None:
    from learn.models import parse_arch

    if not isinstance(v, str):
        p.add(key, f"not an architecture name, got {_short(v)}")
        return
    try:
        parse_arch(v)
    except CityGeoError as exc:
        p.add(key, str(exc))


def _choice(p: Problems, key: str, v: Any, options: tuple[str, ...]) -> None:
    if v not in options:
        p.add(key, f"not one of {', '.join(options)}, got {_short(v)}")


def check_checkpoint(ckpt: Any, path: str | Path) -> dict[str, Any]:
    """A checkpoint's dict (torch's restricted unpickler read it), checked field by field: model weights
    (tensors), architecture, input channels, orientation target, image size, AOI frame, task, epochs and
    history. Returns it (``orientation`` filled for checkpoints that name none)."""
    import torch

    p = Problems(str(path), "a damaged citygeo checkpoint")
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("model"), dict) or not isinstance(ckpt.get("arch"), str):
        raise CityGeoError(f"{path}: not a citygeo checkpoint (no model weights and architecture)")
    bad = [k for k, v in ckpt["model"].items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        raise CityGeoError(f"{path}: not a citygeo checkpoint (model entry {bad[0]!r} is not a tensor)")
    _arch(p, "arch", ckpt["arch"])
    if "channels" in ckpt:  # checkpoints of early versions name none: readers that need them ask (require)
        _channels(p, "channels", ckpt["channels"])
    ckpt.setdefault("orientation", "quaternion")
    _choice(p, "orientation", ckpt["orientation"], ORIENTATIONS)
    for key, check in (("image_hw", _image_hw), ("aoi", _aoi)):
        if key in ckpt:
            check(p, key, ckpt[key])
    if "task" in ckpt:
        _choice(p, "task", ckpt["task"], TASKS)
    for key in ("epoch", "best_epoch"):
        if ckpt.get(key) is not None and not _is_int(ckpt[key]):
            p.add(key, f"not a whole number of epochs, got {_short(ckpt[key])}")
    if ckpt.get("best_val") is not None and not (isinstance(ckpt["best_val"], int | float)
                                                   and not isinstance(ckpt["best_val"], bool)):
        p.add("best_val", f"not a number, got {_short(ckpt['best_val'])}")
    if "history" in ckpt and not (isinstance(ckpt["history"], list)
                                  and all(isinstance(r, dict) for r in ckpt["history"])):
        p.add("history", "not a list of epoch records")
    for key in ("config", "optimizer", "scheduler"):
        if ckpt.get(key) is not None and not isinstance(ckpt[key], dict):
            p.add(key, f"not a table, got a {type(ckpt[key]).__name__}")
    p.raise_any()
    return ckpt


def require(ckpt: dict[str, Any], keys: tuple[str, ...], path: str | Path) -> dict[str, Any]:
    """``ckpt`` when it holds every one of ``keys`` (checked by :func:`check_checkpoint`), else one error."""
    missing = [k for k in keys if k not in ckpt]
    if missing:
        raise CityGeoError(f"{path}: the checkpoint names no {', '.join(missing)} (it was not written by "
                           "`citygeo train`); use a run's best.pt or last.pt")
    return ckpt


def _read_config_json(path: Path, what: str) -> Any:
    try:
        size = path.stat().st_size
        if size > MAX_CONFIG_BYTES:
            raise CityGeoError(f"{path}: {size} bytes, too large for {what} (at most {MAX_CONFIG_BYTES >> 20} MiB)")
        return json.loads(path.read_bytes())
    except OSError as exc:
        raise CityGeoError(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    except (ValueError, RecursionError) as exc:
        raise CityGeoError(f"{path}: not valid JSON ({str(exc)[:120]})") from None


def check_run_config(cfg: Any, path: str | Path) -> dict[str, Any]:
    """A run's ``config.json`` (what ``citygeo train`` writes), checked field by field for what eval, map,
    export, retrieval and locate read."""
    p = Problems(str(path), "a damaged run config")
    if not isinstance(cfg, dict):
        raise CityGeoError(f"{path}: a damaged run config (a {type(cfg).__name__}, not a table of settings)")
    _choice(p, "task", cfg.get("task"), TASKS)
    _arch(p, "arch", cfg.get("arch"))
    _channels(p, "channels", cfg.get("channels"))
    _image_hw(p, "image_hw", cfg.get("image_hw"))
    _aoi(p, "aoi", cfg.get("aoi"))
    if cfg.get("select_resolved") is not None:
        _choice(p, "select_resolved", cfg["select_resolved"], ("best", "last"))
    if cfg.get("orientation") is not None:
        _choice(p, "orientation", cfg["orientation"], ORIENTATIONS)
    if cfg.get("stored_wh") is not None and not (isinstance(cfg["stored_wh"], list | tuple)
                                                 and len(cfg["stored_wh"]) == 2
                                                 and all(_is_int(x, 1) for x in cfg["stored_wh"])):
        p.add("stored_wh", f"not two whole numbers of pixels, got {_short(cfg['stored_wh'])}")
    for key in ("dataset", "dataset_abs", "aoi_dir", "input"):
        if cfg.get(key) is not None and not isinstance(cfg[key], str):
            p.add(key, f"not a text, got {_short(cfg[key])}")
    p.raise_any()
    return cfg


def read_run_config(path: str | Path) -> dict[str, Any]:
    """A run's ``config.json`` read (bounded) and checked (:func:`check_run_config`)."""
    path = Path(path)
    return check_run_config(_read_config_json(path, "a run config"), path)


_HEX64 = re.compile(r"^[0-9a-f]{64}$")


def check_export_config(cfg: Any, folder: Path) -> dict[str, Any]:
    """An export's ``config.json``, checked field by field; its ``weights`` must name a file inside the
    folder."""
    where = folder / "config.json"
    p = Problems(str(where), "not a usable citygeo export")
    if not isinstance(cfg, dict):
        raise CityGeoError(f"{where}: not a citygeo export (a {type(cfg).__name__}, not a table)")
    if cfg.get("format") != "citygeo-model":
        raise CityGeoError(f"{folder}: not a citygeo export (format {_short(cfg.get('format'))})")
    if cfg.get("version") != 1:
        p.add("version", f"this citygeo reads version 1, got {_short(cfg.get('version'))}")
    _arch(p, "arch", cfg.get("arch"))
    _channels(p, "channels", cfg.get("channels"))
    if not _is_int(cfg.get("in_channels"), 1) or (isinstance(cfg.get("channels"), list)
                                                  and cfg["in_channels"] != len(cfg["channels"])):
        p.add("in_channels", f"not the number of channels, got {_short(cfg.get('in_channels'))}")
    if cfg.get("outputs", 6) != 6:
        p.add("outputs", f"the network has 6 outputs, got {_short(cfg.get('outputs'))}")
    if cfg.get("image_hw") is not None:
        _image_hw(p, "image_hw", cfg["image_hw"])
    labels = cfg.get("labels")
    if not isinstance(labels, dict):
        p.add("labels", "not a table with the AOI frame and the orientation target")
    else:
        _aoi(p, "labels.aoi", labels.get("aoi"))
        _choice(p, "labels.orientation", labels.get("orientation", "quaternion"), ORIENTATIONS)
    if not (isinstance(cfg.get("sha256"), str) and _HEX64.match(cfg["sha256"])):
        p.add("sha256", f"not a SHA-256 hex digest, got {_short(cfg.get('sha256'))}")
    weights = cfg.get("weights", "model.safetensors")
    if not isinstance(weights, str) or not weights or "\x00" in weights:
        p.add("weights", f"not a file name, got {_short(weights)}")
    else:
        target = (folder / weights).resolve()
        if not target.is_relative_to(folder.resolve()) or target == folder.resolve():
            p.add("weights", f"{weights!r} lies outside the export folder")
        elif not target.is_file():
            p.add("weights", f"{weights!r}: no such file in the export folder")
    p.raise_any()
    return cfg


def read_export_config(folder: str | Path) -> dict[str, Any]:
    """An export folder's ``config.json`` read (bounded) and checked (:func:`check_export_config`)."""
    folder = Path(folder)
    if not (folder / "config.json").is_file():
        raise CityGeoError(f"{folder}: not a citygeo export (no config.json)")
    return check_export_config(_read_config_json(folder / "config.json", "an export config"), folder)


def read_safetensors(path: Path, expected_sha256: str) -> dict[str, Any]:
    """The tensors of a safetensors file, after its SHA-256 and its header are checked (length within the
    file, JSON, every tensor's dtype, shape and byte range); one error for anything else."""
    from safetensors.torch import load_file

    if sha256(path) != expected_sha256:
        raise CityGeoError(f"{path}: its SHA-256 differs from the one in config.json (the weights were changed "
                           "or damaged); export the run again")
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise CityGeoError(f"{path}: not a safetensors file ({size} bytes)")
        (n,) = struct.unpack("<Q", head)
        if n > min(MAX_HEADER_BYTES, size - 8):
            raise CityGeoError(f"{path}: not a safetensors file (a header of {n} bytes in a {size}-byte file)")
        try:
            header = json.loads(f.read(n))
        except (ValueError, RecursionError):
            raise CityGeoError(f"{path}: not a safetensors file (its header is not JSON)") from None
    data = size - 8 - n
    if not isinstance(header, dict):
        raise CityGeoError(f"{path}: not a safetensors file (its header is not a table)")
    for name, t in header.items():
        if name == "__metadata__":
            continue
        ok = (isinstance(t, dict) and t.get("dtype") in DTYPE_BYTES and isinstance(t.get("shape"), list)
              and all(_is_int(d) for d in t["shape"]) and isinstance(t.get("data_offsets"), list)
              and len(t["data_offsets"]) == 2 and all(_is_int(o) for o in t["data_offsets"]))
        if ok:
            lo, hi = t["data_offsets"]
            ok = lo <= hi <= data and hi - lo == math.prod(t["shape"]) * DTYPE_BYTES[t["dtype"]]
        if not ok:
            raise CityGeoError(f"{path}: a damaged safetensors file (tensor {_short(name)}: dtype, shape or byte "
                               "range do not fit the file)")
    try:
        return load_file(str(path))
    except Exception as exc:  # noqa: BLE001 - SafetensorError and friends: the file is not what it claims
        raise CityGeoError(f"{path}: not a readable safetensors file ({str(exc)[:120]})") from None


def load_weights(model: Any, state: dict[str, Any], where: str | Path) -> None:
    """``model.load_state_dict(state)`` after every key and shape is compared: a mismatch is one error
    naming the first differing tensors (a checkpoint of another architecture or input, or a damaged one)."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    extra = [k for k in state if k not in own]
    shapes = [f"{k} {tuple(state[k].shape)} (expected {tuple(v.shape)})" for k, v in own.items()
              if k in state and tuple(getattr(state[k], "shape", ())) != tuple(v.shape)]
    problems = []
    for what, items in (("missing", missing), ("unexpected", extra), ("wrong shape", shapes)):
        if items:
            more = f" and {len(items) - 2} more" if len(items) > 2 else ""
            problems.append(f"{len(items)} {what}: {', '.join(items[:2])}{more}")
    if problems:
        raise CityGeoError(f"{where}: its weights do not fit the architecture ({'; '.join(problems)})")
    try:
        model.load_state_dict(state)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise CityGeoError(f"{where}: its weights do not load ({str(exc).splitlines()[0][:160]})") from None
