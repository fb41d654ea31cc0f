"""The house rules a reader relies on, checked over the source: no private name used across modules, no
one-letter module aliases, stage functions under their own names, the size rule, one owner of every shared
default (field of view, camera height, grid steps) and of angle arithmetic, one helper import style, and
localization in its own layer."""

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


OWNED_VALUES = {
    # what: (the names that hold it, a regex over lower-cased names; its owner, module and constant)
    "field of view": (r"fov", "citygeo.settings", "DEFAULT_FOV_DEG"),
    "camera height": (r"camera_height|cam_height", "citygeo.settings", "CAMERA_HEIGHT_M"),
    "grid step": (r"^(grid_)?step(_m)?$", "citygeo.settings", "GRID_STEP_M"),
    "yaw step": (r"^yaw_step(_deg)?$", "citygeo.settings", "YAW_STEP_DEG"),
    "pitch values": (r"^pitch(es)?(_deg)?$", "citygeo.settings", "PITCH_DEG"),
}
"""Values with one owner; adding one (nprobe, ...) is one line. A dataclass field, a keyword default, a
``.get(name, default)`` fallback or an entry of a module constant (a dict's key, a call's keyword) under one of
these names may not type the owner's value again: it names the owner's constant (a preset's own different value
is its own)."""


def _literal(node: ast.AST | None) -> object:
    """The node's value where it is a literal (lists as tuples, so ``[0, 3]`` equals ``(0.0, 3.0)``), else None."""
    try:
        value = ast.literal_eval(node) if node is not None else None
    except ValueError:
        return None
    return tuple(value) if isinstance(value, list) else value


def _named_values(tree: ast.Module) -> list[tuple[int, str, ast.AST | None]]:
    """(line, name, value node) of every field, keyword default, ``.get`` fallback and module-constant entry."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef):
            out += [(n.lineno, n.target.id, n.value) for n in node.body
                    if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name)]
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            a = node.args
            pos = [*a.posonlyargs, *a.args]
            out += [(d.lineno, arg.arg, d) for arg, d in zip(pos[len(pos) - len(a.defaults):], a.defaults, strict=True)]
            out += [(d.lineno, arg.arg, d) for arg, d in zip(a.kwonlyargs, a.kw_defaults, strict=True) if d is not None]
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get"
              and len(node.args) == 2 and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)):
            out.append((node.lineno, node.args[0].value, node.args[1]))
    for stmt in tree.body:
        if isinstance(stmt, (ast.Assign, ast.AnnAssign)) and stmt.value is not None:
            targets = stmt.targets if isinstance(stmt, ast.Assign) else [stmt.target]
            out += [(stmt.lineno, t.id, stmt.value) for t in targets if isinstance(t, ast.Name)]
            for node in ast.walk(stmt.value):
                if isinstance(node, ast.Dict):
                    out += [(k.lineno, k.value, v) for k, v in zip(node.keys, node.values, strict=True)
                            if isinstance(k, ast.Constant) and isinstance(k.value, str)]
                elif isinstance(node, ast.Call):
                    out += [(k.value.lineno, k.arg, k.value) for k in node.keywords if k.arg]
    return out


def test_owned_values_are_not_typed_again():
    import importlib

    from citygeo.settings import DEFAULT_FOV_DEG
    from render.camera import Camera

    assert Camera().fov_deg == DEFAULT_FOV_DEG
    owners = {what: (re.compile(names), module, const, getattr(importlib.import_module(module), const))
              for what, (names, module, const) in OWNED_VALUES.items()}
    bad = []
    for path in SOURCES:
        if _rel(path).split("/")[0] not in PACKAGES:
            continue
        for line, name, node in _named_values(_tree(path)):
            value = _literal(node)
            for what, (names, module, const, owned) in owners.items():
                if value is None or not names.search(name.lower()) or isinstance(value, bool):
                    continue
                if value == owned and _rel(path) != module.replace(".", "/") + ".py":  # the owner's presets are its own
                    bad.append(f"{_rel(path)}:{line} {name} = {value!r}: the {what} of {module}.{const}")
    assert not bad, "\n".join(bad)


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
