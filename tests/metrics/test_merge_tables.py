"""tools/merge_tables.py: the tables of several seeds' runs, merged cell by cell."""

import pytest

RUN = """Wall time: {wall} s.

### 1. Effect of RL refinement
| Method | 5°2cm | 10°5cm |
|:--|--:|--:|
| Flow + mean | {a} | **{b}** |
| RL + value | {c} ± 0.5 | 70.0 |
"""


def test_numeric_cells_become_mean_and_half_range_and_text_is_kept(tmp_path, tool):
    merge_tables = tool("merge_tables")
    files = []
    for i, (a, b, c) in enumerate([(50.0, 70.0, 55.0), (52.0, 71.0, 57.0), (54.0, 75.0, 56.0)]):
        path = tmp_path / f"s{i}.md"
        path.write_text(RUN.format(wall=40 + i, a=a, b=b, c=c))
        files.append(str(path))
    out = tmp_path / "merged.md"
    assert merge_tables.main([*files, "--output", str(out)]) == 0
    text = out.read_text()
    assert "Wall time: 40 s." in text and "### 1. Effect of RL refinement" in text
    assert "| Method | 5°2cm | 10°5cm |" in text and "|:--|--:|--:|" in text
    assert "| Flow + mean | 52.0 ± 2.0 | 72.0 ± 2.5 |" in text
    assert "| RL + value | 56.0 ± 1.0 | 70.0 ± 0.0 |" in text  # a given spread counts by its mean


def test_tables_that_differ_are_a_one_line_error(tmp_path, tool, capsys):
    merge_tables = tool("merge_tables")
    a, b = tmp_path / "a.md", tmp_path / "b.md"
    a.write_text(RUN.format(wall=1, a=1, b=2, c=3))
    b.write_text(RUN.format(wall=1, a=1, b=2, c=3).replace("RL + value", "RL + box fit"))
    assert merge_tables.main([str(a), str(b)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "b.md, line 7" in err and "'RL + box fit'" in err
    assert merge_tables.main([str(a), str(tmp_path / "missing.md")]) == 2
    assert "missing.md: no such file" in capsys.readouterr().err
    b.write_text(RUN.format(wall=1, a=1, b=2, c=3) + "| extra | 1 | 2 |\n")
    assert merge_tables.main([str(a), str(b)]) == 2
    assert "table lines" in capsys.readouterr().err


@pytest.mark.parametrize("cell, value", [("53.7", 53.7), ("**58.7**", 58.7), ("-1.5 ± 0.2", -1.5)])
def test_number_cells(tool, cell, value):
    match = tool("merge_tables")._NUMBER.match(cell)
    assert match is not None and float(match.group(2)) == value
