"""``rfmpose eval`` draws per object, as the API does: a pose never depends on the batch."""

from __future__ import annotations

import json

import numpy as np

from rfmpose.cli import main

FAST = ["sampling.num_candidates=6", "sampling.steps=3", "eval.map=false"]


def _poses(tiny_world, ckpt, run, *extra):
    assert main(["eval", f"ckpt={ckpt}", f"data.root={tiny_world}", f"run_dir={run}", *FAST, *extra]) == 0
    recs = [json.loads(line) for line in (run / "predictions.jsonl").read_text().splitlines()]
    return {(r["frame_id"], r["instance_id"]): (np.array(r["R_pred"]), np.array(r["t_pred"])) for r in recs}


def test_poses_do_not_depend_on_the_batch_size(tiny_world, fm_ckpt, tmp_path):
    one = _poses(tiny_world, fm_ckpt, tmp_path / "b1", "data.batch_size=1")
    five = _poses(tiny_world, fm_ckpt, tmp_path / "b5", "data.batch_size=5")
    assert one.keys() == five.keys() and len(one) > 5
    for key in one:
        np.testing.assert_allclose(one[key][0], five[key][0], atol=1e-5, err_msg=str(key))
        np.testing.assert_allclose(one[key][1], five[key][1], atol=1e-5, err_msg=str(key))


def test_the_evaluation_seed_changes_the_prior_draws(tiny_world, fm_ckpt, tmp_path):
    a = _poses(tiny_world, fm_ckpt, tmp_path / "s0", "seed=0")
    b = _poses(tiny_world, fm_ckpt, tmp_path / "s1", "seed=1")
    assert any(not np.allclose(a[k][0], b[k][0], atol=1e-4) for k in a)
