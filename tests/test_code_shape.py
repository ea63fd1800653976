"""Code shape: no function of the package over 60 lines, no module over 600 lines."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "rfmpose"
MAX_FUNCTION_LINES = 60
MAX_MODULE_LINES = 600


def _modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def _long_functions(path: Path) -> list[str]:
    """``path:line name (N lines)`` of every function or method over the limit, ``def`` line to
    ``end_lineno`` inclusive (nested functions are checked on their own too)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            n = node.end_lineno - node.lineno + 1
            if n > MAX_FUNCTION_LINES:
                out.append((node.lineno, f"{_rel(path)}:{node.lineno} {node.name} ({n} lines)"))
    return [line for _, line in sorted(out)]


def test_package_has_modules():
    assert len(_modules()) > 10


def test_no_function_over_60_lines():
    offenders = [line for path in _modules() for line in _long_functions(path)]
    assert not offenders, (
        f"{len(offenders)} functions over {MAX_FUNCTION_LINES} lines; split them:\n"
        + "\n".join(offenders)
    )


def test_no_module_over_600_lines():
    offenders = []
    for path in _modules():
        n = len(path.read_text(encoding="utf-8").splitlines())
        if n > MAX_MODULE_LINES:
            offenders.append(f"{_rel(path)}:1 <module> ({n} lines)")
    assert not offenders, (
        f"{len(offenders)} modules over {MAX_MODULE_LINES} lines; split them:\n"
        + "\n".join(offenders)
    )
