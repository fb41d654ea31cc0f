"""Benchmark: rendering lean images of the embedded Berlin tile (8,827 triangles) at 160x120.

Measures, in one run and on the same views (training poses of the whole tile, evenly spread):

(a) the raw Mitsuba trace in the fastest batched ways the library allows: a wavefront of rays built in
    the kernel from per-view camera arrays and ``Scene.ray_intersect_preliminary`` (distance and
    primitive index, evaluated), and the ``batch`` sensor with the ``aov`` integrator (``mi.render``);
(b) the full ``citygeo render`` path, :func:`render.run.render_aoi`: trace, lean images, validity, zarr writes;
(c) a second ray caster as the baseline: Embree through trimesh (``intersects_first``) on the same rays.

(a) and (b) alternate over ``--rounds`` rounds and the medians are reported, since other processes may
share the CPU; the load average before and after is reported too. Under contention wall-clock rates say
more about the scheduler than about the code, so the process CPU time per view (all threads) of (a) and of
(b)'s render loop is reported too, and ``b_over_a_cpu`` is their ratio; (b)'s CPU time is split into the
lean-image kernels and the writer thread (codecs and chunk files) as ``render.json`` records them.
Memory: (b) is also run in fresh processes for ``--views / 4`` and ``--views`` views; their peak RSS and
their RSS after the first and the last chunk should be about the same (streamed, not held; the peak is
mostly the pose table read at the start). Run: ``.venv/bin/python bench/render_throughput.py [--views N]
[--rounds R]``; results are printed as JSON and written to ``bench/out/render_throughput.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from citygeo.settings import BERLIN_SAMPLE  # noqa: E402 - after the path insert

SAMPLE = BERLIN_SAMPLE
OUT = ROOT / "bench" / "out"


def build_aoi(path: Path) -> Path:
    """The whole tile as one AOI (paper preset, 20 m grid); reused when already built from the same file."""
    from citygeo.aoi import GridOptions, build_aoi
    from citygeo.io import sha256
    from citygeo.load import load_city

    meta = path / "aoi.json"
    if meta.is_file() and json.loads(meta.read_text())["sources"][0]["sha256"] == sha256(SAMPLE):
        return path
    city = load_city(SAMPLE)
    x0, y0, x1, y1 = city.extent()
    build_aoi([SAMPLE], path, center_xy=((x0 + x1) / 2, (y0 + y1) / 2), size_m=(x1 - x0, y1 - y0),
              options=GridOptions(preset="paper", step=20.0))
    return path


def median(xs: list[float]) -> float:
    return float(np.median(xs))


def run_full(aoi: Path, views: int, batch: int) -> tuple[float, float, dict]:
    """(render-loop views/s, end-to-end views/s, render.json) of one `citygeo render` into a temp folder."""
    from render.run import render_aoi

    with tempfile.TemporaryDirectory(dir=OUT) as tmp:
        t0 = time.perf_counter()
        meta = render_aoi(aoi, Path(tmp) / "ds", image_size_px=(160, 120), fov_deg=60.0, split="train", limit=views,
                    batch=batch, progress=False, resume=False)
        wall = time.perf_counter() - t0
    return meta["views"] / meta["seconds"], meta["views"] / wall, meta


def peak_rss_subprocess(aoi: Path, views: int, batch: int) -> dict:
    """A fresh process renders ``views`` views: its peak RSS, and its current RSS after the first and the
    last chunk (the growth while rendering is what must stay flat; the peak includes the pose table)."""
    code = (f"import sys; sys.path.insert(0, {str(ROOT)!r}); import tempfile, json\n"
            "from render.run import render_aoi\n"
            "rss = []\n"
            "def sample(chunk):\n"
            "    for line in open('/proc/self/status'):\n"
            "        if line.startswith('VmRSS:'):\n"
            "            rss.append(int(line.split()[1]) / 1024)\n"
            f"with tempfile.TemporaryDirectory(dir={str(OUT)!r}) as t:\n"
            f"    m = render_aoi({str(aoi)!r}, t + '/ds', image_size_px=(160, 120), split='train', limit={views}, "
            f"batch={batch}, progress=False, on_chunk=sample)\n"
            "print(json.dumps([m['peak_memory_mb'], m['views_per_s'], rss[0], rss[-1]]))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    peak, vps, first, last = json.loads(out.stdout.strip().splitlines()[-1])
    return {"peak_rss_mb": peak, "views_per_s": vps, "rss_after_first_chunk_mb": round(first, 1),
            "rss_after_last_chunk_mb": round(last, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=8192)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batch", type=int, default=256, help="views per launch for (a) and (b)")
    ap.add_argument("--aov-views", type=int, default=1024, help="views for the batch-sensor trace")
    ap.add_argument("--embree-views", type=int, default=48, help="views for the Embree baseline")
    ap.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocess runs")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()

    from citygeo.bundle import read_bundle
    from render.camera import Camera
    from render.run import Renderer, Settings, select, table_camera_inputs
    from render.scene import AovTracer

    aoi = build_aoi(OUT / "render_aoi")
    bundle = read_bundle(aoi)
    mesh = bundle.mesh()
    sel = select(bundle.poses(), Settings(split="train", limit=args.views))
    origins, rots = table_camera_inputs(sel.table.iloc[sel.render_rows], bundle.origin)
    n = len(origins)
    camera = Camera(160, 120, 60.0)
    r = Renderer(mesh, camera, 500.0)
    variant = r.variant.name
    wave = r._wave
    b = args.batch

    a_cpu: list[float] = []

    def raw_wavefront() -> float:
        t0, c0 = time.perf_counter(), time.process_time()
        for lo in range(0, n, b):
            t, prim = wave.trace_raw(origins[lo:lo + b], rots[lo:lo + b])
            prim.numpy()  # wait for the launch
        a_cpu.append((time.process_time() - c0) / n * 1e3)
        return n / (time.perf_counter() - t0)

    def raw_aov(tracer: AovTracer, k: int) -> float:
        import mitsuba as mi

        m = min(k, n)
        t0 = time.perf_counter()
        for lo in range(0, m, tracer.batch):
            # the trace alone: update the sub-sensor poses, render the AOVs, fetch them
            for i, key in enumerate(tracer.keys):
                j = min(lo + i, m - 1)
                mat = np.eye(4)
                rot = rots[j]
                mat[:3, 0], mat[:3, 1], mat[:3, 2], mat[:3, 3] = rot[:, 1], rot[:, 2], rot[:, 0], origins[j]
                tracer.params[key] = mi.ScalarTransform4f(mat.tolist())
            tracer.params.update()
            np.array(mi.render(tracer.render_scene, spp=1))
        return m / (time.perf_counter() - t0)

    raw_wavefront()  # compile
    a_cpu.clear()
    aov = AovTracer(r.scene, camera, batch=64)
    raw_aov(aov, 64)
    run_full(aoi, min(n, 512), b)  # warm the page cache and kernel cache

    a_wave, a_aov, b_loop, b_e2e, metas = [], [], [], [], []
    for _ in range(args.rounds):
        a_wave.append(raw_wavefront())
        loop, e2e, meta = run_full(aoi, n, b)
        b_loop.append(loop)
        b_e2e.append(e2e)
        metas.append(meta)
        a_aov.append(raw_aov(aov, args.aov_views))

    # (c) Embree through trimesh on the same rays (directions precomputed, not timed)
    c_embree = None
    try:
        import trimesh
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        k = min(args.embree_views, n)
        f = rots[:k, :, 0]
        d = camera.world_directions(np.degrees(np.arctan2(f[:, 1], f[:, 0])),
                                    np.degrees(np.arcsin(np.clip(f[:, 2], -1, 1)))).reshape(-1, 3)
        o = np.repeat(origins[:k], camera.pixels, axis=0)
        caster = RayMeshIntersector(trimesh.Trimesh(mesh.vertices.astype(np.float64), mesh.triangles,
                                                    process=False))
        caster.intersects_first(o[:1000], d[:1000])
        t0 = time.perf_counter()
        caster.intersects_first(o, d)
        c_embree = k / (time.perf_counter() - t0)
    except ImportError as exc:
        print(f"embree baseline skipped: {exc}", file=sys.stderr)

    memory = None
    if not args.no_memory:
        small = peak_rss_subprocess(aoi, n // 4, b)
        large = peak_rss_subprocess(aoi, n, b)
        memory = {"views": [n // 4, n], **{k: [small[k], large[k]] for k in small}}

    a_best = max(median(a_wave), median(a_aov))
    result = {
        "scene_triangles": int(len(mesh.triangles)),
        "facets": int(mesh.n_facets),
        "views": n, "image": "160x120", "fov_deg": 60.0, "batch": b, "variant": variant,
        "cpu_count": os.cpu_count(),
        "a_trace_views_per_s": round(a_best, 1),
        "a_wavefront_views_per_s": [round(x, 1) for x in a_wave],
        "a_batch_sensor_aov_views_per_s": [round(x, 1) for x in a_aov],
        "b_render_views_per_s": round(median(b_loop), 1),
        "b_render_rounds": [round(x, 1) for x in b_loop],
        "b_end_to_end_views_per_s": round(median(b_e2e), 1),
        "b_over_a": round(median(b_loop) / a_best, 3),
        "cpu_ms_per_view": {"a_wavefront": round(median(a_cpu), 4),
                            "b_render": round(median([m["cpu_seconds"] / m["cpu_views"] * 1e3 for m in metas]), 4),
                            # (b)'s parts: serial lean kernels, writer thread (codecs, files), the rest (trace)
                            **{f"b_{k}": round(median([m.get(f"{k}_cpu_seconds", float("nan")) / m["cpu_views"]
                                                       * 1e3 for m in metas]), 4) for k in ("lean", "writer")}},
        "b_over_a_cpu": round(median(a_cpu) / median([m["cpu_seconds"] / m["cpu_views"] * 1e3 for m in metas]), 3),
        "c_embree_trimesh_views_per_s": round(c_embree, 1) if c_embree else None,
        "peak_memory_mb": max(m["peak_memory_mb"] for m in metas),
        "memory_flatness": memory,
        "valid_views": metas[-1]["valid_views"], "invalid": metas[-1]["invalid"],
        "loadavg_before_after": [round(load0[0], 2), round(os.getloadavg()[0], 2)],
    }
    (OUT / "render_throughput.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    shutil.rmtree(OUT / "tmp", ignore_errors=True)


if __name__ == "__main__":
    main()
