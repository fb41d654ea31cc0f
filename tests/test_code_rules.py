"""The house rules a reader relies on, checked over the source: no private name used across modules, no
one-letter module aliases, stage functions under their own names, the size rule, one owner of the default
field of view, and localization in its own layer."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("citygeo", "render", "learn", "locate", "pipeline")
SOURCES = sorted(p for d in (*PACKAGES, "tests", "bench") for p in (ROOT / d).rglob("*.py"))
MAX_LINES = 500


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), str(path))


def _ours(module: str | None) -> bool:
    return bool(module) and module.split(".")[0] in (*PACKAGES, "helpers")


def _imports(tree: ast.Module) -> list[tuple[ast.stmt, str, str, str | None]]:
    """(node, module, name, alias) of every import; ``name`` is '' for ``import module``."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            out += [(node, node.module, a.name, a.asname) for a in node.names]
        elif isinstance(node, ast.Import):
            out += [(node, a.name, "", a.asname) for a in node.names]
    return out


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def test_no_private_name_is_used_across_modules():
    bad = []
    for path in SOURCES:
        tree = _tree(path)
        modules = {}
        for node, module, name, alias in _imports(tree):
            if _ours(module) and name.startswith("_") and not name.startswith("__"):
                bad.append(f"{_rel(path)}:{node.lineno} imports {module}.{name}")
            if _ours(module):
                modules[alias or (name or module.split(".")[0])] = module
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in modules
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                bad.append(f"{_rel(path)}:{node.lineno} uses {node.value.id}.{node.attr}")
    assert not bad, "\n".join(bad)


def test_no_one_letter_module_aliases():
    bad = [f"{_rel(path)}:{node.lineno} {module}{'.' + name if name else ''} as {alias}"
           for path in SOURCES for node, module, name, alias in _imports(_tree(path)) if alias and len(alias) == 1]
    assert not bad, "\n".join(bad)


def test_stage_functions_keep_their_names():
    """No stage function is called ``main`` (the command line's entry point, pipeline.cli.main, aside) and no
    importer renames a function of ours (a leading underscore that keeps a package's namespace clean aside)."""
    bad = []
    for path in SOURCES:
        tree = _tree(path)
        if _rel(path).split("/")[0] in PACKAGES and _rel(path) != "pipeline/cli.py":
            bad += [f"{_rel(path)}:{n.lineno} def main" for n in tree.body
                    if isinstance(n, ast.FunctionDef) and n.name == "main"]
        bad += [f"{_rel(path)}:{node.lineno} {module}.{name} as {alias}" for node, module, name, alias in
                _imports(tree) if _ours(module) and module != "pipeline.cli" and name and alias
                and not name.isupper() and not alias.startswith("_") and not _is_module(f"{module}.{name}")]
    assert not bad, "\n".join(bad)


def _is_module(dotted: str) -> bool:
    base = ROOT / ("tests/" if dotted.startswith("helpers.") else "") / dotted.replace(".", "/")
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def test_long_modules_say_why():
    """A module over about 500 lines says why in a ``Size:`` line of its docstring."""
    bad = []
    for path in SOURCES:
        if _rel(path).split("/")[0] not in PACKAGES:
            continue
        n = len(path.read_text().splitlines())
        if n > MAX_LINES and "Size:" not in (ast.get_docstring(_tree(path)) or ""):
            bad.append(f"{_rel(path)}: {n} lines and no 'Size:' line")
    assert not bad, "\n".join(bad)


def test_the_default_field_of_view_has_one_owner():
    from citygeo.settings import DEFAULT_FOV_DEG
    from render.camera import Camera

    assert Camera().fov_deg == DEFAULT_FOV_DEG
    owners, defaults = [], []
    for path in SOURCES:
        if _rel(path).split("/")[0] not in PACKAGES:
            continue
        text = path.read_text()
        owners += [_rel(path)] if re.search(r"^DEFAULT_FOV_DEG\s*=", text, flags=re.M) else []
        defaults += [f"{_rel(path)}: {m.group()}" for m in re.finditer(r"fov_deg[\"']?,\s*[\d.]+\)", text)]
    assert owners == ["citygeo/settings.py"] and not defaults, (owners, defaults)


@pytest.mark.parametrize("package", ["learn"])
def test_localization_is_its_own_layer(package):
    assert not sorted((ROOT / package).glob("locate*.py"))
    assert {p.name for p in (ROOT / "locate").glob("*.py")} >= {"search.py", "localizer.py", "measures.py",
                                                                  "run.py", "cli.py", "plots.py"}
    layers = re.search(r'layers = \[(.*?)\]', (ROOT / "pyproject.toml").read_text()).group(1)
    assert [s.strip(' "') for s in layers.split(",")] == ["pipeline", "locate", "learn", "render", "citygeo"]


def test_one_helper_import_style():
    """Helpers are imported as ``helpers.X`` (never ``tests.helpers.X``, which loads them and their caches a second
    time), and no test module imports another test module (what two share lives in helpers/)."""
    bad = [f"{_rel(path)}:{node.lineno} imports {module}" for path in SOURCES if _rel(path).startswith("tests/")
           for node, module, _, _ in _imports(_tree(path))
           if module.split(".")[0] == "tests" or module.split(".")[0].startswith("test_")]
    assert not bad, "\n".join(bad)


ANGLE_ARITHMETIC = re.compile(r"\+ ?180(?:\.0)?\) ?% ?360|% ?360(?:\.0)?\) ?- ?180|\(90(?:\.0)? - [^()]*\) ?% ?360|"
                              r"np\.mod\(90(?:\.0)? - |360(?:\.0)? - d\b")
"""The yaw wrap-around, heading from yaw and the short-way difference written out: :mod:`citygeo.angles` owns them."""


def test_angles_have_one_owner():
    bad = [f"{_rel(path)}:{i} {line.strip()}" for path in SOURCES if _rel(path).split("/")[0] in PACKAGES
           and _rel(path) != "citygeo/angles.py"
           for i, line in enumerate(path.read_text().splitlines(), 1) if ANGLE_ARITHMETIC.search(line)]
    assert not bad, "\n".join(bad)
    from citygeo.angles import angle_diff_deg, heading_from_yaw, wrap_deg, yaw_from_heading

    assert wrap_deg([180.0, -180.0, 190.0, -10.0]).tolist() == [-180.0, -180.0, -170.0, -10.0]
    assert angle_diff_deg([350.0, 0.0, 90.0], [10.0, 180.0, -270.0]).tolist() == [20.0, 180.0, 0.0]
    assert heading_from_yaw([0.0, 90.0, 180.0]).tolist() == [90.0, 0.0, 270.0]
    assert yaw_from_heading(heading_from_yaw([0.0, 45.0, 300.0])).tolist() == [0.0, 45.0, 300.0]
