"""Training on several processes with ``torch.distributed`` (DistributedDataParallel), for :mod:`learn.train`.

**Launch.** ``torchrun`` starts the processes and sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``LOCAL_WORLD_SIZE``, ``MASTER_ADDR`` and ``MASTER_PORT``; :func:`init` reads them, so the same command
trains on one process (plain ``python -m learn``) or many::

    torchrun --nproc-per-node 2 -m learn DATASET -o RUN ...            # one machine
    torchrun --nnodes 2 --node-rank 0 --nproc-per-node 4 \\
             --rdzv-backend c10d --rdzv-endpoint HOST:29400 -m learn ...  # on each node
    citygeo train --ddp 2 DATASET -o RUN ...    # the same as the first line (re-executed under torchrun)

**Backend.** ``gloo`` on the CPU, ``nccl`` on GPUs (each process takes ``cuda:LOCAL_RANK``); the
``CITYGEO_DDP_BACKEND`` environment variable overrides the choice.

**Data.** Every process draws the same epoch plan of *global* batches (``learn.data.batch_plan``, fixed by
seed and epoch) and takes its contiguous share of each batch (:meth:`Dist.shard`, a
``DistributedSampler`` that keeps the global batch): ``--batch-size`` stays the global batch, the steps
per epoch and the learning-rate schedule are those of one process, and each share's loss is weighted by
its size so the averaged gradient is the global batch's mean gradient. Batch normalization sees each
process's share (statistics of ``batch/N`` images) on the CPU; on GPUs the layers become
``SyncBatchNorm`` (statistics of the global batch; ``CITYGEO_DDP_SYNC_BN=0`` turns it off). A DDP run
therefore follows the one-process loss curve exactly on GPUs up to reduction order, and within batch-norm
noise on the CPU.

**Writes.** Only rank 0 writes the run folder (config, views, checkpoints, ``metrics.jsonl``, curves) and
scores the monitoring sets; the epoch's training losses and images/s are summed over all ranks first
(:meth:`Dist.all_reduce_sum`), so ``metrics.jsonl`` reports the whole job.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import numpy as np

from citygeo.errors import CityGeoError

ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK")
DEFAULT_TIMEOUT_S = 1800.0


def launched_by_torchrun() -> bool:
    """Whether this process was started by ``torchrun`` (or another launcher setting its variables)."""
    return all(k in os.environ for k in ENV)


@dataclass
class Dist:
    """This process's place in the job; a one-process job when ``world == 1``."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    local_world: int = 1
    backend: str | None = None

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def shard(self, batch: np.ndarray) -> tuple[np.ndarray, float]:
        """This rank's contiguous share of a global batch, and the loss weight ``len(share) * world / len(batch)``."""
        batch = np.asarray(batch)
        if not self.enabled:
            return batch, 1.0
        if len(batch) < self.world:
            raise CityGeoError(f"a batch of {len(batch)} views cannot be shared by {self.world} processes; "
                               "raise --batch-size or use fewer processes")
        lo, hi = (len(batch) * self.rank) // self.world, (len(batch) * (self.rank + 1)) // self.world
        return batch[lo:hi], (hi - lo) * self.world / len(batch)

    def shard_plan(self, plan: list[np.ndarray]) -> tuple[list[np.ndarray], list[float]]:
        """:meth:`shard` over an epoch plan: (shares, weights)."""
        shares = [self.shard(b) for b in plan]
        return [s for s, _ in shares], [w for _, w in shares]

    def all_reduce_sum(self, values: Any) -> np.ndarray:
        """Element-wise sum over all ranks (float64); the values themselves in a one-process job."""
        arr = np.asarray(values, np.float64)
        if not self.enabled:
            return arr
        import torch
        import torch.distributed as dist

        t = torch.from_numpy(arr.copy())
        if self.backend == "nccl":
            t = t.cuda()
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return t.cpu().numpy()

    def all_reduce_max(self, value: float) -> float:
        if not self.enabled:
            return float(value)
        import torch
        import torch.distributed as dist

        t = torch.tensor([float(value)], dtype=torch.float64)
        if self.backend == "nccl":
            t = t.cuda()
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return float(t.item())

    def broadcast(self, obj: Any) -> Any:
        """Rank 0's ``obj`` on every rank (picklable objects)."""
        if not self.enabled:
            return obj
        import torch.distributed as dist

        box = [obj]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def barrier(self) -> None:
        if self.enabled:
            import torch.distributed as dist

            if self.backend == "nccl":
                import torch

                dist.barrier(device_ids=[torch.cuda.current_device()])
            else:
                dist.barrier()

    def wrap(self, model: Any, device: Any) -> Any:
        """``model`` in DistributedDataParallel (SyncBatchNorm on GPUs); the model itself in one process."""
        if not self.enabled:
            return model
        import torch

        if device.type == "cuda" and os.environ.get("CITYGEO_DDP_SYNC_BN", "1") != "0":
            model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        ids = [device.index] if device.type == "cuda" else None
        return torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)

    def close(self) -> None:
        if self.enabled:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()


def device_for(dist: Dist, requested: str) -> str:
    """The device name each process uses: ``cuda:LOCAL_RANK`` for CUDA requests in a DDP job."""
    name = (requested or "auto").lower()
    if not dist.enabled:
        return name
    import torch

    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if torch.cuda.device_count() < dist.local_world:
            raise CityGeoError(f"{dist.local_world} processes on this machine but {torch.cuda.device_count()} "
                               "CUDA devices; use --nproc-per-node at most the number of GPUs")
        return f"cuda:{dist.local_rank}"
    return name


def init(device: str = "auto", timeout_s: float = DEFAULT_TIMEOUT_S) -> Dist:
    """Join the job torchrun started (a one-process :class:`Dist` when not launched by torchrun)."""
    if not launched_by_torchrun():
        return Dist()
    try:
        world = int(os.environ["WORLD_SIZE"])
        rank = int(os.environ["RANK"])
        local_rank = int(os.environ["LOCAL_RANK"])
        local_world = int(os.environ.get("LOCAL_WORLD_SIZE", world))
    except ValueError as exc:
        raise CityGeoError(f"bad torchrun environment ({exc})") from None
    if world <= 1:
        return Dist(rank, world, local_rank, local_world)
    import torch
    import torch.distributed as dist

    if not dist.is_available():
        raise CityGeoError("this torch build has no torch.distributed; install a build with distributed support")
    cuda = (device or "auto").lower().startswith("cuda") or (device in (None, "auto") and torch.cuda.is_available())
    backend = os.environ.get("CITYGEO_DDP_BACKEND") or ("nccl" if cuda else "gloo")
    if backend == "nccl" and not dist.is_nccl_available():
        raise CityGeoError("the nccl backend is not available in this torch build; set CITYGEO_DDP_BACKEND=gloo")
    if cuda:
        torch.cuda.set_device(local_rank)
    try:
        dist.init_process_group(backend, timeout=timedelta(seconds=timeout_s))
    except Exception as exc:  # noqa: BLE001 - rendezvous failures come in many types
        raise CityGeoError(f"rank {rank}: cannot join the torch.distributed job at "
                           f"{os.environ.get('MASTER_ADDR')}:{os.environ.get('MASTER_PORT')} ({exc})") from exc
    return Dist(rank, world, local_rank, local_world, backend)


def cpu_threads(dist: Dist, threads: int | None) -> int | None:
    """Torch CPU threads per process: the cores shared among this machine's processes unless given."""
    if threads or not dist.enabled:
        return threads
    return max(1, (os.cpu_count() or 1) // max(1, dist.local_world))


def torchrun_command(nproc: int, module_args: list[str]) -> list[str]:
    """``torchrun --standalone --nproc-per-node N -m learn ARGS`` for this Python."""
    try:
        import torch.distributed.run  # noqa: F401
    except ImportError as exc:
        raise CityGeoError(f"torchrun is not available: this torch has no torch.distributed.run ({exc})") from None
    exe = shutil.which("torchrun")
    launcher = [exe] if exe and os.path.dirname(exe) == os.path.dirname(sys.executable) else \
        [sys.executable, "-m", "torch.distributed.run"]
    return [*launcher, "--standalone", f"--nproc-per-node={nproc}", "-m", "learn", *module_args]


def is_rank_zero() -> bool:
    """Whether this process is rank 0 of its job (or not in a launched job at all)."""
    return os.environ.get("RANK", "0") == "0"


FLAGS_TRUE = {"compile": "--compile", "resume": "--resume"}


def train_argv(cfg: dict[str, Any]) -> list[str]:
    """``python -m learn`` arguments that parse back to the training settings ``cfg`` (``--preset none``
    where ``cfg`` names no preset: its unset keys are the built-in defaults, as in :func:`learn.train.train_run`)."""
    argv = [str(cfg["dataset"]), "-o", str(cfg["run_dir"])]
    if cfg.get("preset") is None:
        argv += ["--preset", "none"]
    for key, value in cfg.items():
        if key in ("dataset", "run_dir") or value is None:
            continue
        if key in FLAGS_TRUE:
            argv += [FLAGS_TRUE[key]] if value else []
        elif key == "channels_last":
            argv += ["--channels-last" if value else "--no-channels-last"]
        elif key == "progress":
            argv += [] if value else ["--no-progress"]
        else:
            argv += [f"--{key.replace('_', '-')}", str(value)]
    return argv


def relaunch(nproc: int, module_args: list[str]) -> int:
    """Run ``python -m learn ARGS`` under torchrun with ``nproc`` processes here; its exit status."""
    if nproc < 1:
        raise CityGeoError(f"--ddp {nproc}: at least one process")
    cmd = torchrun_command(nproc, module_args)
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // nproc)))
    try:
        return subprocess.call(cmd, env=env)
    except OSError as exc:
        raise CityGeoError(f"cannot start torchrun ({exc})") from exc
