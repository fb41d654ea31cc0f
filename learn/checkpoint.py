"""Checkpoints that hold data only: saved as plain types and tensors, loaded without running any code.

A ``.pt`` file is a pickle, and unpickling an arbitrary pickle runs whatever its ``__reduce__`` names. A
checkpoint passed to ``citygeo eval --checkpoint`` or ``citygeo train --init`` may come from anywhere, so it
is never trusted:

* :func:`save_checkpoint` writes only tensors, ``dict`` / ``list`` / ``tuple``, ``str``, ``int``, ``float``,
  ``bool`` and ``None`` (numpy scalars and arrays in the history are turned into plain numbers and lists;
  anything else is a bug and raises ``TypeError`` before a byte is written), atomically;
* :func:`load_checkpoint_file` reads with ``torch.load(..., weights_only=True)``: torch's restricted
  unpickler, which builds tensors and plain containers and refuses every other global. A file it refuses
  (a malicious pickle, another program's checkpoint, garbage) is one :class:`CityGeoError` naming the file.
  Checkpoints written before this module kept numpy float64 scalars in their history; numpy's scalar
  reconstructor and dtypes (data, no code) are allowed so that those still load. What it read is then
  checked field by field (:func:`learn.datafiles.check_checkpoint`: weights, architecture, channels, ...).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from citygeo.errors import CityGeoError
from citygeo.io import atomic_path


def plain(obj: Any, where: str = "checkpoint") -> Any:
    """``obj`` with numpy scalars / arrays as Python numbers / lists and Paths as strings; TypeError for
    any other type that is not a tensor or plain container (``where`` says which key held it)."""
    import torch

    if obj is None or type(obj) in (bool, int, float, str) or isinstance(obj, torch.Tensor):
        return obj
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return plain(obj.tolist(), where)
    for base in (bool, int, float, str):  # subclasses such as IntEnum: their plain value
        if isinstance(obj, base):
            return base(obj)
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, dict):
        return {plain(k, where): plain(v, f"{where}[{k!r}]") for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        items = [plain(v, f"{where}[{i}]") for i, v in enumerate(obj)]
        return items if isinstance(obj, list) else tuple(items)
    if isinstance(obj, torch.device | torch.dtype):
        return str(obj)
    raise TypeError(f"{where}: {type(obj).__name__} does not belong in a checkpoint (tensors and plain "
                    "Python values only)")


def save_checkpoint(obj: dict[str, Any], path: str | Path) -> None:
    """Write ``obj`` (made :func:`plain`) atomically: a temporary file in the same folder, then a rename.

    A full disk or an unwritable folder is a :class:`CityGeoError` naming the file; the old file (if
    any) is kept and no temporary file is left.
    """
    import torch

    path = Path(path)
    data = plain(obj)
    try:
        with atomic_path(path) as tmp:
            torch.save(data, tmp)
    except OSError as exc:
        raise CityGeoError(f"{path}: cannot write the checkpoint ({exc.strerror or exc}); the run folder keeps "
                           "the last epoch that was saved (free space, then rerun with --resume)") from exc


def _numpy_globals() -> list[Any]:
    """numpy's scalar reconstructor and dtype classes: enough for old checkpoints' float64 history."""
    out: list[Any] = []
    try:
        from numpy._core.multiarray import scalar  # numpy >= 2
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core.multiarray import scalar  # type: ignore[no-redef]
    out.append(scalar)
    out.append(np.dtype)
    out += [type(np.dtype(t)) for t in ("float64", "float32", "int64", "int32", "bool")]
    return out


def _torch_reason(exc: Exception) -> str:
    """The line of torch's weights-only error that says what it refused (not its boilerplate)."""
    text = str(exc).replace("WeightsUnpickler error:", "\n\n")
    boiler = ("Weights only load failed", "Please file an issue", "Check the documentation")
    parts = [p.strip() for p in text.split("\n\n") if p.strip() and not p.strip().startswith(boiler)]
    return parts[0].splitlines()[0] if parts else type(exc).__name__


def load_checkpoint_file(path: str | Path) -> dict[str, Any]:
    """A pose network's checkpoint file's dict, read without running code and checked field by field
    (:func:`learn.datafiles.check_checkpoint`); a clear error for anything else."""
    from learn.datafiles import check_checkpoint

    p = Path(path)
    return check_checkpoint(read_checkpoint_data(p), p)  # every field a reader uses: one error naming the bad ones


def read_checkpoint_data(path: str | Path) -> Any:
    """A checkpoint file's contents, read with torch's restricted unpickler (data only, nothing run); the
    caller checks its fields (:func:`load_checkpoint_file` for a pose network's)."""
    import pickle

    import torch

    p = Path(path)
    if not p.is_file():
        raise CityGeoError(f"{p}: no such checkpoint")
    try:
        with torch.serialization.safe_globals(_numpy_globals()):
            ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:  # torch's restricted unpickler met something that is not data
        raise CityGeoError(f"{p}: refused: not a plain citygeo checkpoint, it holds code or objects that are "
                           f"not data ({_torch_reason(exc)[:200]}); nothing in it was run") from None
    except OSError as exc:
        raise CityGeoError(f"{p}: cannot read the checkpoint ({exc.strerror or exc})") from None
    except Exception as exc:  # noqa: BLE001 - torch raises RuntimeError, EOFError, ValueError... on garbage
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CityGeoError(f"{p}: not a readable checkpoint ({msg[:200]})") from None
    return ckpt

