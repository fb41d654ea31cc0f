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


PACKAGES = ("citygeo", "render", "learn", "locate")
PURE = {"heading_from_yaw", "search_preset", "locate_metrics", "resolve_training", "run_camera"}
"""Exported functions that read no files: a Raises section is optional for them (they raise on bad values)."""


def docstring_sections(doc: str) -> dict[str, str]:
    """numpydoc sections of a docstring: title -> body (the text under its underlined heading)."""
    parts = re.split(r"^\s*(Parameters|Returns|Yields|Raises|Warns|See Also|Notes|Examples)\s*\n\s*-{3,}\s*$",
                     doc, flags=re.M)
    return {parts[i]: parts[i + 1] for i in range(1, len(parts) - 1, 2)}


def exported_functions() -> list[tuple[str, str, object]]:
    import inspect

    out = []
    for package in PACKAGES:
        pkg = importlib.import_module(package)
        for name in pkg.__all__:
            obj = getattr(pkg, name)
            if inspect.isfunction(obj):
                out.append((package, name, obj))
    return out


def documented_parameters(section: str) -> list[str]:
    """The parameter names of a Parameters section (``name : type`` lines, ``**options`` lines)."""
    names = []
    for line in section.splitlines():
        m = re.match(r"^(\*{0,2}[A-Za-z_]\w*)(\s*:.*)?$", line)  # getdoc dedents: names at column 0
        if m:
            names.append(m.group(1))
    return names


@pytest.mark.parametrize("package, name, func", exported_functions(), ids=lambda v: v if isinstance(v, str) else "")
def test_every_exported_function_has_a_real_docstring(package, name, func):
    """numpydoc sections (numpydoc itself is not in the lock: it needs Sphinx): a summary line; Parameters
    naming every parameter in order; Returns; Raises (except for the few that read no files)."""
    import inspect

    doc = inspect.getdoc(func) or ""
    summary = doc.split("\n\n")[0]
    assert summary and len(summary) < 400 and "see the module doc" not in summary.lower(), (name, summary)
    sections = docstring_sections(doc)
    params = [("**" if p.kind is p.VAR_KEYWORD else "*" if p.kind is p.VAR_POSITIONAL else "") + p.name
              for p in inspect.signature(func).parameters.values()]
    if params:
        assert "Parameters" in sections, f"{package}.{name}: no Parameters section"
        assert documented_parameters(sections["Parameters"]) == params, f"{package}.{name}"
    assert "Returns" in sections or "Yields" in sections, f"{package}.{name}: no Returns section"
    if name not in PURE:
        assert "Raises" in sections and "Error" in sections["Raises"], f"{package}.{name}: no Raises section"


def test_api_doc_names_no_private_name_and_does_no_path_arithmetic():
    text = "\n".join(code_blocks(ROOT / "docs" / "api.md"))
    assert not re.findall(r"(?:\.|import |from )_[a-z]\w*", text), "a private name"
    for pattern in (r"removeprefix", r"removesuffix", r"\.\./", r"\.parent\b", r"os\.path", r"\.attrs\[\"poses\"\]"):
        assert not re.search(pattern, text), pattern
    imported = set(re.findall(r"^from (\w+(?:\.\w+)*) import", text, flags=re.M))
    assert not {m for m in imported if m.split(".")[0] in PACKAGES}, imported  # the packages' exports only


def test_size_arguments_name_their_unit_and_the_old_names_still_work(tmp_path, berlin_sample):
    import warnings

    import citygeo
    import render

    opts = {"center_xy": citygeo.SAMPLE_CENTER_XY, "options": citygeo.GridOptions(step=10, yaw_step=90, pitch=(0,))}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the new names warn about nothing
        a = citygeo.build_aoi([berlin_sample], tmp_path / "a", size_m=(20, 10), **opts)
    with pytest.warns(DeprecationWarning, match=r"build_aoi\(size=...\) is deprecated; use size_m="):
        b = citygeo.build_aoi([berlin_sample], tmp_path / "b", size=(20, 10), **opts)
    assert a["size"] == b["size"] == [20.0, 10.0]
    with pytest.raises(TypeError, match="size_m= and its older name size="):
        citygeo.build_aoi([berlin_sample], tmp_path / "c", size_m=(20, 10), size=(20, 10), **opts)
    with pytest.warns(DeprecationWarning, match="use image_size_px="):
        m = render.render_aoi(tmp_path / "a", tmp_path / "d", size=(16, 12), limit=2, progress=False)
    assert m["size"] == [16, 12]
    assert render.render_aoi(tmp_path / "a", tmp_path / "e", image_size_px=(16, 12), limit=2)["size"] == [16, 12]


def test_progress_has_one_default():
    import inspect

    for _, name, func in exported_functions():
        p = inspect.signature(func).parameters.get("progress")
        if p is not None:
            assert p.default is True, name
    import learn

    assert learn.TrainConfig.__dataclass_fields__["progress"].default is True
