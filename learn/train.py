"""The training stage: a ResNet regressing the pose from lean images (tasks A, B, C).

The paper trains one network on the true poses of the training grid and evaluates it on the training
views (task A, geo-matching) and on the mid-point views (task C, geo-interpolation); task B trains on
poses shuffled among the training views. So ``task`` A and C train alike (true labels) and differ only in
the checkpoint kept by default (C: the best epoch on validation, A: the last) and in what ``citygeo eval``
evaluates by default; B trains on shuffled labels drawn once from ``label_seed``.

Loss: ``mean(||p - p'|| + ||o - o'||)``, the Euclidean (ℓ2) norms of the position and orientation errors
with no weighting, as in the paper (PoseNet's form); ``loss="mse"`` uses squared errors instead.

Run folder::

    config.json      every setting (resolved), the data sizes, versions
    views.parquet    the training views: view, pose, role (fit / val), label_pose (the pose of its label;
                     differs from ``pose`` for task B)
    last.pt          model, optimizer, schedule and history after the last finished epoch (atomic)
    best.pt          the epoch with the lowest validation loss (atomic)
    metrics.jsonl    one line per epoch: losses, validation and monitoring metrics, images/s
    curves.png       learning curves

``resume=True`` continues from ``last.pt``; the epoch order of the data is fixed by (seed, epoch), so a
resumed run ends with the same weights as an uninterrupted one on the CPU.

Under ``torchrun`` (or ``citygeo train --ddp N``) the same function trains with DistributedDataParallel:
each process takes its share of every global batch, rank 0 alone writes the run folder; see :mod:`learn.ddp`.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.errors import CityGeoError

TASKS = ("A", "B", "C")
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
    channels_last: bool | None = None  # None: on CUDA only
    compile: bool = False  # torch.compile the model (CUDA)
    cache: str = "auto"  # keep the images in memory: auto | on | off
    workers: int | None = None  # loader worker processes; None: 0 on the CPU, up to 8 on CUDA
    threads: int | None = None  # torch CPU threads; None: the free cores (auto_threads), kept on --resume
    init: str | None = None  # checkpoint or run folder to start from (transfer to another AOI)
    resume: bool = False
    monitor_views: int = 512  # views of the fit set (and of the test set) scored each epoch
    progress: bool = True
    stop_after: int | None = None  # end after this many epochs of this call (time boxes, tests); resumable
    preset: str | None = None  # the learn.presets entry the settings started from (recorded; CLI runs)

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


# -- helpers shared with evaluation ---------------------------------------------------------------------

def resolve_device(name: str) -> Any:
    """``auto`` → cuda when available, else cpu; a clear error for CUDA where there is none."""
    import torch

    name = (name or "auto").lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            build = f"torch {torch.__version__}" + (" is a CPU-only build" if torch.version.cuda is None
                                                    else " finds no CUDA device")
            raise CityGeoError(f"--device {name}: CUDA is not available here ({build}); use --device cpu or auto")
        dev = torch.device(name)
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise CityGeoError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s)")
        return dev
    if name == "cpu":
        return torch.device("cpu")
    raise CityGeoError(f"unknown device {name!r}; use auto, cpu or cuda")


def cpu_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def auto_threads(samples: int = 5) -> int:
    """Torch CPU threads for a run: the cores not kept busy by other processes right now (at least 1).

    On a shared machine torch's OpenMP threads thrash when there are more runnable threads than cores
    (measured on 2 cores with other jobs running: 1 thread 190-420 images/s, 2 threads 7-105). The
    count of runnable tasks is sampled from ``/proc/loadavg`` (instantaneous, unlike the load average);
    where that is not readable, all cores.
    """
    cores = cpu_cores()
    seen = []
    for i in range(samples):
        try:
            with open("/proc/loadavg") as f:
                seen.append(int(f.read().split()[3].split("/")[0]) - 1)  # minus this process
        except (OSError, ValueError, IndexError):
            return cores
        if i + 1 < samples:
            time.sleep(0.01)
    return max(1, min(cores, cores - int(np.median(seen))))


def set_threads(threads: int | None) -> None:
    import torch

    n = threads or cpu_cores()
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


def amp_dtype(setting: str, device: Any) -> Any:
    import torch

    if device.type != "cuda" or setting == "off":
        return None
    if setting == "auto":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return {"bf16": torch.bfloat16, "fp16": torch.float16}[setting]


def pose_loss(pred: Any, target: Any, kind: str = "l2", orientation_weight: float = 1.0) -> tuple[Any, Any, Any]:
    """(total, position, orientation) losses, batch means; total = position + weight * orientation."""
    dp, do = pred[:, :2] - target[:, :2], pred[:, 2:] - target[:, 2:]
    if kind == "mse":
        lp, lo = (dp * dp).sum(1), (do * do).sum(1)
    else:
        lp, lo = dp.norm(dim=1), do.norm(dim=1)
    lp, lo = lp.mean(), lo.mean()
    return lp + orientation_weight * lo, lp, lo


def atomic_write(path: Path, write: Callable[[str], object]) -> None:
    """``write(tmp)`` to a temporary file in ``path``'s folder, then rename it onto ``path``.

    Nothing half-written ever carries the final name; the temporary file is removed on any error.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        publish(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_save(obj: Any, path: Path) -> None:
    """torch.save atomically (never a half-written checkpoint)."""
    import torch

    atomic_write(path, lambda tmp: torch.save(obj, tmp))


def publish(tmp: str | Path, path: Path) -> None:
    """Rename a finished temporary file onto ``path`` with the usual permissions (mkstemp's are 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(tmp, 0o666 & ~mask)
    os.replace(tmp, path)


def write_json(path: Path, obj: Any) -> None:
    from citygeo.bundle import write_json as _write

    _write(path, obj)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint file, or a run folder's selected checkpoint."""
    import torch

    p = Path(path)
    if p.is_dir():
        cfg = p / "config.json"
        sel = json.loads(cfg.read_text()).get("select_resolved", "last") if cfg.is_file() else "last"
        cand = [p / f"{sel}.pt", p / "last.pt", p / "best.pt"]
        found = next((c for c in cand if c.is_file()), None)
        if found is None:
            raise CityGeoError(f"{p}: no checkpoint (best.pt / last.pt) in this run folder")
        p = found
    if not p.is_file():
        raise CityGeoError(f"{p}: no such checkpoint")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure
        raise CityGeoError(f"{p}: not a readable checkpoint ({exc})") from exc
    if not isinstance(ckpt, dict) or "model" not in ckpt or "arch" not in ckpt:
        raise CityGeoError(f"{p}: not a citygeo checkpoint")
    ckpt["path"] = str(p)
    return ckpt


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
    import pandas as pd

    from learn import data as D
    from learn.labels import LabelCodec
    from learn.metrics import Grid
    from render.store import open_dataset

    ds = open_dataset(cfg.dataset)
    channels = D.check_channels(ds, cfg.input)
    stored = D.store_size(ds)
    factor = D.reduction_factor(stored, D.parse_image_size(cfg.image_size))
    aoi = ds.meta.get("aoi")
    if not aoi or "origin" not in aoi or "grid" not in aoi:
        raise CityGeoError(f"{ds.root}: render.json has no AOI frame ('aoi' with origin, size, grid)")
    codec = LabelCodec.from_aoi(aoi, cfg.orientation)
    grid = Grid.from_aoi(aoi)
    train = D.select_views(ds, "train")
    if len(train) == 0:
        n_train = int((ds.poses["split"].astype(str) == "train").sum())
        raise CityGeoError(f"{ds.root}: no valid training views (0 of {n_train} training poses are valid and "
                           "rendered); check the AOI (is it inside the city?) and the validity rules")
    if len(train) < 2:
        raise CityGeoError(f"{ds.root}: only {len(train)} valid training view; need at least 2")
    saved = run_dir / "views.parquet"
    if cfg.resume and saved.is_file():
        views = pd.read_parquet(saved)
        if not np.array_equal(views["view"].to_numpy(), train["view"].to_numpy()):
            raise CityGeoError(f"{run_dir}: the dataset's valid views changed since this run started; "
                               "start a new run")
    else:
        val = D.validation_mask(len(train), cfg.val_fraction, cfg.split_seed)
        perm = (D.shuffled_labels(len(train), cfg.label_seed) if cfg.task == "B" else np.arange(len(train)))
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
    from learn.labels import check_orientation
    from learn.models import parse_arch

    cfg.task = str(cfg.task).upper()
    if cfg.task not in TASKS:
        raise CityGeoError(f"unknown task {cfg.task!r}; use A, B or C")
    if cfg.arch is None:
        cfg.arch = GPU_ARCH if device.type == "cuda" else CPU_ARCH
    parse_arch(cfg.arch)
    check_orientation(cfg.orientation)
    if cfg.epochs < 1 or cfg.batch_size < 2:
        raise CityGeoError("epochs must be at least 1 and the batch size at least 2")
    if cfg.optimizer not in ("adamw", "adam"):
        raise CityGeoError(f"unknown optimizer {cfg.optimizer!r}; use adamw or adam")
    if cfg.schedule not in ("onecycle", "cosine", "constant"):
        raise CityGeoError(f"unknown schedule {cfg.schedule!r}; use onecycle, cosine or constant")
    if not cfg.orientation_weight > 0:
        raise CityGeoError(f"orientation weight {cfg.orientation_weight}: must be positive")
    if cfg.loss not in ("l2", "mse"):
        raise CityGeoError(f"unknown loss {cfg.loss!r}; use l2 or mse")
    if cfg.amp not in ("auto", "bf16", "fp16", "off"):
        raise CityGeoError(f"amp {cfg.amp!r}: use auto, bf16, fp16 or off")
    if cfg.select not in ("auto", "best", "last"):
        raise CityGeoError(f"select {cfg.select!r}: use auto, best or last")
    cfg.split_seed = cfg.seed if cfg.split_seed is None else cfg.split_seed
    cfg.label_seed = cfg.seed if cfg.label_seed is None else cfg.label_seed
    if cfg.workers is None:
        cfg.workers = min(8, max(0, (os.cpu_count() or 1) - 2)) if device.type == "cuda" else 0
    if cfg.channels_last is None:
        cfg.channels_last = device.type == "cuda"
    return cfg


def build_optimizer(cfg: TrainConfig, model: Any, steps_per_epoch: int) -> tuple[Any, Any]:
    import torch

    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (no_decay if p.ndim <= 1 or name.endswith(".bias") else decay).append(p)
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    opt_cls = torch.optim.AdamW if cfg.optimizer == "adamw" else torch.optim.Adam
    opt = opt_cls(groups, lr=cfg.lr)
    total = max(1, cfg.epochs * steps_per_epoch)
    warm = min(total - 1, int(round(cfg.warmup * total))) if cfg.warmup > 0 else 0
    # onecycle: from lr/25 up to lr, cosine down to lr/25000 (as torch's OneCycleLR, robust to few steps);
    # cosine: from 0 up to lr, cosine down to 0; constant: lr throughout
    lo, end = (1 / 25, 1 / 25e3) if cfg.schedule == "onecycle" else (0.0, 0.0)

    def factor(step: int) -> float:
        if cfg.schedule == "constant":
            return 1.0
        if step < warm:
            return lo + (1 - lo) * (step + (lo == 0)) / warm
        t = min(1.0, (step - warm) / max(1, total - warm))
        return end + (1 - end) * 0.5 * (1 + math.cos(math.pi * t))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    return opt, sched


def batches(dataset: Any, plan: list[np.ndarray], workers: int, pin: bool) -> Any:
    """Batches of ``dataset`` in ``plan`` order, in this process or from loader workers."""
    if workers <= 0:
        for idx in plan:
            yield dataset[idx]
        return
    import torch

    loader = torch.utils.data.DataLoader(dataset, batch_size=None, sampler=plan, num_workers=workers,
                                         pin_memory=pin, prefetch_factor=4, persistent_workers=False)
    yield from loader


def predict(model: Any, dataset: Any, device: Any, batch_size: int = 256, amp: Any = None,
            channels_last: bool = False, workers: int = 0) -> tuple[np.ndarray, float]:
    """Network outputs (n, 6) for every item, and the seconds spent in the model (synchronized)."""
    import torch

    model.eval()
    n = len(dataset)
    out = np.empty((n, 6), np.float32)
    plan = [np.arange(s, min(n, s + batch_size)) for s in range(0, n, batch_size)]
    model_s = 0.0
    with torch.inference_mode():
        for x, _, i in batches(dataset, plan, workers, device.type == "cuda"):
            x = x.to(device, non_blocking=True)
            if channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            t = time.perf_counter()
            with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
                y = model(x)
            y = y.float().cpu().numpy()
            model_s += time.perf_counter() - t
            out[i.numpy()] = y
    return out, model_s


def _subset(n: int, k: int, seed: int) -> np.ndarray:
    if n <= k:
        return np.arange(n)
    return np.sort(np.random.default_rng([seed, 99]).choice(n, k, replace=False))


class _Monitor:
    """Per-epoch scores: validation loss and 1nn/3nn, fit-subset 1nn, test-subset D (tasks A and C)."""

    def __init__(self, cfg: TrainConfig, prep: Prepared, views_ds: Any, test_ds: Any | None,
                 test_true: dict[str, np.ndarray] | None) -> None:
        from learn.metrics import NearestGridPose

        self.cfg, self.prep = cfg, prep
        v = prep.views
        poses = prep.ds.poses.set_index("pose").loc[v["pose"].to_numpy()]
        ref_units = prep.grid.units(poses["x"].to_numpy(), poses["y"].to_numpy(), poses["yaw_deg"].to_numpy(),
                                    poses["pitch_deg"].to_numpy())
        self.matcher = NearestGridPose(prep.grid, ref_units, v["pose"].to_numpy())
        self.views_ds = views_ds
        self.val_idx = np.flatnonzero(v["role"].to_numpy() == "val")
        fit = np.flatnonzero(v["role"].to_numpy() == "fit")
        self.fit_idx = fit[_subset(len(fit), cfg.monitor_views, cfg.seed)]
        self.test_ds, self.test_true = test_ds, test_true

    def __call__(self, model: Any, device: Any, amp: Any) -> dict[str, Any]:
        import torch

        from learn.metrics import per_view

        cfg, prep = self.cfg, self.prep
        row: dict[str, Any] = {}
        label_pose = prep.views["label_pose"].to_numpy()
        for name, idx in (("val", self.val_idx), ("fit", self.fit_idx)):
            if len(idx) == 0:
                continue
            sub = _Indexed(self.views_ds, idx)
            out, _ = predict(model, sub, device, amp=amp, channels_last=cfg.channels_last)
            if name == "val":
                t = torch.from_numpy(prep.labels[idx])
                total, lp, lo = pose_loss(torch.from_numpy(out), t, cfg.loss, cfg.orientation_weight)
                row.update(val_loss=float(total), val_pos_loss=float(lp), val_ori_loss=float(lo))
            pred = prep.codec.decode(out)
            true = prep.codec.decode(prep.labels[idx])
            o = per_view(prep.grid, true, pred, self.matcher, label_pose[idx])
            row[f"{name}_1nn"] = float(o["nn1"].mean())
            row[f"{name}_3nn"] = float(o["nn3"].mean())
            row[f"{name}_xy_err_median_m"] = float(np.median(o["err_xy_m"]))
        if self.test_ds is not None and cfg.task != "B":
            out, _ = predict(model, self.test_ds, device, amp=amp, channels_last=cfg.channels_last)
            o = per_view(prep.grid, self.test_true, prep.codec.decode(out))
            row.update({"test_D<1_2d": float((o["d2"] < 1).mean()), "test_D<3_2d": float((o["d2"] < 3).mean()),
                        "test_D<1_4d": float((o["d4"] < 1).mean()), "test_D<3_4d": float((o["d4"] < 3).mean()),
                        "test_xy_err_median_m": float(np.median(o["err_xy_m"]))})
        return row


class _Indexed:
    """A view of a batch-indexed dataset restricted to ``idx``."""

    def __init__(self, base: Any, idx: np.ndarray) -> None:
        self.base, self.idx = base, np.asarray(idx, np.int64)

    def __len__(self) -> int:
        return len(self.idx)

    def __getitem__(self, i: Any) -> Any:
        import torch

        x, y, _ = self.base[self.idx[np.atleast_1d(i)]]
        return x, y, torch.from_numpy(np.atleast_1d(np.asarray(i, np.int64)))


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


def _versions() -> dict[str, str]:
    import torch

    return {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "platform": platform.platform()}


COMPARED = ("dataset", "task", "input", "arch", "epochs", "batch_size", "lr", "weight_decay", "optimizer",
            "schedule", "warmup", "loss", "orientation_weight", "orientation", "image_size", "val_fraction", "seed",
            "split_seed",
            "label_seed", "init")


def main(config: TrainConfig | dict[str, Any]) -> RunResult:
    """Train (or resume) one run; see the module doc. Returns a :class:`RunResult`."""
    import torch

    from learn import data as D
    from learn import ddp
    from learn.models import build_model, count_parameters

    t_start = time.perf_counter()
    cfg = config if isinstance(config, TrainConfig) else TrainConfig.from_dict(dict(config))
    cfg = TrainConfig(**asdict(cfg))  # never change the caller's object
    dist = ddp.init(cfg.device)  # one process unless launched by torchrun
    device = resolve_device(ddp.device_for(dist, cfg.device))
    cfg = resolve(cfg, device)
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    last_path, best_path = run_dir / "last.pt", run_dir / "best.pt"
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

    n_bytes = D.LeanViews.estimate_bytes(len(prep.views), prep.channels, prep.hw)
    cache = D.should_cache(cfg.cache, n_bytes)
    labels = prep.labels
    train_all = D.LeanViews(prep.ds, prep.views["view"].to_numpy(), labels, prep.channels, prep.factor,
                            cache=cache, progress=cfg.progress and dist.is_main)
    fit_idx = np.flatnonzero(prep.views["role"].to_numpy() == "fit")
    fit_ds = _Indexed(train_all, fit_idx)
    test_ds = test_true = None
    test_views = D.select_views(prep.ds, "test")
    if len(test_views) and cfg.task != "B" and cfg.monitor_views > 0:
        sub = test_views.iloc[_subset(len(test_views), cfg.monitor_views, cfg.seed)]
        test_ds = D.LeanViews(prep.ds, sub["view"].to_numpy(), None, prep.channels, prep.factor, cache=cache)
        test_true = {k: sub[k].to_numpy() for k in ("x", "y", "yaw_deg", "pitch_deg")}
    monitor = _Monitor(cfg, prep, train_all, test_ds, test_true)

    torch.manual_seed(cfg.seed)
    model = build_model(cfg.arch, len(prep.channels))
    init_from = None
    if cfg.init and resume_ckpt is None:
        ck = load_checkpoint(cfg.init)
        _check_init(ck, cfg.arch, prep.channels, cfg.orientation)
        model.load_state_dict(ck["model"])
        init_from = ck["path"]
    elif resume_ckpt is None:
        with torch.no_grad():  # start the head at the mean label: no epoch spent learning the offset
            model.fc.bias.copy_(torch.from_numpy(labels[fit_idx].mean(0)))
    model.to(device)
    if cfg.channels_last:
        model.to(memory_format=torch.channels_last)
    fwd = dist.wrap(model, device)  # DistributedDataParallel in a DDP job; ``model`` holds the weights
    fwd = torch.compile(fwd) if cfg.compile else fwd
    chunk_of = None if cache else train_all.chunk_of[fit_idx]
    steps = len(D.batch_plan(len(fit_idx), cfg.batch_size, cfg.seed, 0, chunk_of=chunk_of))
    opt, sched = build_optimizer(cfg, model, steps)
    scaler = torch.amp.GradScaler("cuda", enabled=amp == torch.float16)
    history: list[dict[str, Any]] = []
    start_epoch, best_val, best_epoch = 0, math.inf, None
    if resume_ckpt is not None:
        model.load_state_dict(resume_ckpt["model"])
        opt.load_state_dict(resume_ckpt["optimizer"])
        sched.load_state_dict(resume_ckpt["scheduler"])
        if resume_ckpt.get("scaler"):
            scaler.load_state_dict(resume_ckpt["scaler"])
        history = list(resume_ckpt["history"])
        start_epoch = int(resume_ckpt["epoch"])
        best_val = float(resume_ckpt.get("best_val", math.inf))
        best_epoch = resume_ckpt.get("best_epoch")
        init_from = resume_ckpt.get("init_from")
    select = cfg.select if cfg.select != "auto" else ("best" if cfg.task == "C" else "last")
    n_params = count_parameters(model)
    config_doc = {**asdict(cfg), "select_resolved": select, "device_resolved": str(device),
                  "amp_resolved": str(amp).replace("torch.", "") if amp else "off", "cache_resolved": cache,
                  "channels": list(prep.channels), "in_channels": len(prep.channels),
                  "image_hw": list(prep.hw), "stored_wh": list(D.store_size(prep.ds)), "factor": prep.factor,
                  "parameters": n_params, "n_train_views": len(prep.views), "n_fit": int(len(fit_idx)),
                  "n_val": int(len(prep.views) - len(fit_idx)), "n_test_views": int(len(test_views)),
                  "steps_per_epoch": steps, "aoi": prep.ds.meta["aoi"], "aoi_dir": prep.ds.meta.get("aoi_dir"),
                  "dataset_abs": str(Path(cfg.dataset).resolve()), "init_from": init_from,
                  "versions": _versions(), "command": " ".join(sys.argv)}
    if dist.enabled:
        config_doc["ddp"] = {"world_size": dist.world, "backend": dist.backend,
                             "batch_per_rank": cfg.batch_size / dist.world}
    if dist.is_main:
        if not (run_dir / "views.parquet").is_file() or resume_ckpt is None:
            atomic_write(run_dir / "views.parquet", prep.views.to_parquet)
        _write_history(run_dir, history)
        write_json(run_dir / "config.json", config_doc)  # last: a config.json means the run folder is whole

    ckpt_common = {"arch": cfg.arch, "channels": list(prep.channels), "orientation": cfg.orientation,
                   "image_hw": list(prep.hw), "aoi": {k: prep.ds.meta["aoi"][k] for k in ("origin", "size")},
                   "task": cfg.task, "config": asdict(cfg), "init_from": init_from}
    log = _Log(dist.is_main)
    log(f"{cfg.task}: {cfg.arch} ({n_params / 1e6:.2f} M params) on {device}, input {'+'.join(prep.channels)} "
        f"{prep.hw[1]}x{prep.hw[0]}, {len(fit_idx)} fit / {len(prep.views) - len(fit_idx)} val views"
        f"{' (cached)' if cache else ''}, {steps} steps/epoch"
        + (f", resuming after epoch {start_epoch}" if start_epoch else ""))
    ips_all: list[float] = []
    end_epoch = cfg.epochs if cfg.stop_after is None else min(cfg.epochs, start_epoch + cfg.stop_after)
    for epoch in range(start_epoch, end_epoch):
        model.train()
        plan = D.batch_plan(len(fit_idx), cfg.batch_size, cfg.seed, epoch, chunk_of=chunk_of)
        weights = None
        if dist.enabled:  # this rank's share of each global batch, and its loss weight
            plan, weights = dist.shard_plan(plan)
        bar = _bar(cfg.progress and dist.is_main, len(plan), f"epoch {epoch + 1}/{cfg.epochs}")
        sums = np.zeros(3)
        seen = 0
        t0 = time.perf_counter()
        for step, (x, y, _) in enumerate(batches(fit_ds, plan, cfg.workers, device.type == "cuda")):
            x = x.to(device, non_blocking=True)
            y = y.to(device, non_blocking=True)
            if cfg.channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
                out = fwd(x)
            total, lp, lo = pose_loss(out.float(), y, cfg.loss, cfg.orientation_weight)
            opt.zero_grad(set_to_none=True)
            scaler.scale(total if weights is None else total * weights[step]).backward()
            scaler.step(opt)
            scaler.update()
            sched.step()
            b = len(y)
            sums += np.array([total.item(), lp.item(), lo.item()]) * b
            seen += b
            if bar is not None:
                bar.update()
                bar.set_postfix(loss=f"{sums[0] / seen:.4f}", img_s=f"{seen / (time.perf_counter() - t0):.0f}")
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
                atomic_save(state, best_path)
            atomic_save({**state, "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                         "scaler": scaler.state_dict() if scaler.is_enabled() else None}, last_path)
            _write_history(run_dir, history)
        dist.barrier()  # the epoch's checkpoint is on disk for every rank
        ips_all.append(row["images_per_s"])
        log(_epoch_line(row, cfg.epochs))
    epochs_done = history[-1]["epoch"] if history else 0
    dist.close()
    if history and dist.is_main:
        try:
            from learn.plots import learning_curves

            learning_curves(history, run_dir / "curves.png", title=f"task {cfg.task}: {cfg.arch}, "
                            f"{'+'.join(prep.channels)}, {len(prep.views)} views, {cfg.orientation} target, "
                            f"w = {cfg.orientation_weight:g}")
        except Exception as exc:  # noqa: BLE001 - a plot must never lose a finished training
            log(f"warning: learning curves not drawn ({exc})")
    return RunResult(run_dir, epochs_done, cfg.epochs, best_epoch, None if best_epoch is None else best_val,
                     best_path if select == "best" and best_path.is_file() else last_path,
                     time.perf_counter() - t_start, float(np.median(ips_all)) if ips_all else None, history)


def _write_history(run_dir: Path, history: list[dict[str, Any]]) -> None:
    text = "".join(json.dumps(row) + "\n" for row in history)
    atomic_write(run_dir / "metrics.jsonl", lambda tmp: Path(tmp).write_text(text))


def _epoch_line(row: dict[str, Any], epochs: int) -> str:
    parts = [f"epoch {row['epoch']}/{epochs}", f"loss {row['train_loss']:.4f}"]
    if "val_loss" in row:
        parts.append(f"val {row['val_loss']:.4f}")
    for k in ("fit_1nn", "val_1nn", "test_D<1_2d", "test_D<3_2d"):
        if k in row:
            parts.append(f"{k} {row[k]:.3f}")
    parts.append(f"{row['images_per_s']:.0f} img/s")
    return ", ".join(parts)


class _Log:
    def __init__(self, on: bool) -> None:
        self.on = on

    def __call__(self, msg: str) -> None:
        if self.on:
            from tqdm import tqdm

            tqdm.write(msg, file=sys.stderr)


def _bar(on: bool, total: int, desc: str) -> Any:
    if not on:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="batch", leave=False, dynamic_ncols=True, file=sys.stderr)


def cli(argv: list[str] | None = None) -> int:
    """``python -m learn.train``: the same arguments as ``citygeo train``."""
    import argparse

    from learn.cli import add_train_arguments, run_train

    parser = argparse.ArgumentParser(prog="python -m learn.train", description=__doc__.splitlines()[0])
    add_train_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run_train(args)
    except CityGeoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli())
