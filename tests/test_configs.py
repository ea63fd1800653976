"""Every option of every config group composes, and the config tree ships in the wheel."""

import os
import subprocess
import sys
import zipfile

import pytest
from omegaconf import OmegaConf

from rfmpose.cli import compose_config, config_dir

GROUPS = sorted(
    d for d in os.listdir(config_dir()) if os.path.isdir(os.path.join(config_dir(), d)) and not d.startswith("_")
)
CASES = [
    (group, f[:-5])
    for group in GROUPS
    for f in sorted(os.listdir(os.path.join(config_dir(), group)))
    if f.endswith(".yaml")
]


def test_groups_are_the_documented_ones():
    expected = {"stage", "data", "encoder", "pose", "integrator", "ranker", "aggregator", "trainer", "debug", "experiment"}
    assert expected <= set(GROUPS)


@pytest.mark.parametrize(("group", "option"), CASES, ids=[f"{g}={o}" for g, o in CASES])
def test_every_option_composes_and_resolves(group, option):
    cfg = compose_config("fit", [f"{group}={option}"])
    OmegaConf.resolve(cfg)
    assert cfg.task == "fit"


@pytest.mark.parametrize("group", ["encoder", "pose", "integrator", "ranker", "aggregator", "data"])
def test_component_groups_name_a_registered_component(group):
    from rfmpose import registry

    kind = "datamodule" if group == "data" else group
    for option in [o for g, o in CASES if g == group]:
        cfg = compose_config("fit", [f"{group}={option}"])
        assert cfg[group].name in registry.names(kind), f"{group}/{option}.yaml names an unknown {kind}"


def test_stage_is_an_ordinary_override():
    assert compose_config("fit", []).stage.name == "fm"
    assert compose_config("fit", ["stage=ppo"]).stage.name == "ppo"


def test_ppo_defaults_and_the_papers_form():
    cfg = compose_config("fit", ["stage=ppo"])
    assert (cfg.data.batch_size, cfg.ppo.actor_optimizer, cfg.ppo.exploration, cfg.ppo.ppo_epochs) == (256, "sgd", "one_step", 1)
    assert compose_config("fit", []).data.batch_size == 32  # stage 1 keeps its batch
    paper = compose_config("fit", ["stage=ppo", "experiment=ppo_paper"])
    assert (paper.data.batch_size, paper.ppo.actor_optimizer, paper.ppo.exploration, paper.ppo.minibatch_size,
            paper.ppo.anchor_coef) == (32, "adam", "every_step", 1024, 0.1)
    assert (paper.ppo.actor_lr, paper.ppo.actor_clip_grad_norm, paper.ppo.ppo_epochs, paper.trainer.max_epochs,
            paper.trainer.val_check_interval) == (1e-4, 1.0, 5, 1, 0.25)
    # the point-reading critic in its own passes by default; the paper's critic in its form
    assert (cfg.ppo.critic_points, cfg.ppo.critic_states, cfg.ppo.critic_epochs, cfg.trainer.max_epochs) == (64, "auto", 8, 4)
    assert (paper.ppo.critic_points, paper.ppo.critic_states, paper.ppo.critic_epochs) == (0, "auto", 0)
    # the command line still wins over both
    assert compose_config("fit", ["stage=ppo", "data.batch_size=64"]).data.batch_size == 64


def test_ppo_config_defaults_are_the_modules():
    """`rfmpose fit stage=ppo` and `PPOModule.from_fm_checkpoint(path)` train the same way."""
    import inspect

    from rfmpose.training.ppo import PPOModule

    cfg = compose_config("fit", ["stage=ppo"]).ppo
    params = inspect.signature(PPOModule.__init__).parameters
    for key, value in cfg.items():
        if key == "rollout_steps":  # ${sampling.steps}
            value = compose_config("fit", []).sampling.steps
        assert params[key].default == value, key


def test_wheel_ships_the_config_tree(tmp_path):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), root],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    (wheel,) = [p for p in os.listdir(tmp_path) if p.endswith(".whl")]
    with zipfile.ZipFile(tmp_path / wheel) as zf:
        names = set(zf.namelist())
        zf.extractall(tmp_path / "site")
    assert "rfmpose/configs/config.yaml" in names
    for group, option in CASES:
        assert f"rfmpose/configs/{group}/{option}.yaml" in names
    # The installed tree composes on its own, outside the source checkout.
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import rfmpose.cli as c; "
        "assert c.config_dir().startswith(sys.argv[1]), c.config_dir(); "
        "cfg = c.compose_config('fit', ['stage=ppo']); print(cfg.stage.name)"
    )
    run = subprocess.run([sys.executable, "-c", code, str(tmp_path / "site")], capture_output=True, text=True, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "ppo"
