"""Merge the Markdown tables of several runs of one tool (training or evaluation seeds) cell by cell.

Every file must hold the same tables (same rows, same columns, in the same order), as
``tools/ablations.py --output`` writes them for each of several training seeds. Each numeric
cell becomes ``mean ± half the range`` over the files; text cells (row names, headers) must
agree and are kept; lines outside tables are taken from the first file.

    python tools/merge_tables.py RUN_S0.md RUN_S1.md RUN_S2.md --output merged.md

A cell that already holds a spread (``53.7 ± 1.0``) contributes its mean.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from rfmpose.errors import UserError
from rfmpose.fileio import write_text

_NUMBER = re.compile(r"^\s*(\*\*)?(-?\d+(?:\.\d+)?)(?:\s*±\s*\d+(?:\.\d+)?)?(\*\*)?\s*$")


def _cells(line: str) -> list[str]:
    return line.strip().strip("|").split("|")


def merge(texts: list[str], names: list[str], digits: int = 1) -> str:
    """The first text with each numeric table cell replaced by the mean ± half range of that
    cell over ``texts``.

    Raises:
        UserError: The texts' tables differ in shape or in a text cell (named by file and line).
    """
    lines = [t.splitlines() for t in texts]
    table_lines = [[i for i, line in enumerate(ls) if line.lstrip().startswith("|")] for ls in lines]
    for name, idx in zip(names[1:], table_lines[1:]):
        if len(idx) != len(table_lines[0]):
            raise UserError(f"{name}: {len(idx)} table lines, {names[0]} has {len(table_lines[0])}; "
                            "expected the same tables in every file")
    out = list(lines[0])
    for row, first_line in enumerate(table_lines[0]):
        rows = [_cells(ls[idx[row]]) for ls, idx in zip(lines, table_lines)]
        merged = []
        for name, r, idx in zip(names, rows, table_lines):
            if len(r) != len(rows[0]):
                raise UserError(f"{name}, line {idx[row] + 1}: {len(r)} cells, expected {len(rows[0])}")
        for col, cell in enumerate(rows[0]):
            matches = [_NUMBER.match(r[col]) for r in rows]
            if all(matches):
                values = [float(m.group(2)) for m in matches]
                mean, half = sum(values) / len(values), (max(values) - min(values)) / 2
                merged.append(f" {mean:.{digits}f} ± {half:.{digits}f} ")
                continue
            for name, r, idx in zip(names, rows, table_lines):
                if r[col].strip() != cell.strip():
                    raise UserError(f"{name}, line {idx[row] + 1}: {r[col].strip()!r} where {names[0]} "
                                    f"has {cell.strip()!r}; expected the same tables in every file")
            merged.append(cell)
        out[first_line] = "|" + "|".join(merged) + "|"
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("files", nargs="+", help="Markdown files with the same tables")
    parser.add_argument("--output", default=None, help="Markdown file to write")
    parser.add_argument("--digits", type=int, default=1)
    args = parser.parse_args(argv)
    try:
        texts = []
        for f in args.files:
            path = Path(f)
            if not path.is_file():
                raise UserError(f"{f}: no such file; expected a Markdown file of tables")
            texts.append(path.read_text())
        text = merge(texts, [str(f) for f in args.files], args.digits)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(text, end="")
    if args.output:
        write_text(args.output, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
