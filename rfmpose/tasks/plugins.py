"""``rfmpose plugins``: every registered component, where it comes from, and whether it loads."""

from __future__ import annotations

import argparse
import os

from rfmpose import registry


def config_file(kind: str, name: str) -> str | None:
    """The built-in config file selecting ``name`` of ``kind``, relative to the config tree."""
    from rfmpose.cli import config_dir

    group = {"datamodule": "data"}.get(kind, kind)
    rel = os.path.join(group, f"{name}.yaml")
    return rel if os.path.isfile(os.path.join(config_dir(), rel)) else None


def rows(kind: str | None = None, check: bool = False) -> list[dict[str, str]]:
    """One row per component: kind, name, aliases, origin, target and (with check) status."""
    results = registry.check(kind) if check else [(e, e.error) for e in registry.entries(kind)]
    out = []
    for entry, error in results:
        status = "ok" if error is None else f"FAILED: {error}"
        out.append(
            {
                "kind": entry.kind,
                "name": entry.name.split("@")[0],
                "aliases": ",".join(entry.aliases) or "-",
                "origin": entry.origin,
                "target": entry.qualname,
                "config": config_file(entry.kind, entry.name) or "-",
                "status": status if (check or error) else "",
            }
        )
    return out


def format_table(table: list[dict[str, str]], columns: list[str]) -> str:
    """Plain-text table with a header row."""
    widths = {c: max(len(c), *(len(r[c]) for r in table)) if table else len(c) for c in columns}
    lines = ["  ".join(c.upper().ljust(widths[c]) for c in columns).rstrip()]
    for r in table:
        lines.append("  ".join(r[c].ljust(widths[c]) for c in columns).rstrip())
    return "\n".join(lines)


def main(opts: argparse.Namespace) -> int:
    """Print the component table; with ``--check`` exit 1 if any plugin fails to import."""
    kind = opts.kind
    if kind is not None and kind not in registry.KINDS:
        raise registry.RegistryError(
            f"unknown component kind {kind!r}; kinds are: {', '.join(registry.KINDS)}"
        )
    table = rows(kind, check=opts.check)
    columns = ["kind", "name", "aliases", "origin", "target", "config"]
    if opts.check or any(r["status"] for r in table):
        columns.append("status")
    print(format_table(table, columns))
    failed = [r for r in table if r["status"].startswith("FAILED")]
    if opts.check:
        print(f"\n{len(table) - len(failed)} of {len(table)} components load; {len(failed)} failed")
    return 1 if (opts.check and failed) else 0
