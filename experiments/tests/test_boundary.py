"""The rule of ``experiments/``: product code never imports from it."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PRODUCT = ("rfmpose", "tools", "tests", "plugins")
RESEARCH_MODULES = ("rfmpose_experiments", "experiments")


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module)
    return names


def test_product_code_never_imports_from_experiments():
    offenders = []
    for folder in PRODUCT:
        for path in sorted((ROOT / folder).rglob("*.py")):
            if "build" in path.relative_to(ROOT).parts:
                continue
            bad = sorted(n for n in _imports(path) if n.split(".")[0] in RESEARCH_MODULES)
            if bad:
                offenders.append(f"{path.relative_to(ROOT)}: {', '.join(bad)}")
    assert not offenders, "product code imports research code:\n" + "\n".join(offenders)


def test_product_configs_do_not_name_the_research_strategies():
    names = ("one_step_aggregate",)
    offenders = [f"{p.relative_to(ROOT)}: {n}" for p in sorted((ROOT / "configs").rglob("*.yaml"))
                 for n in names if n in p.read_text(encoding="utf-8")]
    assert not offenders, "\n".join(offenders)
