"""The repository's layout rules: no import runs back up a layer (eval -> data_tools -> drivebet), and no
file or function in the three packages grows past its size limit."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("drivebet", "data_tools", "eval")
# the packages each one must not import: a layer imports only the layers below it
FORBIDDEN = {"drivebet": {"data_tools", "eval"}, "data_tools": {"eval"}, "eval": set()}
WIRING = "drivebet/cli.py"   # the one module that wires every subcommand of all three packages
MAX_FILE_LINES = 400
MAX_FUNCTION_LINES = 60

# Files and functions over the limits that other work in progress owns, with their size now: an entry
# may not grow, and goes when its file or function is split (a listed one within the limits fails).
PENDING = {
}


def imported_packages(source: str, package: str) -> list[tuple[int, str]]:
    """(line, top-level package) of every import in ``source``, a module of ``package``, at any depth
    (module level, inside functions, classes and ``if`` blocks), ``importlib.import_module`` / ``__import__``
    of a literal name included. A relative import stays inside ``package``."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name.split(".")[0]) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            found.append((node.lineno, package if node.level else node.module.split(".")[0]))
        elif (isinstance(node, ast.Call) and _call_name(node.func) in ("import_module", "__import__") and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            found.append((node.lineno, node.args[0].value.split(".")[0]))
    return found


def _call_name(func: ast.expr) -> str | None:
    return func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else None


def layer_violations(source: str, package: str, where: str) -> list[str]:
    """``where:line imports PACKAGE`` for every import in ``source`` (a module of ``package``) of a layer above it."""
    return [f"{where}:{line} imports {top}" for line, top in imported_packages(source, package)
            if top in FORBIDDEN[package]]


def sizes_over_limits(source: str, where: str) -> dict[str, int]:
    """``where`` -> lines when the file is over ``MAX_FILE_LINES``, and ``where::Qualified.name`` -> lines of
    every function or method (nested ones included) over ``MAX_FUNCTION_LINES`` (def line to last line)."""
    out = {}
    if len(source.splitlines()) > MAX_FILE_LINES:
        out[where] = len(source.splitlines())

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = prefix + child.name
                size = child.end_lineno - child.lineno + 1
                if not isinstance(child, ast.ClassDef) and size > MAX_FUNCTION_LINES:
                    out[f"{where}::{name}"] = size
                visit(child, name + ".")
            else:
                visit(child, prefix)

    visit(ast.parse(source), "")
    return out


def _modules() -> list[tuple[str, str]]:
    """(package, path relative to the repository) of every module of the three packages."""
    return [(pkg, p.relative_to(ROOT).as_posix()) for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))]


def test_no_module_imports_a_layer_above_its_own():
    bad = [v for pkg, rel in _modules() if rel != WIRING
           for v in layer_violations((ROOT / rel).read_text(), pkg, rel)]
    assert bad == []


def test_the_layer_check_finds_planted_imports_at_any_depth(tmp_path):
    planted = tmp_path / "planted.py"
    planted.write_text("import numpy as np\nfrom drivebet.road import RoadGeometry\n\n\n"
                       "def f():\n    from data_tools.build.config import BuildConfig\n    return BuildConfig\n\n\n"
                       "class C:\n    def g(self):\n        import eval.metrics.collision\n\n\n"
                       "if True:\n    import importlib\n    importlib.import_module('eval.open_loop')\n")
    assert layer_violations(planted.read_text(), "drivebet", "planted.py") == [
        "planted.py:6 imports data_tools", "planted.py:12 imports eval", "planted.py:17 imports eval"]
    assert layer_violations(planted.read_text(), "data_tools", "planted.py") == [
        "planted.py:12 imports eval", "planted.py:17 imports eval"]
    assert layer_violations(planted.read_text(), "eval", "planted.py") == []
    assert layer_violations("from . import sibling\nfrom .road import wrap_angle\n", "drivebet", "rel.py") == []


def test_no_file_or_function_over_its_size_limit_beyond_the_pending_list():
    found = {k: v for _, rel in _modules() for k, v in sizes_over_limits((ROOT / rel).read_text(), rel).items()}
    assert {k: v for k, v in found.items() if k not in PENDING} == {}
    assert {k: (v, PENDING[k]) for k, v in found.items() if k in PENDING and v > PENDING[k]} == {}, "grew"
    assert sorted(set(PENDING) - set(found)) == [], "within the limits now: take it off PENDING"


def test_the_size_check_counts_file_lines_and_qualified_function_lengths():
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    source = f"def long():\n{body}\n\n\nclass K:\n    def short(self):\n        return 1\n\n    def wide(self):\n" \
             + body.replace("    x", "        x") + "\n\n\ndef ok():\n" + "\n".join(body.splitlines()[1:]) + "\n"
    assert sizes_over_limits(source, "m.py") == {"m.py::long": MAX_FUNCTION_LINES + 1,
                                                 "m.py::K.wide": MAX_FUNCTION_LINES + 1}
    assert sizes_over_limits("x = 1\n" * (MAX_FILE_LINES + 1), "big.py") == {"big.py": MAX_FILE_LINES + 1}
    assert sizes_over_limits("x = 1\n" * MAX_FILE_LINES, "fits.py") == {}
