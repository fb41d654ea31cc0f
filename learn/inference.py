"""Running a network over lean images: batches (in this process or from loader workers), predictions,
and restricted views of a dataset."""

from __future__ import annotations

import time
from typing import Any

import numpy as np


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


def subset(n: int, k: int, seed: int) -> np.ndarray:
    """``k`` of ``n`` indices (sorted), drawn from ``seed``; all of them when ``n <= k``."""
    if n <= k:
        return np.arange(n)
    return np.sort(np.random.default_rng([seed, 99]).choice(n, k, replace=False))


class Indexed:
    """A view of a batch-indexed dataset restricted to ``idx``."""

    def __init__(self, base: Any, idx: np.ndarray) -> None:
        self.base, self.idx = base, np.asarray(idx, np.int64)

    def __len__(self) -> int:
        return len(self.idx)

    def __getitem__(self, i: Any) -> Any:
        import torch

        x, y, _ = self.base[self.idx[np.atleast_1d(i)]]
        return x, y, torch.from_numpy(np.atleast_1d(np.asarray(i, np.int64)))
