"""Paths from the command line arrive as they were: never interpolated, nothing lost."""

from __future__ import annotations

import json
import os

from hypothesis import given, settings
from hypothesis import strategies as st

from rfmpose.cli import _quote, compose_config, main

PATH_CHARS = st.characters(codec="utf-8", exclude_characters="\x00", exclude_categories=("Cs",))


@settings(max_examples=150, deadline=None)
@given(st.text(PATH_CHARS, min_size=1, max_size=24) | st.sampled_from(
    ["out/r${oc.env:HOME}.json", "a\\${x}", "end\\", "q\\'x", "${oc.decode:'1'}", "c:\\dir\\${x}"]))
def test_a_quoted_path_composes_to_itself(path):
    cfg = compose_config("predict", [f"predict.output={_quote(path)}"])
    assert cfg.predict.output == path


def test_an_output_path_with_an_interpolation_is_written_literally(tmp_path, monkeypatch):
    import numpy as np

    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(0)
    np.savez("objs.npz", points=rng.normal(0, 0.03, (1, 200, 3)) + [0, 0, 0.8], category=np.array(["mug"]))
    assert main(["predict", "--input", "objs.npz", "--output", "r${oc.env:HOME}.json",
                 "sampling.num_candidates=4", "sampling.steps=2"]) == 0
    assert os.path.isfile("r${oc.env:HOME}.json") and not (tmp_path / "r").exists()
    assert json.loads(open("r${oc.env:HOME}.json").read())[0]["category"] == "mug"
