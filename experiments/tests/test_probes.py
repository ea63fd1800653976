"""The probes of ``experiments/probes`` on the tiny world: they run on today's API and their
outputs have the shape the findings read."""

from __future__ import annotations

import json

import pytest


def test_gradient_transfer_moves_along_each_direction(tmp_path, tiny_world, tiny_fm, probe, capsys):
    """Every direction is scored, a step along the PPO gradient changes the held-out score, a
    random one (spread over every weight) does not measurably, and too few objects is a
    one-line error."""
    tool = probe("gradient_transfer")
    out = tmp_path / "transfer.json"
    assert tool.main(["--fm", str(tiny_fm), "--root", str(tiny_world), "--sizes", "4", "8", "--held-out", "8",
                      "--batch", "4", "--steps", "0.5", "--out", str(out),
                      "--set", "rollout_steps=5", "--set", "critic_points=8", "--set", "critic_hidden_dim=16"]) == 0
    res = json.loads(out.read_text())
    assert set(res["gradient_norms"]) == {"ppo_4", "ppo_8", "fm_8", "random"}
    assert all(v > 0 for v in res["gradient_norms"].values())
    base = res["base"]["held_out"]
    assert res["moves"]["ppo_8@0.5"]["held_out"][0] != base[0]
    assert res["moves"]["random@0.5"]["held_out"][0] == pytest.approx(base[0], abs=2e-3)
    with pytest.raises(SystemExit):
        tool.main(["--fm", str(tiny_fm), "--root", str(tiny_world), "--sizes", "4000", "--held-out", "8", "--batch", "4"])
    assert "fewer training or test objects" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        tool.main(["--fm", str(tiny_fm), "--root", str(tiny_world), "--set", "exploration=every_step"])
    assert "read the critic" in capsys.readouterr().err


def test_ppo_probe_smoke(tmp_path, tiny_world, tiny_fm, probe):
    """Two updates of the shuffled-advantage control on fixed training objects, after the
    start's evaluation (its stochastic-rollout errors included)."""
    tool = probe("ppo_probe")
    out = tmp_path / "probe.jsonl"
    assert tool.main(["--fm", str(tiny_fm), "--root", str(tiny_world), "--out", str(out), "--updates", "2",
                      "--every", "3", "--val", "32", "--fixed-train", "32", "--shuffle-advantages",
                      "--set", "rollout_steps=3", "--set", "rollouts_per_object=2", "--set", "groups_per_object=2",
                      "--set", "critic_points=8", "--set", "critic_hidden_dim=16", "--set", "critic_epochs=1"]) == 0
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    evals = [rec for rec in lines if "update" in rec]
    updates = [rec for rec in lines if "u" in rec]
    assert [rec["update"] for rec in evals] == [0] and [rec["u"] for rec in updates] == [1, 2]
    for rec in evals:
        assert set(rec["mean"]) == set(rec["value"]) == set(rec["train_mean"]) and "5deg2cm" in rec["mean"]
        assert rec["stochastic_median_rot_deg"] >= 0 and rec["stochastic_median_trans_cm"] >= 0
    assert all("reward_rot" in rec and "approx_kl" in rec for rec in updates)


def test_connected_core_keeps_a_compact_cloud_and_drops_a_far_cluster(probe):
    import torch

    connected = probe("cloud_filters").ConnectedCore()
    g = torch.Generator().manual_seed(0)
    obj = torch.nn.functional.normalize(torch.randn(1, 200, 3, generator=g), dim=-1) * 0.05 + torch.tensor([0, 0, 0.7])
    out, kept = connected(obj)
    assert torch.equal(out, obj) and kept.item() == 1.0
    wall = torch.rand(1, 20, 3, generator=g) * 0.05 + torch.tensor([0, 0, 2.5])
    out, kept = connected(torch.cat([obj, wall], 1))
    assert abs(kept.item() - 200 / 220) < 1e-6 and (out[0, :, 2] < 1.0).all()


def test_refiner_probe_trains_and_scores_every_pass(tiny_world, tiny_fm, probe):
    """A few refiner steps on the tiny world, then the per-category table of the flow's estimate
    and of each refinement pass, clean and under the detector model."""
    results = probe("refiner").main(["--ckpt", str(tiny_fm), "--root", str(tiny_world), "--steps", "3",
                                     "--passes", "2"])
    assert set(results) == {"auto+markley@0", "auto+markley@1"}  # no size head: no box_fit row
    for table in results.values():
        assert set(table) == {0, 1, 2}
        assert all(len(row) == 2 * 6 + 2 for row in table.values())
        assert table[1] != table[0]  # the refiner moved the estimates


@pytest.mark.parametrize("net", ["scorer", "critic"])
def test_scorer_probe_trains_and_ranks(tiny_world, probe, net):
    """A few steps of either network on the tiny world (the bundled model's candidates: it has
    the size head the scorer reads), then the per-category table of every ranking."""
    from rfmpose.api import DEFAULT_MODEL

    results = probe("scorer").main(["--ckpt", str(DEFAULT_MODEL), "--root", str(tiny_world), "--steps", "2",
                                    "--points", "16", "--train-candidates", "4", "--ratios", "0.2",
                                    "--strengths", "0", "--net", net])
    table = results["strength 0"]
    assert set(table) == {"box_fit+mode", "scorer 0.2+mode", "scorer 0.2+markley", "box 0.6 → scorer 0.2+mode"}
    assert all(len(row) == 2 * 6 + 2 for row in table.values())


def test_scorer_inputs_probe_caches_fits_and_ranks(tmp_path, tiny_world, probe):
    """The candidate cache on the tiny world, two variants over two seeds (saved, then loaded
    again), the ensemble row and the diagnostic rows."""
    args = ["--cache", str(tmp_path / "cache.pt"), "--passes", "1", "--train-root", str(tiny_world),
            "--val-root", str(tiny_world), "--variants", "base,normals_offset", "--seeds", "0,1", "--steps", "6",
            "--save-dir", str(tmp_path / "nets"), "--ensemble", "--diagnose"]
    results = probe("scorer_inputs").main(args)
    assert set(results) == {(v, s) for v in ("base", "normals_offset") for s in (0, 1, "ensemble")}
    clean, noisy = results[("base", 0)]
    assert len(clean) == len(noisy) >= 2 and all(0 <= x <= 100 for x in clean)
    assert len(list((tmp_path / "nets").iterdir())) == 4
    assert probe("scorer_inputs").main(args) == results  # the cache and the nets, loaded


def test_second_pass_probe_scores_every_pass(tiny_world, probe):
    from rfmpose.api import DEFAULT_MODEL

    results = probe("second_pass").main(["--ckpt", str(DEFAULT_MODEL), "--root", str(tiny_world), "--seeds", "0",
                                         "--strengths", "0"])
    table = results[(0.0, 0)]
    assert set(table) == set(probe("second_pass").PASSES)
    assert len({len(row) for row in table.values()}) == 1


def test_icp_propagation_carries_each_instance_from_its_perturbed_start(tmp_path, probe, capsys):
    """On a tiny world's sequence: one line per sequence and one over all, a 5°5cm per category."""
    from rfmpose.data.synth import generate_world
    from rfmpose.testing.fixtures import TINY_WORLD

    world = generate_world(tmp_path / "seqworld", seed=0, progress=False,
                           **{**TINY_WORLD, "train_scenes": 0, "test_scenes": 0, "train_shapes": 0})
    seq = world / "seq" / "scene_1"
    assert probe("icp_propagation").main([str(seq), "--points", "128"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith(str(seq) + " 5°5cm ") and lines[-1].startswith("all 5°5cm ")
    assert lines[-1].split(": ", 1)[1] == lines[0].split(": ", 1)[1]  # one sequence: the same table
