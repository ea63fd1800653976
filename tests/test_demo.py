"""The quick start's main job, end to end on the tiny world (``debug=fast``)."""

import json
import os

import pytest

from rfmpose import demo


@pytest.mark.e2e
def test_demo_trains_the_bundled_recipe_and_evaluates_it_beside_the_bundled_model(tiny_world, tmp_path, capsys):
    paths = demo.run(["debug=fast", "ppo.critic_warmup_updates=1", "ppo.rollouts_per_object=2"],
                     root=str(tmp_path / "demo"), ppo=True)
    out = capsys.readouterr().out
    for key in ("fm_ckpt", "scorer_ckpt", "ppo_ckpt"):
        assert os.path.isfile(paths[key]), key
    for key in ("baseline", "fm", "scorer", "ppo", "bundled"):
        metrics = json.loads(open(paths[f"metrics_{key}"]).read())
        assert metrics["num_instances"] > 0
        assert demo.LABELS[key] in out
    assert "experiment=bundled" in out and "stage=scorer" in out
    scorer = json.loads(open(paths["metrics_scorer"]).read())
    assert scorer["method"].startswith("scorer:")  # the demo's model ranks by its own scorer
    # It ends with the command that opens the viewer on the demo model's evaluation, candidates saved.
    assert out.rstrip().endswith(f"rfmpose view {paths['view']}")
    assert os.path.isfile(os.path.join(paths["view"], "candidates.npz"))


def test_the_demo_keeps_its_epochs_out_of_a_debug_run():
    assert demo._epochs(20, ["debug=fast"]) == []
    assert demo._epochs(20, []) == ["trainer.max_epochs=20", "trainer.check_val_every_n_epoch=20"]
