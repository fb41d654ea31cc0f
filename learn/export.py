"""``citygeo export RUN``: a run's network as safetensors weights with its config beside them.

Folder written (default ``RUN/export``; built in a temporary sibling and renamed into place)::

    model.safetensors   the network's ``state_dict`` (tensors only; safetensors holds no code), with the
                        architecture, input channels and orientation target in its string metadata
    config.json         what a user needs to run it: architecture, input channels (in order), image size,
                        label encoding (AOI origin and size, orientation target), the checkpoint and epoch
                        it came from, the SHA-256 of model.safetensors, and the run's training config

The checkpoint is read with ``torch.load(..., weights_only=True)`` (torch's restricted unpickler: tensors
and plain containers, no code runs); numpy's scalar reconstructor and dtypes are allowed so that
checkpoints whose history holds numpy floats still load. Anything else is one clear error.
:func:`load_exported` builds the network back from the folder with nothing but safetensors and
:mod:`learn.models`.
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path
from typing import Any

from citygeo.errors import CityGeoError

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
FORMAT = "citygeo-model"


def add_export_arguments(p: argparse.ArgumentParser) -> None:
    from citygeo.cliargs import add_output_argument, add_quiet_argument

    p.add_argument("run", type=Path, help="training run folder (or a checkpoint .pt file)")
    add_output_argument(p, "folder to write (default: RUN/export)", default=None)
    p.add_argument("--checkpoint", default=None,
                   help="best, last or a .pt path (default: the run's selection, as `citygeo eval`)")
    add_quiet_argument(p)


def run_export(args: argparse.Namespace) -> int:
    info = export(args.run, args.output, checkpoint=args.checkpoint)
    print(f"export: {info['folder']}/{WEIGHTS} ({info['tensors']} tensors, {info['parameters']} parameters, "
          f"{info['arch']}, epoch {info['epoch']}) and {CONFIG}")
    return 0


def _numpy_globals() -> list[Any]:
    """numpy's scalar reconstructor and dtype classes (data, no code): old checkpoints' float64 history."""
    import numpy as np

    try:
        from numpy._core.multiarray import scalar  # numpy >= 2
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core.multiarray import scalar  # type: ignore[no-redef]
    return [scalar, np.dtype, *(type(np.dtype(t)) for t in ("float64", "float32", "int64", "int32", "bool"))]


def _checkpoint_path(run: Path, checkpoint: str | None) -> Path:
    if run.is_file():
        return run
    if not run.is_dir():
        raise CityGeoError(f"{run}: no such run folder or checkpoint")
    if checkpoint not in (None, "best", "last"):
        return Path(checkpoint)
    sel = checkpoint
    if sel is None:
        try:
            sel = json.loads((run / CONFIG).read_text()).get("select_resolved", "last")
        except (OSError, ValueError):
            sel = "last"
    for name in (f"{sel}.pt", "last.pt", "best.pt"):
        if (run / name).is_file():
            return run / name
    raise CityGeoError(f"{run}: no checkpoint (best.pt / last.pt) in this run folder")


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint's dict, read with ``weights_only=True``; a clear error for a foreign or hostile file."""
    import pickle

    import torch

    p = Path(path)
    if not p.is_file():
        raise CityGeoError(f"{p}: no such checkpoint")
    try:
        with torch.serialization.safe_globals(_numpy_globals()), warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # torch's note on a foreign pickle protocol
            ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:  # torch's restricted unpickler met something that is not data
        detail = _torch_reason(exc)
        raise CityGeoError(f"{p}: refused: not a plain-data citygeo checkpoint (torch's weights-only loader: "
                           f"{detail[:160]}); nothing in it was run") from None
    except Exception as exc:  # noqa: BLE001 - torch raises RuntimeError, EOFError, ValueError... on garbage
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise CityGeoError(f"{p}: not a readable checkpoint ({first[:160]})") from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("model"), dict) or not isinstance(ckpt.get("arch"), str):
        raise CityGeoError(f"{p}: not a citygeo checkpoint (no model weights and architecture)")
    bad = [k for k, v in ckpt["model"].items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CityGeoError(f"{p}: not a citygeo checkpoint (model entry {bad[0]!r} is not a tensor)")
    return ckpt


def _torch_reason(exc: Exception) -> str:
    """The line of torch's weights-only error that says what it refused (not its boilerplate)."""
    text = str(exc).replace("WeightsUnpickler error:", "\n\n")
    boiler = ("Weights only load failed", "Please file an issue", "Check the documentation")
    parts = [p.strip() for p in text.split("\n\n") if p.strip() and not p.strip().startswith(boiler)]
    return parts[0].splitlines()[0] if parts else type(exc).__name__


def _plain(obj: Any) -> Any:
    """JSON-ready: numpy scalars to numbers, tuples to lists (the training config holds only these)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, str | bytes):
        return obj.item()
    return obj


def export(run: str | Path, out: str | Path | None = None, *, checkpoint: str | None = None) -> dict[str, Any]:
    """Write ``model.safetensors`` and ``config.json`` of a run (see the module doc); returns a summary."""
    from safetensors.torch import save_file

    from citygeo.io import atomic_dir, sha256, write_json

    run = Path(run)
    path = _checkpoint_path(run, checkpoint)
    ckpt = read_checkpoint(path)
    out = Path(out) if out is not None else (run if run.is_dir() else run.parent) / "export"
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in ckpt["model"].items()}
    channels = [str(c) for c in ckpt.get("channels", [])]
    meta = {"format": FORMAT, "arch": ckpt["arch"], "channels": "+".join(channels),
            "orientation": str(ckpt.get("orientation", "quaternion")), "epoch": str(ckpt.get("epoch", ""))}
    config = {
        "format": FORMAT, "version": 1, "weights": WEIGHTS,
        "arch": ckpt["arch"], "channels": channels, "in_channels": len(channels), "outputs": 6,
        "image_hw": _plain(ckpt.get("image_hw")),
        "labels": {"aoi": _plain(ckpt.get("aoi")), "orientation": meta["orientation"],
                   "meaning": "outputs (x', y', o): x' = (x - origin_x) / size_x, y' = (y - origin_y) / size_y in "
                              "the AOI's CRS; o the yaw/pitch quaternion (w >= 0) or, for 'circle', "
                              "(cos yaw, sin yaw, cos pitch, sin pitch); yaw counter-clockwise from east "
                              "(learn.labels.LabelCodec decodes them)"},
        "inputs": "float tensor (batch, in_channels, height, width) of lean images, channels in this order: "
                  "edges and faces 0/1, depth = stored uint16 / 65535 (range / depth_far); images larger than "
                  "image_hw are reduced by an integer factor (edges: max, faces and depth: mean)",
        "task": ckpt.get("task"), "epoch": ckpt.get("epoch"), "best_epoch": ckpt.get("best_epoch"),
        "checkpoint": str(path.resolve()), "train_config": _plain(ckpt.get("config", {})),
        "tensors": len(tensors), "parameters": int(sum(t.numel() for t in tensors.values() if t.is_floating_point())),
    }
    try:
        with atomic_dir(out) as tmp:
            save_file(tensors, str(tmp / WEIGHTS), metadata=meta)
            config["sha256"] = sha256(tmp / WEIGHTS)
            write_json(tmp / CONFIG, config)
    except OSError as exc:
        raise CityGeoError(f"{out}: cannot write the export ({exc.strerror or exc})") from exc
    return {"folder": str(out), **{k: config[k] for k in ("arch", "epoch", "tensors", "parameters")}}


def load_exported(folder: str | Path) -> tuple[Any, dict[str, Any]]:
    """The network of an export folder (in eval mode) and its config."""
    from safetensors.torch import load_file

    from learn.models import build_model

    folder = Path(folder)
    try:
        config = json.loads((folder / CONFIG).read_text())
        weights = load_file(str(folder / config.get("weights", WEIGHTS)))
    except (OSError, ValueError, KeyError) as exc:
        raise CityGeoError(f"{folder}: not a citygeo export ({exc})") from None
    if config.get("format") != FORMAT:
        raise CityGeoError(f"{folder}: not a citygeo export (format {config.get('format')!r})")
    model = build_model(config["arch"], int(config["in_channels"]), int(config.get("outputs", 6)))
    model.load_state_dict(weights)
    model.eval()
    return model, config
