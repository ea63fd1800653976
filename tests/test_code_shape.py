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


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, modules: set[str]) -> set[str]:
    """The package modules ``path`` imports, at the top or inside functions: ``from X import a``
    counts as ``X.a`` where that is a module, else as ``X``."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                head = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(head + ([base] if base else []))
            subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in modules]
            out.update(subs if len(subs) == len(node.names) else [base, *subs])
    return {m for m in out if m in modules and m != name}


def test_no_import_circle():
    """No module of the package imports itself back through others (lazy imports count)."""
    paths = _modules()
    modules = {_module_name(p) for p in paths}
    graph = {_module_name(p): _imports(p, modules) for p in paths}
    circles, state = [], {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = "open"
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                circles.append(" -> ".join(stack[stack.index(nxt):] + [nxt]))
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = "done"

    for start in sorted(graph):
        if start not in state:
            visit(start, [start])
    assert not circles, "import circles:\n" + "\n".join(circles)
