"""Report tables: layout, percentages, missing values, IoU columns only when present."""

import math

from rfmpose.metrics.report import (
    column_label,
    eval_tables,
    format_category_table,
    format_table,
)


def test_method_table_layout():
    rows = [
        ("baseline: centroid", {"5deg2cm": 0.0, "5deg5cm": 0.012, "10deg2cm": 0.1,
                                "10deg5cm": 0.2}),
        ("RFM-Pose", {"5deg2cm": 0.5, "5deg5cm": 0.6, "10deg2cm": 0.7, "10deg5cm": 0.805}),
    ]
    text = format_table(rows)
    lines = text.splitlines()
    assert lines[0].split("|")[1:-1] == [
        " Method             ", " 5°2cm ", " 5°5cm ", " 10°2cm ", " 10°5cm "]
    assert lines[2].startswith("| baseline: centroid |") and "1.2" in lines[2]
    assert lines[3].split("|")[2:-1] == ["  50.0 ", "  60.0 ", "   70.0 ", "   80.5 "]
    assert "IoU" not in text
    assert len({len(x) for x in lines}) == 1  # aligned


def test_iou_columns_when_present_and_missing_values():
    rows = {"a": {"IoU50": 0.25, "5deg2cm": float("nan")}, "b": {"5deg2cm": 0.1}}
    text = format_table(rows, title="T")
    lines = text.splitlines()
    assert lines[0] == "T"
    assert [c.strip() for c in lines[1].split("|")[1:-1]] == [
        "Method", "IoU50", "5°2cm", "5°5cm", "10°2cm", "10°5cm"]
    a = [c.strip() for c in lines[3].split("|")[1:-1]]
    b = [c.strip() for c in lines[4].split("|")[1:-1]]
    assert a == ["a", "25.0", "-", "-", "-", "-"]
    assert b == ["b", "-", "10.0", "-", "-", "-"]


def test_category_table_order_and_errors():
    per = {"mug": {"5deg2cm": 0.5, "rot_err": 12.345, "count": 2},
           "bottle": {"5deg2cm": 1.0, "rot_err": 1.0, "count": 1},
           "can": {"5deg2cm": math.nan, "rot_err": math.nan, "count": 0}}
    text = format_category_table(per, {"5deg2cm": 0.75, "rot_err": 6.67})
    names = [ln.split("|")[1].strip() for ln in text.splitlines()[2:]]
    assert names == ["bottle", "mug", "mean"]  # NOCS order, empty can left out, mean last
    assert "12.35" in text and "rot (°)" in text and "| n |" in text
    assert column_label("10deg5cm") == "10°5cm" and column_label("IoU25") == "IoU25"


def test_eval_tables_combines_accuracy_and_map():
    metrics = {
        "accuracy": {"mean": {"5deg2cm": 0.1, "5deg5cm": 0.2, "10deg2cm": 0.3, "10deg5cm": 0.4},
                     "per_category": {"camera": {"5deg2cm": 0.1, "count": 3}}},
        "map": {"mean": {"5deg2cm": 0.05, "IoU50": 0.9}, "per_category": {}},
    }
    text = eval_tables(metrics, "m")
    acc_block, map_block, cat_block = text.split("\n\n")
    assert acc_block.startswith("Accuracy (%)") and "90.0" in acc_block and "IoU50" in acc_block
    assert map_block.startswith("NOCS mAP (%)") and "5.0" in map_block
    assert "camera" in cat_block and "mean" in cat_block
