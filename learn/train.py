"""The training stage: a ResNet regressing the pose from lean images (tasks A, B, C).

The paper trains one network on the true poses of the training grid and evaluates it on the training
views (task A, geo-matching) and on the mid-point views (task C, geo-interpolation); task B trains on
poses shuffled among the training views. So ``task`` A and C train alike (true labels) and differ only in
the checkpoint kept by default (C: the best epoch on validation, A: the last) and in what ``citygeo eval``
evaluates by default; B trains on shuffled labels drawn once from ``label_seed``.

The loss, optimizer and schedule are :mod:`learn.optim`'s, the run folder's format :mod:`learn.runs`'s, the
device, threads and mixed precision :mod:`learn.runtime`'s, batching and prediction :mod:`learn.inference`'s;
this module holds the settings (:class:`TrainConfig`), the data preparation, the per-epoch monitor and the loop.

``resume=True`` continues from ``last.pt``; the epoch order of the data is fixed by (seed, epoch), so a
resumed run ends with the same weights as an uninterrupted one on the CPU.

Under ``torchrun`` (or ``citygeo train --ddp N``) the same function trains with DistributedDataParallel:
each process takes its share of every global batch, rank 0 alone writes the run folder; see :mod:`learn.ddp`.

torch (and :mod:`learn.models`, which needs it) is imported inside the functions that use it, so that importing
this module (``citygeo --help``, the CLI's argument parsing) stays fast.

Size: the settings, the run's resume checks and the loop belong together, with the stage's numpydoc docstring.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from citygeo.checks import check_fields
from citygeo.errors import CityGeoError
from citygeo.io import atomic_path, check_output_dir, claim_dir, write_json
from learn import data, ddp
from learn.augment import AugmentedViews, parse_augment
from learn.datafiles import load_weights
from learn.inference import Indexed, batches, subset
from learn.labels import LabelCodec, check_orientation
from learn.loop import Step, compile_model, train_epoch
from learn.metrics import Grid
from learn.monitor import Monitor, epoch_line
from learn.optim import LOSSES, OPTIMIZERS, SCHEDULES, build_optimizer
from learn.plots import learning_curves
from learn.runs import (
    BEST,
    CONFIG_JSON,
    CURVES,
    LAST,
    RUN_KIND,
    SELECTIONS,
    TASKS,
    VIEWS,
    load_checkpoint,
    resolve_select,
    save_checkpoint,
    write_history,
)
from learn.runtime import (
    amp_dtype,
    auto_threads,
    default_channels_last,
    resolve_device,
    restores_torch_threads,
    set_threads,
    versions,
)
from learn.settings import TRAIN_RULES
from render.store import open_dataset
from render.verify import valid_views, verify_chunks

logger = logging.getLogger("citygeo")

CPU_ARCH = "resnet18-w0.25"
GPU_ARCH = "resnet50-c4"  # the paper's 8.5 M parameters (learn.models)


@dataclass
class TrainConfig:
    """Settings of one training run (all of them end up in ``config.json``)."""

    dataset: str
    run_dir: str
    task: str = "A"
    input: str = "edges"
    arch: str | None = None  # None: resnet50-c4 on CUDA, resnet18-w0.25 on the CPU
    epochs: int = 20
    batch_size: int = 64
    lr: float = 2e-3  # peak learning rate
    weight_decay: float = 1e-4
    optimizer: str = "adamw"  # adamw | adam
    schedule: str = "onecycle"  # onecycle | cosine | constant
    warmup: float = 0.15  # share of the steps spent warming up (onecycle, cosine)
    loss: str = "l2"  # l2 (norms, the paper) | mse
    orientation_weight: float = 1.0  # weight of the orientation term; 1: the paper's unweighted loss
    orientation: str = "quaternion"  # quaternion (the paper) | circle (continuous)
    image_size: str | None = None  # e.g. "80x60"; None: the store's size
    val_fraction: float = 0.1
    seed: int = 0
    split_seed: int | None = None  # validation split; None: seed
    label_seed: int | None = None  # task B's shuffle; None: seed
    select: str = "auto"  # checkpoint for evaluation: best | last | auto (C: best, A and B: last)
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    amp: str = "auto"  # auto (bf16/fp16 on CUDA, off on CPU) | bf16 | fp16 | off
    channels_last: bool | None = None  # None: learn.runtime.default_channels_last (on, CPU and CUDA)
    compile: bool = False  # torch.compile the model (on the CPU it needs a C++ compiler; else it trains eagerly)
    cache: str = "auto"  # keep the images in memory: auto | on | off
    workers: int | None = None  # loader worker processes; None: 0 on the CPU, up to 8 on CUDA
    threads: int | None = None  # torch CPU threads; None: the free cores (auto_threads), kept on --resume
    init: str | None = None  # checkpoint or run folder to start from (transfer to another AOI)
    resume: bool = False
    monitor_views: int = 512  # views of the fit set (and of the test set) scored each epoch
    progress: bool = True
    stop_after: int | None = None  # end after this many epochs of this call (time boxes, tests); resumable
    augment: str | None = None  # e.g. "edge-drop=0.2,edge-add=0.01,occluders=1" (learn.augment)
    preset: str | None = None  # the learn.training_presets entry the settings started from (recorded; CLI runs)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise CityGeoError(f"unknown training settings: {', '.join(sorted(unknown))}")
        return cls(**d)


@dataclass
class RunResult:
    """What a training call returns."""

    run_dir: Path
    epochs_done: int
    epochs: int
    best_epoch: int | None
    best_val_loss: float | None
    checkpoint: Path
    seconds: float
    images_per_s: float | None
    history: list[dict[str, Any]] = field(default_factory=list)

    @property
    def finished(self) -> bool:
        return self.epochs_done >= self.epochs


# -- data preparation -----------------------------------------------------------------------------------

@dataclass
class Prepared:
    ds: Any
    channels: tuple[str, ...]
    factor: int
    hw: tuple[int, int]
    views: Any  # DataFrame of the training views: view, pose, role, label_pose + pose columns
    labels: np.ndarray  # (n, 6) training labels (shuffled for task B)
    codec: Any
    grid: Any


def prepare(cfg: TrainConfig, run_dir: Path) -> Prepared:
    """Open the dataset, check the input type, choose the views, split them, build the labels."""
    ds = open_dataset(cfg.dataset)
    channels = data.check_channels(ds, cfg.input)
    stored = data.store_size(ds)
    factor = data.reduction_factor(stored, data.parse_image_size(cfg.image_size))
    aoi = ds.meta.get("aoi")
    if not aoi or "origin" not in aoi or "grid" not in aoi:
        raise CityGeoError(f"{ds.root}: render.json has no AOI frame ('aoi' with origin, size, grid)")
    codec = LabelCodec.from_aoi(aoi, cfg.orientation)
    grid = Grid.from_aoi(aoi)
    train = data.select_views(ds, "train")
    if len(train) == 0:
        n_train = int((ds.poses["split"].astype(str) == "train").sum())
        raise CityGeoError(f"{ds.root}: no valid training views (0 of {n_train} training poses are valid and "
                           "rendered); check the AOI (is it inside the city?) and the validity rules")
    if len(train) < 2:
        raise CityGeoError(f"{ds.root}: only {len(train)} valid training view; need at least 2")
    verify_chunks(ds, channels, valid_views(ds))  # a missing chunk is an error, never blank images
    saved = run_dir / VIEWS
    if cfg.resume and saved.is_file():
        views = pd.read_parquet(saved)
        if not np.array_equal(views["view"].to_numpy(), train["view"].to_numpy()):
            raise CityGeoError(f"{run_dir}: the dataset's valid views changed since this run started; "
                               "start a new run")
    else:
        val = data.validation_mask(len(train), cfg.val_fraction, cfg.split_seed)
        perm = (data.shuffled_labels(len(train), cfg.label_seed) if cfg.task == "B" else np.arange(len(train)))
        views = pd.DataFrame({"view": train["view"].to_numpy(), "pose": train["pose"].to_numpy(),
                              "role": np.where(val, "val", "fit"),
                              "label_pose": train["pose"].to_numpy()[perm]})
    src = train.set_index("pose").loc[views["label_pose"].to_numpy()]
    labels = codec.encode(src["x"].to_numpy(), src["y"].to_numpy(), src["yaw_deg"].to_numpy(),
                          src["pitch_deg"].to_numpy())
    hw = (stored[1] // factor, stored[0] // factor)
    return Prepared(ds, channels, factor, hw, views, labels, codec, grid)


# -- the run --------------------------------------------------------------------------------------------

def resolve(cfg: TrainConfig, device: Any) -> TrainConfig:
    """Fill the automatic settings for this device; validate the rest."""
    from learn.models import parse_arch  # learn.models imports torch, which the CLI's --help must not wait for

    cfg.task = str(cfg.task).upper()
    if cfg.task not in TASKS:
        raise CityGeoError(f"unknown task {cfg.task!r}; use A, B or C")
    if cfg.arch is None:
        cfg.arch = GPU_ARCH if device.type == "cuda" else CPU_ARCH
    parse_arch(cfg.arch)
    check_orientation(cfg.orientation)
    check_fields(cfg, TRAIN_RULES)  # finite, in range, whole numbers where counts (learn.settings)
    if cfg.epochs < 1 or cfg.batch_size < 2:
        raise CityGeoError("epochs must be at least 1 and the batch size at least 2")
    if cfg.optimizer not in OPTIMIZERS:
        raise CityGeoError(f"unknown optimizer {cfg.optimizer!r}; use adamw or adam")
    if cfg.schedule not in SCHEDULES:
        raise CityGeoError(f"unknown schedule {cfg.schedule!r}; use onecycle, cosine or constant")
    if not cfg.orientation_weight > 0:
        raise CityGeoError(f"orientation weight {cfg.orientation_weight}: must be positive")
    if cfg.loss not in LOSSES:
        raise CityGeoError(f"unknown loss {cfg.loss!r}; use l2 or mse")
    if cfg.amp not in ("auto", "bf16", "fp16", "off"):
        raise CityGeoError(f"amp {cfg.amp!r}: use auto, bf16, fp16 or off")
    if cfg.select not in SELECTIONS:
        raise CityGeoError(f"select {cfg.select!r}: use auto, best or last")
    if cfg.augment:

        parse_augment(cfg.augment)
    cfg.split_seed = cfg.seed if cfg.split_seed is None else cfg.split_seed
    cfg.label_seed = cfg.seed if cfg.label_seed is None else cfg.label_seed
    if cfg.workers is None:
        cfg.workers = min(8, max(0, (os.cpu_count() or 1) - 2)) if device.type == "cuda" else 0
    if cfg.channels_last is None:
        cfg.channels_last = default_channels_last(device)
    return cfg


def _check_init(ckpt: dict[str, Any], arch: str, channels: tuple[str, ...], orientation: str) -> None:
    src = ckpt.get("path", "the checkpoint")
    if ckpt["arch"] != arch:
        raise CityGeoError(f"--init {src}: its architecture is {ckpt['arch']}, this run's is {arch}; "
                           f"pass --arch {ckpt['arch']} or start from scratch")
    if tuple(ckpt.get("channels", ())) != tuple(channels):
        raise CityGeoError(f"--init {src}: it was trained on input {'+'.join(ckpt.get('channels', ()))!r}, "
                           f"this run uses {'+'.join(channels)!r}; pass --input {'+'.join(ckpt['channels'])}")
    if ckpt.get("orientation") != orientation:
        raise CityGeoError(f"--init {src}: its orientation target is {ckpt.get('orientation')}, this run's is "
                           f"{orientation}; pass --orientation {ckpt.get('orientation')}")


COMPARED = ("dataset", "task", "input", "arch", "epochs", "batch_size", "lr", "weight_decay", "optimizer",
            "schedule", "warmup", "loss", "orientation_weight", "orientation", "image_size", "val_fraction", "seed",
            "split_seed",
            "label_seed", "init", "augment")


@restores_torch_threads
def train_run(config: TrainConfig | dict[str, Any] | str | Path, run_dir: str | Path | None = None,
              **options: Any) -> RunResult:
    """Train (or resume) one pose-regression run on a dataset; checkpoints and metrics go into the run folder.

    Parameters
    ----------
    config : TrainConfig, dict, str or Path
        The training settings (a :class:`TrainConfig` or a dict of its fields), or the dataset folder
        (``citygeo render``), as the other stages take folders: ``train_run("dataset", "run", task="C")``.
    run_dir : str or Path, optional
        The run folder to write (with a dataset folder: required; with settings: overrides their ``run_dir``).
    **options
        :class:`TrainConfig` fields (``task``, ``input``, ``arch``, ``epochs``, ``device``, ``progress``, ...),
        overriding those of ``config``.

    Returns
    -------
    RunResult
        The run folder, epochs done, the best epoch and its validation loss, the checkpoint, the time and
        throughput, and the per-epoch history.

    Raises
    ------
    CityGeoError
        Unknown or bad settings, a dataset that is missing or unfit, a run folder that holds another run
        (without ``resume``), or a checkpoint that cannot be written.
    """
    import torch

    from learn.models import build_model, count_parameters  # imports torch (see resolve)

    t_start = time.perf_counter()
    if isinstance(config, str | Path):
        if run_dir is None:
            raise CityGeoError(f"train_run({str(config)!r}, ...): give the run folder to write (run_dir)")
        config = {"dataset": str(config)}
    base = asdict(config) if isinstance(config, TrainConfig) else dict(config)
    if run_dir is not None:
        base["run_dir"] = str(run_dir)
    cfg = TrainConfig.from_dict({**base, **options})
    cfg = TrainConfig(**asdict(cfg))  # never change the caller's object
    dist = ddp.init(cfg.device)  # one process unless launched by torchrun
    device = resolve_device(ddp.device_for(dist, cfg.device))
    cfg = resolve(cfg, device)
    logger.debug("train: %s on %s", {k: v for k, v in asdict(cfg).items() if v is not None}, device)
    run_dir = check_output_dir(cfg.run_dir, RUN_KIND, [cfg.dataset, cfg.init], replace=False)  # creates nothing
    last_path, best_path = run_dir / LAST, run_dir / BEST
    resume_ckpt = None
    if last_path.is_file():
        if not cfg.resume:
            raise CityGeoError(f"{run_dir} already holds a run; pass --resume to continue it, or choose a new "
                               "run folder")
        resume_ckpt = load_checkpoint(last_path)
        old = resume_ckpt.get("config", {})
        changed = [k for k in COMPARED if str(old.get(k)) != str(getattr(cfg, k))]
        if changed:
            raise CityGeoError(f"--resume {run_dir}: settings differ from the saved run ("
                               + ", ".join(f"{k}: {old.get(k)} → {getattr(cfg, k)}" for k in changed) + ")")
    if device.type == "cpu":  # the thread count changes float sums: a resumed run keeps its count
        old_threads = resume_ckpt.get("config", {}).get("threads") if resume_ckpt is not None else None
        cfg.threads = ddp.cpu_threads(dist, cfg.threads or old_threads) or auto_threads()
        set_threads(cfg.threads)
    prep = prepare(cfg, run_dir)
    dist.barrier()  # every rank has read the run folder before rank 0 writes to it
    amp = amp_dtype(cfg.amp, device)

    n_bytes = data.LeanViews.estimate_bytes(len(prep.views), prep.channels, prep.hw)
    cache = data.should_cache(cfg.cache, n_bytes)
    labels = prep.labels
    train_all = data.LeanViews(prep.ds, prep.views["view"].to_numpy(), labels, prep.channels, prep.factor,
                            cache=cache, progress=cfg.progress and dist.is_main)
    fit_idx = np.flatnonzero(prep.views["role"].to_numpy() == "fit")
    fit_ds: Any = Indexed(train_all, fit_idx)
    if cfg.augment:

        spec = parse_augment(cfg.augment)
        if spec is not None:
            if "edges" not in prep.channels:
                raise CityGeoError("--augment corrupts edges images; this run's input has none")
            fit_ds = AugmentedViews(fit_ds, spec, prep.channels, cfg.seed, prep.ds.depth_far)
    test_ds = test_true = None
    test_views = data.select_views(prep.ds, "test")
    if len(test_views) and cfg.task != "B" and cfg.monitor_views > 0:
        sub = test_views.iloc[subset(len(test_views), cfg.monitor_views, cfg.seed)]
        test_ds = data.LeanViews(prep.ds, sub["view"].to_numpy(), None, prep.channels, prep.factor, cache=cache)
        test_true = {k: sub[k].to_numpy() for k in ("x", "y", "yaw_deg", "pitch_deg")}
    monitor = Monitor(cfg, prep, train_all, test_ds, test_true)

    torch.manual_seed(cfg.seed)
    model = build_model(cfg.arch, len(prep.channels))
    init_from = None
    if cfg.init and resume_ckpt is None:
        ck = load_checkpoint(cfg.init)
        _check_init(ck, cfg.arch, prep.channels, cfg.orientation)
        load_weights(model, ck["model"], f"--init {ck['path']}")
        init_from = ck["path"]
    elif resume_ckpt is None:
        with torch.no_grad():  # start the head at the mean label: no epoch spent learning the offset
            model.fc.bias.copy_(torch.from_numpy(labels[fit_idx].mean(0)))
    model.to(device)
    if cfg.channels_last:
        model.to(memory_format=torch.channels_last)
    log = _Log(dist.is_main)
    wrapped = dist.wrap(model, device)  # DistributedDataParallel in a DDP job; ``model`` holds the weights
    fwd = wrapped
    if cfg.compile:
        fwd, why_not = compile_model(wrapped, device)
        if why_not:
            log(f"warning: {why_not}; training eagerly")
    chunk_of = None if cache else train_all.chunk_of[fit_idx]
    steps = len(data.batch_plan(len(fit_idx), cfg.batch_size, cfg.seed, 0, chunk_of=chunk_of))
    opt, sched = build_optimizer(cfg, model, steps)
    scaler = torch.amp.GradScaler("cuda", enabled=amp == torch.float16)
    step = Step(fwd, opt, sched, scaler, device, amp=amp, channels_last=cfg.channels_last, loss=cfg.loss,
                orientation_weight=cfg.orientation_weight, eager=wrapped)
    history: list[dict[str, Any]] = []
    start_epoch, best_val, best_epoch = 0, math.inf, None
    if resume_ckpt is not None:
        load_weights(model, resume_ckpt["model"], last_path)
        try:
            opt.load_state_dict(resume_ckpt["optimizer"])
            sched.load_state_dict(resume_ckpt["scheduler"])
            if resume_ckpt.get("scaler"):
                scaler.load_state_dict(resume_ckpt["scaler"])
        except (KeyError, ValueError, TypeError, RuntimeError) as exc:
            raise CityGeoError(f"{last_path}: its optimizer state does not fit this run ({str(exc)[:120]}); "
                               "start a new run") from None
        history = list(resume_ckpt["history"])
        start_epoch = int(resume_ckpt["epoch"])
        best_val = float(resume_ckpt.get("best_val", math.inf))
        best_epoch = resume_ckpt.get("best_epoch")
        init_from = resume_ckpt.get("init_from")
    select = resolve_select(cfg.select, cfg.task)
    n_params = count_parameters(model)
    config_doc = {**asdict(cfg), "select_resolved": select, "device_resolved": str(device),
                  "amp_resolved": str(amp).replace("torch.", "") if amp else "off", "cache_resolved": cache,
                  "channels": list(prep.channels), "in_channels": len(prep.channels),
                  "image_hw": list(prep.hw), "stored_wh": list(data.store_size(prep.ds)), "factor": prep.factor,
                  "parameters": n_params, "n_train_views": len(prep.views), "n_fit": int(len(fit_idx)),
                  "n_val": int(len(prep.views) - len(fit_idx)), "n_test_views": int(len(test_views)),
                  "steps_per_epoch": steps, "aoi": prep.ds.meta["aoi"], "aoi_dir": prep.ds.meta.get("aoi_dir"),
                  "dataset_abs": str(Path(cfg.dataset).resolve()), "init_from": init_from,
                  "versions": versions(), "command": " ".join(sys.argv)}
    if dist.enabled:
        config_doc["ddp"] = {"world_size": dist.world, "backend": dist.backend,
                             "batch_per_rank": cfg.batch_size / dist.world}
    if dist.is_main:
        claim_dir(run_dir, RUN_KIND)  # the first write: a refused run (bad --init, dataset) leaves nothing
        if not (run_dir / VIEWS).is_file() or resume_ckpt is None:
            with atomic_path(run_dir / VIEWS) as tmp:
                prep.views.to_parquet(tmp)
        write_history(run_dir, history)
        write_json(run_dir / CONFIG_JSON, config_doc)  # last: a config.json means the run folder is whole

    ckpt_common = {"arch": cfg.arch, "channels": list(prep.channels), "orientation": cfg.orientation,
                   "image_hw": list(prep.hw), "aoi": {k: prep.ds.meta["aoi"][k] for k in ("origin", "size")},
                   "task": cfg.task, "config": asdict(cfg), "init_from": init_from}
    log(f"{cfg.task}: {cfg.arch} ({n_params / 1e6:.2f} M params) on {device}, input {'+'.join(prep.channels)} "
        f"{prep.hw[1]}x{prep.hw[0]}, {len(fit_idx)} fit / {len(prep.views) - len(fit_idx)} val views"
        f"{' (cached)' if cache else ''}, {steps} steps/epoch"
        + (f", resuming after epoch {start_epoch}" if start_epoch else ""))
    ips_all: list[float] = []
    end_epoch = cfg.epochs if cfg.stop_after is None else min(cfg.epochs, start_epoch + cfg.stop_after)
    for epoch in range(start_epoch, end_epoch):
        model.train()
        plan = data.batch_plan(len(fit_idx), cfg.batch_size, cfg.seed, epoch, chunk_of=chunk_of)
        if hasattr(fit_ds, "epoch"):
            fit_ds.epoch = epoch  # the augmentation's draw
        weights = None
        if dist.enabled:  # this rank's share of each global batch, and its loss weight
            plan, weights = dist.shard_plan(plan)
        bar = _bar(cfg.progress and dist.is_main, len(plan), f"epoch {epoch + 1}/{cfg.epochs}")
        t0 = time.perf_counter()
        sums, seen = train_epoch(step, batches(fit_ds, plan, cfg.workers, device.type == "cuda"), weights, bar)
        train_s = time.perf_counter() - t0
        if dist.enabled:  # the whole job's losses and images/s
            red = dist.all_reduce_sum([*sums, seen])
            sums, seen, train_s = red[:3], int(red[3]), dist.all_reduce_max(train_s)
        if not math.isfinite(sums[0]):
            raise CityGeoError(f"training diverged in epoch {epoch + 1} (loss {sums[0]}); lower --lr")
        if bar is not None:
            bar.close()
        row = {"epoch": epoch + 1, "train_loss": sums[0] / seen, "train_pos_loss": sums[1] / seen,
               "train_ori_loss": sums[2] / seen, "lr": float(sched.get_last_lr()[0]),
               "images_per_s": seen / train_s, "train_s": train_s}
        t1 = time.perf_counter()
        if dist.is_main:
            row.update(monitor(model, device, amp))
            row["monitor_s"] = time.perf_counter() - t1
        row = dist.broadcast(row)
        val = row.get("val_loss", row["train_loss"])
        improved = val < best_val
        if improved:
            best_val, best_epoch = val, epoch + 1
        row["best_epoch"] = best_epoch
        history.append(row)
        if dist.is_main:
            state = {**ckpt_common, "model": model.state_dict(), "epoch": epoch + 1, "history": history,
                     "best_val": best_val, "best_epoch": best_epoch}
            if improved:
                save_checkpoint(state, best_path)
            save_checkpoint({**state, "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                         "scaler": scaler.state_dict() if scaler.is_enabled() else None}, last_path)
            write_history(run_dir, history)
        dist.barrier()  # the epoch's checkpoint is on disk for every rank
        ips_all.append(row["images_per_s"])
        log(epoch_line(row, cfg.epochs))
    epochs_done = history[-1]["epoch"] if history else 0
    dist.close()
    if history and dist.is_main:
        try:
            learning_curves(history, run_dir / CURVES, title=f"task {cfg.task}: {cfg.arch}, "
                            f"{'+'.join(prep.channels)}, {len(prep.views)} views, {cfg.orientation} target, "
                            f"w = {cfg.orientation_weight:g}")
        except Exception as exc:  # noqa: BLE001 - a plot must never lose a finished training
            log(f"warning: learning curves not drawn ({exc})")
    return RunResult(Path(cfg.run_dir), epochs_done, cfg.epochs, best_epoch, None if best_epoch is None else best_val,
                     best_path if select == "best" and best_path.is_file() else last_path,
                     time.perf_counter() - t_start, float(np.median(ips_all)) if ips_all else None, history)


class _Log:
    def __init__(self, on: bool) -> None:
        self.on = on

    def __call__(self, msg: str) -> None:
        if self.on:
            logger.info(msg)


def _bar(on: bool, total: int, desc: str) -> Any:
    if not on:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="batch", leave=False, dynamic_ncols=True, file=sys.stderr, disable=None)


if __name__ == "__main__":  # the older spelling of ``python -m learn`` (torchrun scripts may still use it)
    import runpy

    runpy.run_module("learn", run_name="__main__", alter_sys=True)
