"""Training throughput on the CPU: each speed lever against today's path, in one run; and the ResNet family.

    .venv/bin/python bench/train_throughput.py                  # the levers, on the demo's network and images
    .venv/bin/python bench/train_throughput.py --archs default  # also the ResNet family (model / loader / stream)
    python bench/train_throughput.py --device cuda --archs resnet50 --batch-size 256 --no-levers   # a GPU

**Levers** (the demo's setting: ``resnet18-w0.25``, edges+faces at 80x60). Every variant trains through
:mod:`learn.loop` (the loop ``citygeo train`` runs) on batches of the in-memory cache (:class:`learn.data.LeanViews`),
except ``today``: the loop as it was before issue 22 (batch 32, channels first, torch's per-parameter AdamW,
three ``.item()`` reads and a numpy sum after every step), kept here verbatim as the baseline. Each other
variant changes one thing, or (``new default``) combines what :mod:`learn.train` and the ``cpu`` preset now use.
For each: images/s, GFLOP/s (the network's forward + backward FLOPs per image, counted by torch's
``FlopCounterMode``, times images/s), its share of the machine's float32 matmul rate (``learn.runtime.matmul_gflops``,
2048² on the same threads, measured in the same rounds) and the speed-up over ``today``.

The measurements take turns, round after round, and each keeps its best round: on a shared machine the others'
load then hits all of them alike. ``compile`` reports its compile time apart (the first step); a machine without
a C++ compiler prints why it did not compile. The store is random images in the real format (throughput does
not depend on what the pixels show).

**Architectures** (``--archs``): training images/s on tensors already in memory ("model"), reading batches
through the cache ("loader") and by chunk reads with block shuffling ("stream"), and inference ms/image.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DEFAULT_ARCHS = ("resnet18-w0.25", "resnet18-w0.5", "resnet18", "resnet34", "resnet50")
DEMO = {"arch": "resnet18-w0.25", "input": "edges+faces", "size": "80x60"}


def make_store(root: Path, n: int, width: int, height: int) -> Path:
    import pandas as pd

    from render.store import POSES, RENDER_JSON, create_arrays

    rng = np.random.default_rng(0)
    g = create_arrays(root, n, width, height, overwrite=True)
    for s in range(0, n, 1024):
        k = min(n, s + 1024) - s
        g["edges"][s:s + k] = (rng.random((k, height, width)) < 0.05).astype(np.uint8)
        g["faces"][s:s + k] = (rng.random((k, height, width)) < 0.4).astype(np.uint8)
        g["depth"][s:s + k] = rng.integers(0, 65535, (k, height, width), dtype=np.uint16)
    pd.DataFrame({"pose": np.arange(n), "split": "train", "valid": True, "view": np.arange(n)}).to_parquet(
        root / POSES)
    (root / RENDER_JSON).write_text(json.dumps({"depth_far": 500.0, "aoi": {}}))
    return root


def timed_steps(step: Callable[[], int], seconds: float, sync: Callable[[], None]) -> float:
    """Images/s of ``step()`` (which returns the images it trained on) over about ``seconds`` after a warm-up step."""
    return timed(step, seconds, sync)[0]


def timed(step: Callable[[], int], seconds: float, sync: Callable[[], None]) -> tuple[float, float]:
    """(images per second, images per CPU-second of this process) of ``step()`` over about ``seconds``, after a
    warm-up step. On a machine others share, the CPU-time rate is the steadier one at one thread (the wall
    clock then also counts the others' time slices); at several threads it also counts OpenMP's spin-waiting."""
    step()
    sync()
    n, k, t0, c0 = 0, 0, time.perf_counter(), time.process_time()
    while True:
        n += step()
        k += 1
        sync()
        dt = time.perf_counter() - t0
        if dt >= seconds and k >= 3:
            return n / dt, n / max(time.process_time() - c0, 1e-9)


# -- the levers -----------------------------------------------------------------------------------------------

class Variant:
    """One way of training: a model, an optimizer and a batch source; ``run(k)`` trains ``k`` steps."""

    def __init__(self, name: str, args: argparse.Namespace, views: Any, *, batch: int = 32,
                 channels_last: bool = False, optimizer: str = "loop", host_work: bool = True,
                 threads: int | None = None, compile: bool = False, in_memory: bool = False) -> None:
        import torch

        from learn import data
        from learn.loop import Step, compile_model
        from learn.models import build_model
        from learn.optim import build_optimizer

        self.name, self.batch, self.threads, self.host_work = name, batch, threads, host_work
        self.views, self.in_memory = views, in_memory
        self.device = torch.device("cpu")
        torch.manual_seed(0)
        self.model = build_model(args.arch, views.in_channels)
        if channels_last:
            self.model.to(memory_format=torch.channels_last)
        cfg = argparse.Namespace(weight_decay=1e-4, optimizer="adamw", lr=1e-3, epochs=100, warmup=0.15,
                                 schedule="onecycle")
        self.opt, self.sched = build_optimizer(cfg, self.model, 1000, implementation=optimizer)
        self.scaler = torch.amp.GradScaler("cuda", enabled=False)
        self.channels_last = channels_last
        fwd, self.why_not = (compile_model(self.model, self.device) if compile else (self.model, None))
        self.step = Step(fwd, self.opt, self.sched, self.scaler, self.device, channels_last=channels_last,
                         loss="l2", orientation_weight=3.0, eager=self.model)
        self.compile_s: float | None = None
        self.epoch, self.plan = 0, []
        self.fixed = views[np.arange(batch)] if in_memory else None
        self._plan = lambda e: data.batch_plan(len(views), batch, 0, e)

    def next_batch(self) -> Any:
        if self.fixed is not None:
            return self.fixed
        if not self.plan:
            self.plan = list(self._plan(self.epoch))
            self.epoch += 1
        return self.views[self.plan.pop(0)]

    def run(self, k: int) -> int:
        """``k`` steps; the images trained on."""
        from learn.loop import train_epoch
        from learn.runtime import set_threads

        set_threads(self.threads)
        self.model.train()
        batches = [self.next_batch() for _ in range(k)] if not self.host_work else None
        if batches is not None:  # the new loop: losses summed on the device, read once
            _, seen = train_epoch(self.step, iter(batches))
            return seen
        seen = 0
        for _ in range(k):
            seen += legacy_step(self, *self.next_batch()[:2])
        return seen


def legacy_step(v: Variant, x: Any, y: Any) -> int:
    """One step of the loop as it was before issue 22 (learn/train.py), host work included."""
    import torch

    from learn.optim import pose_loss

    x = x.to(v.device, non_blocking=True)
    y = y.to(v.device, non_blocking=True)
    if v.channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    with torch.autocast(v.device.type, dtype=None, enabled=False):
        out = v.step.fwd(x)
    total, lp, lo = pose_loss(out.float(), y, "l2", 3.0)
    v.opt.zero_grad(set_to_none=True)
    v.scaler.scale(total).backward()
    v.scaler.step(v.opt)
    v.scaler.update()
    v.sched.step()
    b = len(y)
    v.sums = getattr(v, "sums", np.zeros(3)) + np.array([total.item(), lp.item(), lo.item()]) * b
    return b


def lever_table(args: argparse.Namespace, store: Path) -> dict[str, Any]:
    import torch

    from learn import data
    from learn.loop import compiler_available
    from learn.models import training_gflop_per_image
    from learn.runtime import auto_threads, matmul_gflops
    from render.store import open_dataset

    ds = open_dataset(store)
    channels = tuple(args.input.split("+"))
    labels = np.random.default_rng(1).random((args.views, 6)).astype(np.float32)
    views = data.LeanViews(ds, np.arange(args.views), labels, channels, cache=True)
    today_threads = args.threads or auto_threads()
    other = 1 if today_threads > 1 else min(2, os.cpu_count() or 1)
    new = {"batch": args.new_batch, "optimizer": "fused", "host_work": False,
           "channels_last": args.new_channels_last}
    specs: list[tuple[str, dict[str, Any]]] = [
        ("today (batch 32)", {}),
        ("channels_last", {"channels_last": True}),
        ("fused AdamW", {"optimizer": "fused"}),
        ("foreach AdamW", {"optimizer": "foreach"}),
        ("no per-step host work", {"host_work": False}),
        ("batches in memory", {"in_memory": True}),
        (f"{other} thread(s)", {"threads": other}),
        ("batch 64", {"batch": 64}),
        ("batch 128", {"batch": 128}),
        ("batch 256", {"batch": 256}),
        ("new default", new),
        ("new + channels_last", {**new, "channels_last": not args.new_channels_last}),
    ]
    if args.compile:
        specs.append(("new + torch.compile", {**new, "compile": True}))
    if args.variants:
        specs = [sp for i, sp in enumerate(specs) if i == 0 or any(k in sp[0] for k in args.variants)]
    variants = [Variant(name, args, views, **{"threads": today_threads, **kw}) for name, kw in specs]
    for v in variants:
        if v.why_not:
            print(f"# {v.name}: {v.why_not}", flush=True)
        if v.step.eager is not None and v.step.fwd is not v.model:  # compile on the first steps, timed apart
            t = time.perf_counter()
            v.run(2)
            v.compile_s = time.perf_counter() - t
            if v.step.fallback:
                print(f"# {v.name}: {v.step.fallback}", flush=True)
    best: dict[str, float] = {}
    best_cpu: dict[str, float] = {}
    peak = {"today": 0.0, "other": 0.0}
    per_round = args.seconds / args.rounds

    def sync() -> None:
        return None

    for _ in range(args.rounds):
        for v in variants:  # the matmul rate at both thread counts beside every measurement: the best is the peak
            peak["today"] = max(peak["today"], matmul_gflops(today_threads, seconds=0.2, rounds=1))
            peak["other"] = max(peak["other"], matmul_gflops(other, seconds=0.2, rounds=1))
            steps = max(1, int(round(64 / v.batch)))  # about 64 images a call, so every batch size times alike
            r, rc = timed(lambda v=v, steps=steps: v.run(steps), per_round, sync)
            best[v.name] = max(best.get(v.name, 0.0), r)
            best_cpu[v.name] = max(best_cpu.get(v.name, 0.0), rc)
    w, h = (int(s) for s in args.size.split("x"))
    fpi = training_gflop_per_image(args.arch, len(channels), (h, w)) * 1e9
    base, base_cpu = best[variants[0].name], best_cpu[variants[0].name]
    rows = []
    for v in variants:
        threads = v.threads or torch.get_num_threads()
        p = peak["today"] if threads == today_threads else peak["other"]
        gflops = best[v.name] * fpi / 1e9
        rows.append({"variant": v.name, "batch": v.batch, "threads": threads, "images_per_s": best[v.name],
                     "gflops": gflops, "matmul_gflops": p, "peak_share": gflops / p, "speedup": best[v.name] / base,
                     "images_per_cpu_s": best_cpu[v.name], "speedup_cpu": best_cpu[v.name] / base_cpu,
                     "compile_s": v.compile_s})
    info = {"arch": args.arch, "size": args.size, "input": args.input, "gflop_per_image": fpi / 1e9,
            "threads_today": today_threads, "matmul_gflops": peak, "compiler": compiler_available()}
    return {"info": info, "rows": rows}


def print_levers(res: dict[str, Any]) -> None:
    info = res["info"]
    print(f"levers: {info['arch']} {info['input']} {info['size']}, {info['gflop_per_image']:.4f} GFLOP per "
          f"training image (forward + backward); matmul 2048² float32: {info['matmul_gflops']['today']:.1f} "
          f"GFLOP/s at {info['threads_today']} thread(s), {info['matmul_gflops']['other']:.1f} at the other count")
    print(f"{'variant':24s} {'batch':>5s} {'thr':>3s} {'img/s':>7s} {'GFLOP/s':>7s} {'peak':>5s} {'x today':>7s} "
          f"{'img/cpu-s':>9s} {'x today':>7s}")
    for r in res["rows"]:
        extra = f"  (compile {r['compile_s']:.0f} s)" if r["compile_s"] else ""
        print(f"{r['variant']:24s} {r['batch']:5d} {r['threads']:3d} {r['images_per_s']:7.0f} {r['gflops']:7.1f} "
              f"{100 * r['peak_share']:4.0f}% {r['speedup']:7.2f} {r['images_per_cpu_s']:9.0f} "
              f"{r['speedup_cpu']:7.2f}{extra}", flush=True)
    print("peak: GFLOP/s over the matmul rate at the same threads; img/cpu-s: per CPU-second of this process "
          "(steadier on a shared machine at one thread)")


# -- the architectures ----------------------------------------------------------------------------------------

def bench_arch(arch: str, args: argparse.Namespace, store: Path, device: Any) -> dict[str, Any]:
    import torch

    from learn import data
    from learn.inference import batches
    from learn.models import build_model, count_parameters
    from learn.optim import pose_loss
    from learn.runtime import amp_dtype
    from render.store import open_dataset

    c = len(args.input.split("+"))
    w, h = args.width, args.height
    torch.manual_seed(0)
    model = build_model(arch, c).to(device)
    cl = args.channels_last if args.channels_last is not None else device.type == "cuda"
    if cl:
        model.to(memory_format=torch.channels_last)
    fwd = torch.compile(model) if args.compile else model
    amp = amp_dtype(args.amp, device)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    scaler = torch.amp.GradScaler("cuda", enabled=amp == torch.float16)
    b = args.batch_size

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    def train_on(x: Any, y: Any) -> int:
        x = x.to(device, non_blocking=True)
        y = y.to(device, non_blocking=True)
        if cl:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
            out = fwd(x)
        loss = pose_loss(out.float(), y)[0]
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()
        return len(y)

    model.train()
    xs = torch.rand(b, c, h, w).round()
    ys = torch.rand(b, 6)
    res = {"arch": arch, "params_M": count_parameters(model) / 1e6, "batch": b, "size": f"{w}x{h}"}
    steps = {"model": lambda: train_on(xs, ys)}

    ds = open_dataset(store)
    channels = tuple(args.input.split("+"))
    labels = np.random.default_rng(1).random((args.views, 6)).astype(np.float32)
    for mode, cache in (("loader", True), ("stream", False)):
        if mode == "stream" and not args.stream:
            continue
        views = data.LeanViews(ds, np.arange(args.views), labels, channels, cache=cache)
        chunk_of = None if cache else views.chunk_of
        state: dict[str, Any] = {"it": None, "epoch": 0}

        def next_batch(views: Any = views, chunk_of: Any = chunk_of, state: dict[str, Any] = state) -> Any:
            while True:
                if state["it"] is None:
                    plan = data.batch_plan(len(views), b, 0, state["epoch"], chunk_of=chunk_of)
                    state["it"] = batches(views, plan, args.workers, device.type == "cuda")
                    state["epoch"] += 1
                try:
                    return next(state["it"])
                except StopIteration:
                    state["it"] = None

        def step(next_batch: Callable[[], Any] = next_batch) -> int:
            x, y, _ = next_batch()
            return train_on(x, y)

        steps[mode] = step
    for _ in range(args.rounds):
        for mode, fn in steps.items():
            r = timed_steps(fn, args.seconds / args.rounds, sync)
            res[f"{mode}_img_s"] = max(res.get(f"{mode}_img_s", 0.0), r)
    for mode in steps:
        if mode != "model":
            res[f"{mode}_ratio"] = res[f"{mode}_img_s"] / res["model_img_s"]

    model.eval()
    xi = torch.rand(args.infer_batch, c, h, w).round().to(device)
    if cl:
        xi = xi.contiguous(memory_format=torch.channels_last)

    def infer() -> int:
        with torch.inference_mode(), torch.autocast(device.type, dtype=amp, enabled=amp is not None):
            fwd(xi)
        return args.infer_batch

    res["infer_ms_per_image"] = 1e3 / max(timed_steps(infer, args.seconds / args.rounds, sync)
                                          for _ in range(args.rounds))
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--no-levers", dest="levers", action="store_false", help="skip the levers table")
    p.add_argument("--arch", default=DEMO["arch"], help="the levers' network")
    p.add_argument("--new-batch", type=int, default=None, help="the new default's batch (default: the cpu preset's)")
    p.add_argument("--new-channels-last", type=lambda s: s.lower() in ("1", "true", "yes"), default=None,
                   help="the new default's memory format (default: learn.train's on the CPU)")
    p.add_argument("--variants", nargs="*", default=[], help="only the levers whose names hold one of these "
                   "(and today's path)")
    p.add_argument("--archs", nargs="*", default=[], help="also the ResNet family table ('default': "
                   + ", ".join(DEFAULT_ARCHS) + ")")
    p.add_argument("--size", default=None, help="images (default 80x60 for the levers, 160x120 for --archs)")
    p.add_argument("--input", default="edges+faces")
    p.add_argument("--batch-size", type=int, default=32, help="the --archs table's batch")
    p.add_argument("--infer-batch", type=int, default=64)
    p.add_argument("--views", type=int, default=2048, help="views in the benchmark store")
    p.add_argument("--seconds", type=float, default=None,
                   help="per measurement, all rounds together (default 4 for the levers, 6 for --archs)")
    p.add_argument("--rounds", type=int, default=3, help="turns of the measurements (each keeps its best)")
    p.add_argument("--device", default="auto")
    p.add_argument("--amp", default="auto", choices=("auto", "bf16", "fp16", "off"))
    p.add_argument("--channels-last", type=lambda s: s.lower() in ("1", "true", "yes"), default=None)
    p.add_argument("--compile", action="store_true", help="also torch.compile (levers: one more variant)")
    p.add_argument("--workers", type=int, default=0, help="loader worker processes")
    p.add_argument("--no-stream", dest="stream", action="store_false", help="skip the uncached store reads")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args(argv)
    if args.archs == ["default"]:
        args.archs = list(DEFAULT_ARCHS)

    import torch

    from learn.runtime import auto_threads, default_channels_last, resolve_device, set_threads
    from learn.training_presets import CPU_TRAIN

    device = resolve_device(args.device)
    if device.type == "cpu":
        set_threads(args.threads or auto_threads())
    else:
        torch.backends.cudnn.benchmark = True
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu x{torch.get_num_threads()}"
    info = {"device": name, "torch": torch.__version__, "amp": args.amp, "input": args.input,
            "load_avg_1min": round(os.getloadavg()[0], 2), "cores": os.cpu_count()}
    print(json.dumps(info), flush=True)
    if device.type == "cpu" and torch.get_num_threads() > 1 and info["load_avg_1min"] >= (info["cores"] or 1) - 0.5:
        print(f"# load {info['load_avg_1min']} on {info['cores']} cores: with {torch.get_num_threads()} threads the "
              "figures measure the contention (OpenMP threads wait for descheduled ones); compare at --threads 1, "
              "by the img/cpu-s column", flush=True)
    out: dict[str, Any] = {"info": info}
    with tempfile.TemporaryDirectory() as tmp:
        if args.levers and device.type == "cpu":
            lv = argparse.Namespace(**vars(args))
            lv.size = args.size or DEMO["size"]
            lv.seconds = args.seconds or 4.0
            lv.new_batch = args.new_batch or int(CPU_TRAIN["batch_size"])
            lv.new_channels_last = (default_channels_last(device) if args.new_channels_last is None
                                    else args.new_channels_last)
            w, h = (int(v) for v in lv.size.split("x"))
            store = make_store(Path(tmp) / f"levers{w}x{h}", args.views, w, h)
            res = lever_table(lv, store)
            print_levers(res)
            out["levers"] = res
        if args.archs:
            args.size = args.size or "160x120"
            args.seconds = args.seconds or 6.0
            args.width, args.height = (int(v) for v in args.size.split("x"))
            store = make_store(Path(tmp) / "bench", args.views, args.width, args.height)
            hdr = (f"{'arch':16s} {'params':>7s} {'model img/s':>11s} {'loader img/s':>12s} {'ratio':>5s} "
                   f"{'stream img/s':>12s} {'ratio':>5s} {'infer ms/img':>12s}")
            print(hdr, flush=True)
            rows = []
            for arch in args.archs:
                r = bench_arch(arch, args, store, device)
                rows.append(r)
                print(f"{arch:16s} {r['params_M']:6.2f}M {r['model_img_s']:11.1f} {r['loader_img_s']:12.1f} "
                      f"{r['loader_ratio']:5.2f} {r.get('stream_img_s', float('nan')):12.1f} "
                      f"{r.get('stream_ratio', float('nan')):5.2f} {r['infer_ms_per_image']:12.3f}", flush=True)
            out["archs"] = rows
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
