"""``citygeo export RUN``: a run's network as safetensors weights with its config beside them.

Folder written (default ``RUN/export``; built in a temporary sibling and renamed into place)::

    model.safetensors   the network's ``state_dict`` (tensors only; safetensors holds no code), with the
                        architecture, input channels and orientation target in its string metadata
    config.json         what a user needs to run it: architecture, input channels (in order), image size,
                        label encoding (AOI origin and size, orientation target), the checkpoint (relative
                        to the export folder) and epoch it came from, the SHA-256 of model.safetensors, and
                        the run's training config; ``crs`` (``EPSG:25833``) and ``crs_projjson``: the CRS
                        of the AOI, the frame of the decoded x, y

Files get the mode the umask gives (``0o666`` less it), like every citygeo output.

The checkpoint is read as data only (:func:`learn.checkpoint.load_checkpoint_file`: ``torch.load(...,
weights_only=True)``, no code runs) and checked field by field; anything else is one clear error. The
folder follows the output rule (:mod:`citygeo.io`): a new path, an empty folder or an export of ours that
holds nothing else; never the run folder itself, a dataset or a user's folder.
:func:`load_exported` builds the network back from the folder with nothing but safetensors and
:mod:`learn.models`, after checking every field of its config, the SHA-256 of the weights, their
safetensors header and that they lie inside the folder (:mod:`learn.datafiles`).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from citygeo.cliargs import add_common_arguments, add_output_argument, emit
from citygeo.errors import CityGeoError
from citygeo.io import OutputKind, atomic_path, check_output_dir, output_dir, read_json, sha256, write_json
from learn.checkpoint import load_checkpoint_file
from learn.datafiles import require
from learn.runs import checkpoint_path, read_config

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
FORMAT = "citygeo-model"


def is_export(folder: Path) -> bool:
    """An export folder made before output markers (its config.json's format)."""
    cfg = read_json(Path(folder) / CONFIG, missing_ok=True)
    return isinstance(cfg, dict) and cfg.get("format") == FORMAT


EXPORT_KIND = OutputKind("export", "an exported model", (WEIGHTS, CONFIG), legacy=is_export)
"""The output rule's kind of an export folder (:mod:`citygeo.io`)."""


def add_export_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", type=Path, help="training run folder (or a checkpoint .pt file)")
    add_output_argument(p, "folder to write (default: RUN/export)", default=None)
    p.add_argument("--checkpoint", default=None,
                   help="best, last or a .pt path (default: the run's selection, as `citygeo eval`)")
    add_common_arguments(p)


def run_export(args: argparse.Namespace) -> int:
    info = export_run(args.run, args.output, checkpoint=args.checkpoint)
    emit(args, {**info, "weights": str(Path(info["folder"]) / WEIGHTS), "config": str(Path(info["folder"]) / CONFIG)},
         f"export: {info['folder']}/{WEIGHTS} ({info['tensors']} tensors, {info['parameters']} parameters, "
         f"{info['arch']}, epoch {info['epoch']}) and {CONFIG}")
    return 0


def _plain(obj: Any) -> Any:
    """JSON-ready: numpy scalars to numbers, tuples to lists (the training config holds only these)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, str | bytes):
        return obj.item()
    return obj


def _crs_keys(run_dir: Path) -> dict[str, Any]:
    """``crs`` (``EPSG:25833``, else the CRS's name) and ``crs_projjson`` of the run's AOI: the frame of the
    decoded x, y. None where the run folder names no CRS (a checkpoint outside its run)."""
    from citygeo.crs import crs_label, parse_crs
    from learn.runs import CONFIG_JSON

    aoi = {}
    if (run_dir / CONFIG_JSON).is_file():
        aoi = read_config(run_dir).get("aoi") or {}
    crs = parse_crs(aoi.get("crs_wkt") or aoi.get("crs")) if isinstance(aoi, dict) else None
    return {"crs": crs_label(crs), "crs_projjson": crs.to_json_dict() if crs is not None else None}


def _relative(path: Path, folder: Path) -> str:
    """``path`` relative to ``folder`` (so a run moved with its export still matches), else absolute."""
    try:
        return Path(os.path.relpath(path.resolve(), folder.resolve())).as_posix()
    except ValueError:  # another drive
        return str(path.resolve())


def export_run(run: str | Path, out: str | Path | None = None, *, checkpoint: str | None = None) -> dict[str, Any]:
    """Export a run's network as safetensors weights with a ``config.json`` that says how to use them.

    Parameters
    ----------
    run : str or Path
        The run folder, or a checkpoint ``.pt`` file.
    out : str or Path, optional
        The folder to write (default: ``RUN/export``); it is replaced whole.
    checkpoint : str, optional
        ``best``, ``last`` or a ``.pt`` path (default: the run's selection, as :func:`learn.evaluate_run`).

    Returns
    -------
    dict
        ``folder``, ``arch``, ``epoch``, ``tensors`` and ``parameters`` of the export.

    Raises
    ------
    CityGeoError
        No such run or checkpoint, a checkpoint that is refused or not citygeo's, or an unwritable folder.
    """
    from safetensors.torch import save_file

    run = Path(run)
    if not (run.is_file() or run.is_dir()):
        raise CityGeoError(f"{run}: no such run folder or checkpoint")
    path = run if run.is_file() else checkpoint_path(run, checkpoint)
    out = Path(out) if out is not None else (run if run.is_dir() else run.parent) / "export"
    check_output_dir(out, EXPORT_KIND, [path])  # before anything is read or written
    ckpt = require(load_checkpoint_file(path), ("channels",), path)
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in ckpt["model"].items()}
    channels = [str(c) for c in ckpt.get("channels", [])]
    meta = {"format": FORMAT, "arch": ckpt["arch"], "channels": "+".join(channels),
            "orientation": str(ckpt.get("orientation", "quaternion")), "epoch": str(ckpt.get("epoch", ""))}
    config = {
        "format": FORMAT, "version": 1, "weights": WEIGHTS,
        "arch": ckpt["arch"], "channels": channels, "in_channels": len(channels), "outputs": 6,
        "image_hw": _plain(ckpt.get("image_hw")),
        **_crs_keys(run if run.is_dir() else run.parent),
        "labels": {"aoi": _plain(ckpt.get("aoi")), "orientation": meta["orientation"],
                   "meaning": "outputs (x', y', o): x' = (x - origin_x) / size_x, y' = (y - origin_y) / size_y in "
                              "the AOI's CRS; o the yaw/pitch quaternion (w >= 0) or, for 'circle', "
                              "(cos yaw, sin yaw, cos pitch, sin pitch); yaw counter-clockwise from east "
                              "(learn.labels.LabelCodec decodes them)"},
        "inputs": "float tensor (batch, in_channels, height, width) of lean images, channels in this order: "
                  "edges and faces 0/1, depth = stored uint16 / 65535 (range / depth_far); images larger than "
                  "image_hw are reduced by an integer factor (edges: max, faces and depth: mean)",
        "task": ckpt.get("task"), "epoch": ckpt.get("epoch"), "best_epoch": ckpt.get("best_epoch"),
        "checkpoint": _relative(path, out), "train_config": _plain(ckpt.get("config", {})),
        "tensors": len(tensors), "parameters": int(sum(t.numel() for t in tensors.values() if t.is_floating_point())),
    }
    try:
        with output_dir(out, EXPORT_KIND, [path]) as tmp:
            with atomic_path(tmp / WEIGHTS) as weights:  # the umask's mode (safetensors' own file is 0600)
                save_file(tensors, str(weights), metadata=meta)
            config["sha256"] = sha256(tmp / WEIGHTS)
            write_json(tmp / CONFIG, config)
    except OSError as exc:
        raise CityGeoError(f"{out}: cannot write the export ({exc.strerror or exc})") from exc
    return {"folder": str(out), **{k: config[k] for k in ("arch", "epoch", "tensors", "parameters")}}


def load_exported(folder: str | Path) -> tuple[Any, dict[str, Any]]:
    """The network of an export folder (:func:`export_run`), in eval mode, and its config.

    Every field, the weights' SHA-256 and their safetensors header are checked first.

    Parameters
    ----------
    folder : str or Path
        The export folder (``model.safetensors`` and ``config.json``).

    Returns
    -------
    (torch.nn.Module, dict)
        The network (input: ``config["in_channels"]`` x ``config["image_hw"]``; output: 6 values) and the config.

    Raises
    ------
    CityGeoError
        Not a citygeo export, a damaged or crafted folder, or weights that do not match the config.
    """
    from learn.datafiles import load_weights, read_export_config, read_safetensors
    from learn.models import build_model

    folder = Path(folder)
    config = read_export_config(folder)
    path = folder / config.get("weights", WEIGHTS)
    weights = read_safetensors(path, config["sha256"])
    model = build_model(config["arch"], int(config["in_channels"]), int(config.get("outputs", 6)))
    load_weights(model, weights, path)
    model.eval()
    return model, config
