"""Build-time pages: one API page per public module, and the component table from the registry.

Run by mkdocs-gen-files; nothing here is committed output, so the pages cannot drift.
"""

from __future__ import annotations

from pathlib import Path

import mkdocs_gen_files

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "rfmpose"
SKIP = {"__main__"}

nav = mkdocs_gen_files.Nav()
for path in sorted(PACKAGE.rglob("*.py")):
    module = path.relative_to(ROOT).with_suffix("")
    parts = list(module.parts)
    if parts[-1] in SKIP or any(p.startswith("_") and p != "__init__" for p in parts):
        continue
    if parts[-1] == "__init__":
        parts = parts[:-1]
    doc_path = Path("reference", *parts).with_suffix(".md")
    nav[tuple(parts)] = Path(*parts).with_suffix(".md").as_posix()
    with mkdocs_gen_files.open(doc_path, "w") as fh:
        fh.write(f"::: {'.'.join(parts)}\n")

with mkdocs_gen_files.open("reference/SUMMARY.md", "w") as fh:
    fh.writelines(nav.build_literate_nav())

# The component table, straight from the registry.
from rfmpose.tasks.plugins import rows  # noqa: E402

lines = [
    "# Components",
    "",
    "Every registered component, read from the registry when these docs were built. Select one",
    "with `GROUP=NAME` on the command line (the data modules' group is `data`); plugins add rows",
    "here when installed. See [Writing a plugin](plugins.md).",
    "",
    "| kind | name | aliases | class | config file | origin |",
    "|---|---|---|---|---|---|",
]
for r in rows():
    cfg = f"`configs/{r['config']}`" if r["config"] != "-" else "-"
    lines.append(f"| {r['kind']} | `{r['name']}` | {r['aliases']} | `{r['target']}` | {cfg} | {r['origin']} |")
with mkdocs_gen_files.open("components.md", "w") as fh:
    fh.write("\n".join(lines) + "\n")
