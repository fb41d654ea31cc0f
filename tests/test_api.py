"""The Python API: each package exports its stage functions (lazily), ``citygeo.__version__``, and the
notebook walkthrough of docs/api.md runs as written."""

from __future__ import annotations

import importlib
import os
import re
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("package", ["citygeo", "render", "learn", "locate"])
def test_exports_resolve_to_the_stage_functions(package):
    pkg = importlib.import_module(package)
    assert set(pkg.EXPORTS) <= set(dir(pkg)) and set(pkg.EXPORTS) <= set(pkg.__all__)
    for name, (module, attr) in pkg.EXPORTS.items():
        if name == "__version__":
            continue
        assert getattr(pkg, name) is getattr(importlib.import_module(module), attr), name
    with pytest.raises(AttributeError):
        pkg.no_such_stage  # noqa: B018


def test_version_and_named_functions():
    import citygeo
    import learn
    import render

    assert citygeo.__version__ == version("citygeo")
    assert citygeo.build_aoi.__name__ == "build_aoi" and citygeo.load_city.__name__ == "load_city"
    assert render.render_aoi.__module__ == "render.run" and learn.train_run.__module__ == "learn.train"
    assert citygeo.SAMPLE.is_file()


def test_layers_go_one_way_and_imports_stay_light():
    code = ("import sys, citygeo, render, learn, locate; dir(citygeo); dir(render); dir(learn); dir(locate); "
            "heavy = ('torch', 'mitsuba', 'drjit', 'zarr', 'shapely', 'geopandas'); "
            "print(sorted(m for m in heavy if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert out.stdout.strip() == "[]"
    import citygeo

    assert all(m.startswith("citygeo.") for m, _ in citygeo.EXPORTS.values())  # citygeo never names render/learn
    import render

    assert not any(m.startswith("learn") for m, _ in render.EXPORTS.values())
    import learn

    assert all(m.startswith("learn.") for m, _ in learn.EXPORTS.values())  # the localizer is locate's, above


def code_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


def test_api_walkthrough_runs(tmp_path, monkeypatch):
    blocks = code_blocks(ROOT / "docs" / "api.md")
    assert len(blocks) >= 5
    monkeypatch.chdir(tmp_path)
    ns: dict = {"__name__": "__walkthrough__"}
    for i, block in enumerate(blocks):
        exec(compile(block, f"docs/api.md block {i + 1}", "exec"), ns)  # noqa: S102 - the doc's own code
    work = tmp_path / "walkthrough"
    for f in ("aoi/aoi.json", "dataset/render.json", "sheet.png", "run/last.pt", "map_C.png",
              "run/export/model.safetensors", "run/export/config.json"):
        assert (work / f).is_file(), f
    assert ns["task_c"]["n"] > 0 and tuple(ns["model"](ns["x"]).shape) == (2, 6)
