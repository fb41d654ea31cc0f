"""One pool size per process (issue 26, ``docs/threads.md``): :mod:`render.threads` sizes Dr.Jit's pool once,
nothing resizes it per launch, and ``--threads`` / ``CITYGEO_THREADS`` reach it.

Counts come from fresh processes (the pool is per process): ``drjit.set_thread_count`` is wrapped to count
its calls before anything else runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers.pipeline import tiny_pipeline

from pipeline.cli import main as cli

ROOT = Path(__file__).resolve().parents[1]
CORES = len(os.sched_getaffinity(0))

COUNTING = """
import json, sys
import drjit
calls = []
_set = drjit.set_thread_count
def counting(n):
    calls.append(int(n))
    _set(n)
drjit.set_thread_count = counting
{body}
print("RESULT " + json.dumps({{"calls": calls, **result}}))
"""


def run_counting(body: str, env: dict[str, str] | None = None) -> dict:
    """Run ``body`` (which sets ``result``, a dict) in a fresh process with set_thread_count counted."""
    p = subprocess.run([sys.executable, "-c", COUNTING.format(body=body)], cwd=ROOT, capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": f"{ROOT}:{ROOT / 'tests'}", **(env or {})}, timeout=280)
    lines = [x for x in p.stdout.splitlines() if x.startswith("RESULT ")]
    assert p.returncode == 0 and lines, p.stderr[-3000:]
    return json.loads(lines[-1][len("RESULT "):])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_pipeline(tmp_path_factory)


@pytest.mark.parametrize("threads", [None, 1])
def test_a_whole_locate_resizes_the_pool_at_most_once(tiny, tmp_path, threads):
    flags = [] if threads is None else ["--threads", str(threads)]
    body = (f"from pipeline.cli import main\n"
            f"result = {{'rc': main(['locate', {str(tiny.run)!r}, {str(tiny.queries)!r}, '-o', "
            f"{str(tmp_path / 'out')!r}, '-q', *{flags!r}])}}\n"
            "import drjit\nresult['pool'] = int(drjit.thread_count())\n")
    res = run_counting(body, env={"CITYGEO_THREADS": ""})
    assert res["rc"] == 0
    assert len(res["calls"]) <= 1, res["calls"]
    if threads is not None:
        assert res["pool"] == threads


def test_render_poses_resizes_once(tiny, tmp_path):
    body = (f"from pipeline.cli import main\n"
            f"result = {{'rc': main(['render', {str(tiny.aoi)!r}, '--poses', {str(tiny.poses)!r}, '-o', "
            f"{str(tmp_path / 'Q')!r}, '--size', '40x30', '-q', '--threads', '1'])}}\n")
    res = run_counting(body)
    assert res["rc"] == 0 and res["calls"] == ([1] if CORES > 1 else [])


def test_scorer_and_renderer_never_resize_per_launch(monkeypatch):
    """The launches themselves: a resize there (the old ``serial_count`` / ``serial_lean``) fails this test."""
    from helpers.bundles import street_mesh

    from render.camera import Camera, CameraPoses
    from render.compare import HypothesisScorer
    from render.run import Renderer
    from render.scene import CityScene
    from render.variant import setup_variant

    if not setup_variant(None).jit:
        pytest.skip("no JIT variant here")
    import drjit as dr

    mesh, cam = street_mesh(), Camera(40, 30, 60.0)
    scorer, renderer = HypothesisScorer(CityScene(mesh), cam), Renderer(mesh, cam, 500.0)
    views = CameraPoses.from_array(np.array([[0.0, 0.0, 90.0 + 10 * i, 3.0, 1.7] for i in range(12)]), (0.0, 0.0))

    def refuse(n: int) -> None:
        raise AssertionError(f"Dr.Jit's pool resized to {n} during a launch")

    monkeypatch.setattr(dr, "set_thread_count", refuse)
    e, f = scorer.render(views)
    q = scorer.prepare(e[0], f[0])
    for _ in range(3):
        scorer.score_many([(q, views), (q, views.take(slice(0, 5)))])
        renderer.render(views)


def test_configure_once_then_keeps_its_size():
    body = ("from render import threads\n"
            "a = threads.configure(1); b = threads.configure(2); c = threads.configure()\n"
            "from render.variant import setup_variant\nsetup_variant(None)\n"
            "result = {'sizes': [a, b, c], 'explicit': threads.explicit(), 'resizes': threads.resizes()}\n"
            "import torch\nresult['torch'] = torch.get_num_threads()\n")
    res = run_counting(body, env={"CITYGEO_THREADS": ""})
    assert res["sizes"] == [1, 1, 1] and res["explicit"] == 1
    assert res["calls"] == ([1] if CORES > 1 else []) and res["resizes"] == len(res["calls"])
    assert res["torch"] == 1  # through OMP_NUM_THREADS, torch imported after configure


def test_environment_sets_the_count():
    body = "from render import threads\nresult = {'n': threads.configure(), 'explicit': threads.explicit()}\n"
    res = run_counting(body, env={"CITYGEO_THREADS": "1"})
    assert res["n"] == 1 and res["explicit"] == 1


@pytest.mark.parametrize(("env", "argv", "message"), [
    ({"CITYGEO_THREADS": "many"}, [], "CITYGEO_THREADS='many'"),
    ({}, ["--threads", "0"], "--threads"),
])
def test_bad_thread_counts_are_one_error_line(tmp_path, monkeypatch, capsys, env, argv, message):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert cli(["render", str(tmp_path / "missing"), "-o", str(tmp_path / "out"), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("citygeo: error:") and message in err[0]


def test_threads_option_on_the_commands_that_trace():
    from pipeline.cli import THREADED, build_parser

    for name in ("render", "locate", "index"):
        assert name in THREADED
        args = build_parser(name).parse_args([name, "x", "-o", "y", "--threads", "3"] if name != "locate"
                                             else [name, "x", "q", "-o", "y", "--threads", "3"])
        assert args.threads == 3
