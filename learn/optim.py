"""The optimization of a training run: the pose loss, the optimizer (with weight-decay groups), the schedule.

Loss: ``mean(||p - p'|| + ||o - o'||)``, the Euclidean (ℓ2) norms of the position and orientation errors
with no weighting, as in the paper (PoseNet's form); ``loss="mse"`` uses squared errors instead.
"""

from __future__ import annotations

import math
from typing import Any

LOSSES = ("l2", "mse")
OPTIMIZERS = ("adamw", "adam")
SCHEDULES = ("onecycle", "cosine", "constant")
IMPLEMENTATIONS = ("fused", "foreach", "loop")


def pose_loss(pred: Any, target: Any, kind: str = "l2", orientation_weight: float = 1.0) -> tuple[Any, Any, Any]:
    """(total, position, orientation) losses, batch means; total = position + weight * orientation."""
    dp, do = pred[:, :2] - target[:, :2], pred[:, 2:] - target[:, 2:]
    if kind == "mse":
        lp, lo = (dp * dp).sum(1), (do * do).sum(1)
    else:
        lp, lo = dp.norm(dim=1), do.norm(dim=1)
    lp, lo = lp.mean(), lo.mean()
    return lp + orientation_weight * lo, lp, lo


def build_optimizer(cfg: Any, model: Any, steps_per_epoch: int, implementation: str = "fused") -> tuple[Any, Any]:
    """(optimizer, LambdaLR schedule) of ``cfg`` (a :class:`learn.train.TrainConfig`) for ``steps_per_epoch``.

    ``implementation``: ``fused`` (one kernel for all parameters; on 2 CPU cores about 5x faster than the
    per-parameter loop on the demo network, see ``bench/train_throughput.py``), ``foreach`` or ``loop`` (torch's
    default on the CPU). Where torch cannot fuse (an old version, a device without the kernel) it loops.
    """
    import torch

    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"optimizer implementation {implementation!r}: use {', '.join(IMPLEMENTATIONS)}")

    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (no_decay if p.ndim <= 1 or name.endswith(".bias") else decay).append(p)
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    opt_cls = torch.optim.AdamW if cfg.optimizer == "adamw" else torch.optim.Adam
    kw = {"fused": True} if implementation == "fused" else {"foreach": implementation == "foreach"}
    try:
        opt = opt_cls(groups, lr=cfg.lr, **kw)
    except (RuntimeError, TypeError, ValueError):  # no fused kernel for these parameters here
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
