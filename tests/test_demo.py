"""The quick start's main job, end to end on the tiny world (``debug=fast``)."""

import json
import os

import pytest

from rfmpose import demo


@pytest.mark.e2e
def test_demo_trains_both_stages_and_evaluates(tiny_world, tmp_path, capsys):
    paths = demo.run(["debug=fast", "ppo.critic_warmup_updates=1", "ppo.rollouts_per_object=2"], root=str(tmp_path / "demo"))
    out = capsys.readouterr().out
    assert os.path.isfile(paths["fm_ckpt"]) and os.path.isfile(paths["ppo_ckpt"])
    for key in ("metrics_baseline", "metrics_fm", "metrics_ppo"):
        metrics = json.loads(open(paths[key]).read())
        assert metrics["num_instances"] > 0
    assert "RFM-Pose RL + value (stage 2)" in out and "baseline: centroid" in out
    # It ends with the command that opens the viewer on the stage-2 evaluation, candidates saved.
    assert out.rstrip().endswith(f"rfmpose view {paths['view']}")
    assert os.path.isfile(os.path.join(paths["view"], "candidates.npz"))
