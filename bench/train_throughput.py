"""Training and inference throughput of the ResNet family, with and without the data loader in the loop.

    .venv/bin/python bench/train_throughput.py                       # CPU, the default architectures
    python bench/train_throughput.py --device cuda --archs resnet50 --batch-size 256   # a GPU

For each architecture: training images/s on tensors already in memory ("model"), training images/s
reading batches from a dataset store through :class:`learn.data.LeanViews` ("loader": the in-memory
cache, and "stream": chunk reads with block shuffling), and inference ms/image (model only, batches of
``--infer-batch``). The loader must not be the bottleneck: loader/model should be at least 0.9.
Each measurement runs for about ``--seconds`` after a warm-up, in ``--rounds`` turns that alternate
with the other measurements (each keeps its best turn, so others' load on a shared machine biases none).
The store is random images in the real format (throughput does not depend on what the pixels show).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DEFAULT_ARCHS = ("resnet18-w0.25", "resnet18-w0.5", "resnet18", "resnet34", "resnet50")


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


def timed_steps(step, batch: int, seconds: float, sync) -> float:
    """Images/s of ``step()`` over about ``seconds`` after two warm-up steps."""
    step()
    step()
    sync()
    n, t0 = 0, time.perf_counter()
    while True:
        step()
        n += 1
        sync()
        dt = time.perf_counter() - t0
        if dt >= seconds and n >= 3:
            return n * batch / dt


def bench_arch(arch: str, args: argparse.Namespace, store: Path, device) -> dict:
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

    def train_on(x, y) -> None:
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
        state = {"it": None, "epoch": 0}

        def next_batch(views=views, chunk_of=chunk_of, state=state):
            while True:
                if state["it"] is None:
                    plan = data.batch_plan(len(views), b, 0, state["epoch"], chunk_of=chunk_of)
                    state["it"] = batches(views, plan, args.workers, device.type == "cuda")
                    state["epoch"] += 1
                try:
                    return next(state["it"])
                except StopIteration:
                    state["it"] = None

        def step(next_batch=next_batch) -> None:
            x, y, _ = next_batch()
            train_on(x, y)

        steps[mode] = step
    # the measurements take turns, round after round, and each keeps its best round: on a shared machine
    # the others' load then hits all of them alike instead of whichever happened to run at a busy moment
    for _ in range(args.rounds):
        for mode, step in steps.items():
            r = timed_steps(step, b, args.seconds / args.rounds, sync)
            res[f"{mode}_img_s"] = max(res.get(f"{mode}_img_s", 0.0), r)
    for mode in steps:
        if mode != "model":
            res[f"{mode}_ratio"] = res[f"{mode}_img_s"] / res["model_img_s"]

    model.eval()
    xi = torch.rand(args.infer_batch, c, h, w).round().to(device)
    if cl:
        xi = xi.contiguous(memory_format=torch.channels_last)

    def infer() -> None:
        with torch.inference_mode(), torch.autocast(device.type, dtype=amp, enabled=amp is not None):
            fwd(xi)

    res["infer_ms_per_image"] = 1e3 / max(timed_steps(infer, args.infer_batch, args.seconds / args.rounds, sync)
                                          for _ in range(args.rounds))
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--archs", nargs="+", default=list(DEFAULT_ARCHS))
    p.add_argument("--size", default="160x120")
    p.add_argument("--input", default="edges+faces")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--infer-batch", type=int, default=64)
    p.add_argument("--views", type=int, default=2048, help="views in the benchmark store")
    p.add_argument("--seconds", type=float, default=6.0, help="per measurement, all rounds together")
    p.add_argument("--rounds", type=int, default=3, help="turns of the measurements (each keeps its best)")
    p.add_argument("--device", default="auto")
    p.add_argument("--amp", default="auto", choices=("auto", "bf16", "fp16", "off"))
    p.add_argument("--channels-last", type=lambda s: s.lower() in ("1", "true", "yes"), default=None)
    p.add_argument("--compile", action="store_true")
    p.add_argument("--workers", type=int, default=0, help="loader worker processes")
    p.add_argument("--no-stream", dest="stream", action="store_false", help="skip the uncached store reads")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args(argv)
    args.width, args.height = (int(v) for v in args.size.split("x"))

    import torch

    from learn.runtime import auto_threads, resolve_device, set_threads

    device = resolve_device(args.device)
    if device.type == "cpu":
        set_threads(args.threads or auto_threads())
    else:
        torch.backends.cudnn.benchmark = True
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu x{torch.get_num_threads()}"
    info = {"device": name, "torch": torch.__version__, "amp": args.amp, "input": args.input,
            "load_avg_1min": round(os.getloadavg()[0], 2), "cores": os.cpu_count()}
    print(json.dumps(info))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        store = make_store(Path(tmp) / "bench", args.views, args.width, args.height)
        hdr = (f"{'arch':16s} {'params':>7s} {'model img/s':>11s} {'loader img/s':>12s} {'ratio':>5s} "
               f"{'stream img/s':>12s} {'ratio':>5s} {'infer ms/img':>12s}")
        print(hdr, flush=True)
        for arch in args.archs:
            r = bench_arch(arch, args, store, device)
            rows.append(r)
            print(f"{arch:16s} {r['params_M']:6.2f}M {r['model_img_s']:11.1f} {r['loader_img_s']:12.1f} "
                  f"{r['loader_ratio']:5.2f} {r.get('stream_img_s', float('nan')):12.1f} "
                  f"{r.get('stream_ratio', float('nan')):5.2f} {r['infer_ms_per_image']:12.3f}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"info": info, "results": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
