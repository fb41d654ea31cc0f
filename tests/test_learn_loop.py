"""The training loop's inner part (learn.loop), the optimizer implementations, the compile fallback and the
machine's matmul rate: fast paths that must give the numbers of the plain ones."""

from __future__ import annotations

import argparse
import logging

import numpy as np
import pytest
import torch

from learn import loop, runtime
from learn.loop import Step, compile_model, train_epoch
from learn.models import build_model, training_gflop_per_image
from learn.optim import build_optimizer, pose_loss

SETTINGS = argparse.Namespace(weight_decay=1e-4, optimizer="adamw", lr=3e-3, epochs=2, warmup=0.15,
                              schedule="onecycle")


def batches(n: int = 6, b: int = 8, seed: int = 0) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    gen = torch.Generator().manual_seed(seed)
    return [(torch.rand(b, 2, 24, 32, generator=gen).round(), torch.rand(b, 6, generator=gen), torch.arange(b))
            for _ in range(n)]


def fresh(implementation: str = "fused", channels_last: bool = False) -> tuple[torch.nn.Module, Step]:
    torch.manual_seed(0)
    model = build_model("resnet18-w0.25", 2)
    if channels_last:
        model.to(memory_format=torch.channels_last)
    opt, sched = build_optimizer(SETTINGS, model, 3, implementation=implementation)
    scaler = torch.amp.GradScaler("cuda", enabled=False)
    return model, Step(model, opt, sched, scaler, torch.device("cpu"), channels_last=channels_last,
                       orientation_weight=3.0)


def legacy(model: torch.nn.Module, implementation: str, data: list) -> np.ndarray:
    """The loop as learn.train ran it before: a host read of the three losses after every step."""
    opt, sched = build_optimizer(SETTINGS, model, 3, implementation=implementation)
    sums = np.zeros(3)
    for x, y, _ in data:
        total, lp, lo = pose_loss(model(x).float(), y, "l2", 3.0)
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        sched.step()
        sums += np.array([total.item(), lp.item(), lo.item()]) * len(y)
    return sums


def same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.parametrize("implementation", ["fused", "loop"])
def test_epoch_sums_and_weights_equal_the_per_step_reads(implementation):
    """Losses summed on the device and read once give the per-step .item() figures bit for bit."""
    data = batches()
    model, step = fresh(implementation)
    model.train()
    sums, seen = train_epoch(step, iter(data))
    torch.manual_seed(0)
    ref = build_model("resnet18-w0.25", 2).train()
    ref_sums = legacy(ref, implementation, data)
    assert seen == 48
    assert sums.dtype == np.float64 and np.array_equal(sums, ref_sums)
    assert same_weights(model, ref)
    assert sums[0] > 0 and np.isclose(sums[0], sums[1] + 3.0 * sums[2])


def test_fused_optimizer_follows_the_loop_closely():
    """The fused AdamW is a faster route to the same update: the same losses and, after an epoch, weights that
    agree to float noise (Adam turns a rounding-level gradient difference on a near-zero gradient into up to an
    lr-sized step, so the test compares the whole update, not single elements)."""
    data = batches()
    fused_model, fused = fresh("fused")
    loop_model, looped = fresh("loop")
    start = torch.cat([p.detach().flatten().clone() for p in fused_model.parameters()])
    assert fused.opt.defaults["fused"] is True and not looped.opt.defaults["fused"]
    a, _ = train_epoch(fused, iter(data))
    b, _ = train_epoch(looped, iter(data))
    assert np.allclose(a, b, rtol=1e-4)
    wa = torch.cat([p.detach().flatten() for p in fused_model.parameters()])
    wb = torch.cat([p.detach().flatten() for p in loop_model.parameters()])
    assert (wa - start).norm() > 0
    assert (wa - wb).norm() < 0.02 * (wa - start).norm()


def test_channels_last_trains_to_the_same_losses():
    data = batches(n=3)
    _, nchw = fresh("fused")
    _, cl = fresh("fused", channels_last=True)
    a, _ = train_epoch(nchw, iter(data))
    b, _ = train_epoch(cl, iter(data))
    assert np.allclose(a, b, rtol=1e-4)


def test_step_weights_scale_the_gradient_not_the_reported_loss():
    """A DDP rank's loss weight scales its gradient (Adam's first moment) but not the losses the epoch reports."""
    data = batches(n=1)
    _, plain = fresh()
    _, halved = fresh()
    a, _ = train_epoch(plain, iter(data))
    b, _ = train_epoch(halved, iter(data), weights=[0.5])
    assert np.array_equal(a, b)
    m_plain = plain.opt.state_dict()["state"][0]["exp_avg"]
    m_half = halved.opt.state_dict()["state"][0]["exp_avg"]
    assert m_plain.abs().sum() > 0 and torch.allclose(m_half, 0.5 * m_plain, rtol=1e-5, atol=1e-9)


def test_progress_bar_postfix_is_set_every_few_steps():
    class Bar:
        def __init__(self):
            self.updates, self.postfixes = 0, []

        def update(self):
            self.updates += 1

        def set_postfix(self, refresh=True, **kw):
            assert refresh is False
            self.postfixes.append(kw)

    bar = Bar()
    _, step = fresh()
    train_epoch(step, iter(batches(n=loop.POSTFIX_EVERY * 2 + 1, b=2)), bar=bar)
    assert bar.updates == loop.POSTFIX_EVERY * 2 + 1 and len(bar.postfixes) == 2
    assert float(bar.postfixes[0]["loss"]) > 0 and float(bar.postfixes[0]["img_s"]) > 0


def test_empty_epoch():
    _, step = fresh()
    sums, seen = train_epoch(step, iter([]))
    assert seen == 0 and not sums.any()


def test_no_compiler_means_eager(monkeypatch):
    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setenv("PATH", "/nonexistent")
    assert loop.compiler_available() is None
    model = build_model("resnet18-w0.25", 2)
    fwd, why = compile_model(model, torch.device("cpu"))
    assert fwd is model and "no C++ compiler" in why


def test_a_failing_compiled_forward_falls_back_to_eager(caplog):
    model, step = fresh()
    calls = []

    def broken(x):
        calls.append(len(x))
        raise RuntimeError("inductor: C++ compile error")

    step.fwd, step.eager = broken, model
    data = batches(n=2)
    with caplog.at_level(logging.WARNING, logger="citygeo"):
        sums, seen = train_epoch(step, iter(data))
    assert calls == [8] and step.fwd is model and seen == 16 and np.isfinite(sums).all()
    assert "torch.compile failed" in step.fallback and "training eagerly" in caplog.text
    torch.manual_seed(0)
    ref = build_model("resnet18-w0.25", 2).train()
    assert np.array_equal(sums, legacy(ref, "fused", data))  # the fallback lost no step


def test_unknown_optimizer_implementation():
    with pytest.raises(ValueError, match="fused, foreach, loop"):
        build_optimizer(SETTINGS, build_model("resnet18-w0.25", 1), 3, implementation="fast")


def test_matmul_rate_and_training_flops():
    before = torch.get_num_threads()
    rate = runtime.matmul_gflops(1, n=256, seconds=0.05, rounds=2)
    assert 0.1 < rate < 10_000
    assert torch.get_num_threads() == before  # the caller's thread count is restored
    g = training_gflop_per_image("resnet18-w0.25", 2, (60, 80))
    assert 0.07 < g < 0.08  # the 0.074 GFLOP per 80x60 image
    assert training_gflop_per_image("resnet18-w0.25", 2, (30, 40)) < g / 3
