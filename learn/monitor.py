"""What a training run scores after each epoch (the learning curves' data in ``metrics.jsonl``).

:class:`Monitor`: validation loss and 1nn/3nn, 1nn on a subset of the fit views, D<1/D<3 on a subset of the
mid-point views (tasks A and C); :func:`epoch_line`: the epoch's one log line.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from learn.inference import Indexed, predict, subset
from learn.metrics import NearestGridPose, per_view
from learn.optim import pose_loss


class Monitor:
    """Per-epoch scores: validation loss and 1nn/3nn, fit-subset 1nn, test-subset D (tasks A and C)."""

    def __init__(self, cfg: Any, prep: Any, views_ds: Any, test_ds: Any | None,
                 test_true: dict[str, np.ndarray] | None) -> None:
        self.cfg, self.prep = cfg, prep
        v = prep.views
        poses = prep.ds.poses.set_index("pose").loc[v["pose"].to_numpy()]
        ref_units = prep.grid.units(poses["x"].to_numpy(), poses["y"].to_numpy(), poses["yaw_deg"].to_numpy(),
                                    poses["pitch_deg"].to_numpy())
        self.matcher = NearestGridPose(prep.grid, ref_units, v["pose"].to_numpy())
        self.views_ds = views_ds
        self.val_idx = np.flatnonzero(v["role"].to_numpy() == "val")
        fit = np.flatnonzero(v["role"].to_numpy() == "fit")
        self.fit_idx = fit[subset(len(fit), cfg.monitor_views, cfg.seed)]
        self.test_ds, self.test_true = test_ds, test_true

    def __call__(self, model: Any, device: Any, amp: Any) -> dict[str, Any]:
        import torch

        cfg, prep = self.cfg, self.prep
        row: dict[str, Any] = {}
        label_pose = prep.views["label_pose"].to_numpy()
        for name, idx in (("val", self.val_idx), ("fit", self.fit_idx)):
            if len(idx) == 0:
                continue
            sub = Indexed(self.views_ds, idx)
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


def epoch_line(row: dict[str, Any], epochs: int) -> str:
    """The one status line of an epoch: losses, the monitor's scores, images/s."""
    parts = [f"epoch {row['epoch']}/{epochs}", f"loss {row['train_loss']:.4f}"]
    if "val_loss" in row:
        parts.append(f"val {row['val_loss']:.4f}")
    for k in ("fit_1nn", "val_1nn", "test_D<1_2d", "test_D<3_2d"):
        if k in row:
            parts.append(f"{k} {row[k]:.3f}")
    parts.append(f"{row['images_per_s']:.0f} img/s")
    return ", ".join(parts)
