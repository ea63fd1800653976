"""The documentation site: the strict mkdocs build, and docstrings on every public name."""

from __future__ import annotations

import ast
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "rfmpose"

#: Framework hooks (Lightning, torch) whose meaning the base class documents.
HOOKS = {
    "forward", "setup", "prepare_data", "teardown", "state_dict", "load_state_dict", "extra_repr",
    "training_step", "validation_step", "test_step", "predict_step", "configure_optimizers",
    "train_dataloader", "val_dataloader", "test_dataloader", "predict_dataloader",
}


def _missing_docstrings() -> list[str]:
    """``path:line name`` of every public module, class, function and method without one."""
    missing = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(ROOT)
        parts = rel.parts
        if any(p.startswith("_") and p != "__init__.py" for p in parts) or path.name.startswith("test_"):
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(rel))
        if not ast.get_docstring(tree):
            missing.append(f"{rel}: module")
        for node in tree.body:
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                continue
            if node.name.startswith("_"):
                continue
            if not ast.get_docstring(node):
                missing.append(f"{rel}:{node.lineno} {node.name}")
            if not isinstance(node, ast.ClassDef):
                continue
            for item in node.body:
                if not isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    continue
                name = item.name
                if name.startswith("_") or name in HOOKS or name.startswith("on_"):
                    continue
                if any(isinstance(d, ast.Attribute) and d.attr in ("setter", "deleter")
                       for d in item.decorator_list):
                    continue
                if not ast.get_docstring(item):
                    missing.append(f"{rel}:{item.lineno} {node.name}.{name}")
    return missing


def test_every_public_name_has_a_docstring():
    missing = _missing_docstrings()
    assert not missing, "public names without a docstring:\n  " + "\n  ".join(missing)


def _docs_tools_missing() -> list[str]:
    mods = ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python",
            "mkdocs_gen_files", "mkdocs_literate_nav")
    out = []
    for m in mods:
        try:
            if importlib.util.find_spec(m) is None:
                out.append(m)
        except ModuleNotFoundError:
            out.append(m)
    return out


@pytest.mark.e2e
def test_mkdocs_build_strict(tmp_path):
    missing = _docs_tools_missing()
    if missing:
        pytest.skip(f"docs tools not installed ({', '.join(missing)}); "
                    "pip install -e '.[docs]' to run the strict docs build")
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1", DISABLE_MKDOCS_2_WARNING="true")
    out = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"),
         "-d", str(tmp_path / "site")],
        cwd=ROOT, capture_output=True, text=True, env=env, timeout=600,
    )
    assert out.returncode == 0, "mkdocs build --strict failed:\n" + out.stderr[-6000:]
    assert (tmp_path / "site" / "index.html").exists()
