"""Atomic writes leave the old file intact on failure and no temporary files behind."""

import os

import pytest

from rfmpose.fileio import atomic_write, torch_save, write_json


def test_replaces_on_success(tmp_path):
    target = tmp_path / "out.json"
    write_json(target, {"a": 1})
    write_json(target, {"a": 2})
    assert target.read_text().strip().replace(" ", "").replace("\n", "") == '{"a":2}'
    assert os.listdir(tmp_path) == ["out.json"]


def test_failure_keeps_the_previous_file(tmp_path):
    target = tmp_path / "metrics.json"
    target.write_text("good")
    with pytest.raises(RuntimeError):
        with atomic_write(target) as fh:
            fh.write("half")
            raise RuntimeError("interrupted")
    assert target.read_text() == "good"
    assert os.listdir(tmp_path) == ["metrics.json"]


def test_torch_save_round_trip(tmp_path):
    import torch

    torch_save({"x": torch.arange(3)}, tmp_path / "a.pt")
    assert torch.load(tmp_path / "a.pt", weights_only=True)["x"].tolist() == [0, 1, 2]


def test_json_is_strict_and_converts_arrays(tmp_path):
    import json
    import math

    import numpy as np
    import torch

    write_json(tmp_path / "m.json", {"nan": math.nan, "inf": [1.0, math.inf], "t": torch.tensor([0.5]),
                                     "a": np.float32(2.0), "tuple": (1, 2)})
    assert json.loads((tmp_path / "m.json").read_text()) == {"nan": None, "inf": [1.0, None], "t": [0.5],
                                                            "a": 2.0, "tuple": [1, 2]}
