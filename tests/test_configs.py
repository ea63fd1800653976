"""Every option of every config group composes, and the config tree ships in the wheel."""

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from rfmpose.cli import compose_config, config_dir

ASSETS = Path(__file__).resolve().parents[1] / "rfmpose" / "assets"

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
    assert paper.preset.name == "ppo_paper" and paper.preset.stage == "ppo"
    assert (paper.data.batch_size, paper.ppo.actor_optimizer, paper.ppo.exploration, paper.ppo.minibatch_size,
            paper.ppo.value_target, paper.ppo.train_encoder) == (256, "adam", "every_step", 1024, "advantage", True)
    assert (paper.ppo.sigma, paper.ppo.reward_bonus, paper.ppo.target_kl, paper.ppo.critic_warmup_updates) == (0.2, 1.0, 0.0, 0)
    assert (paper.ppo.actor_lr, paper.ppo.actor_clip_grad_norm, paper.ppo.ppo_epochs, paper.trainer.max_epochs,
            paper.trainer.val_check_interval) == (3e-6, 1.0, 5, 4, 1.0)
    # the point-reading critic in its own passes by default; the paper's critic in its form
    assert (cfg.ppo.critic_points, cfg.ppo.critic_epochs, cfg.trainer.max_epochs) == (64, 8, 4)
    assert (paper.ppo.critic_points, paper.ppo.critic_epochs, paper.ppo.critic_minibatch_size) == (0, 5, 1024)
    # the command line still wins over both
    assert compose_config("fit", ["stage=ppo", "data.batch_size=64"]).data.batch_size == 64
    assert compose_config("fit", ["stage=ppo", "experiment=ppo_paper", "ppo.sigma=0.3"]).ppo.sigma == 0.3


def test_real275_presets_are_the_papers_setup_for_each_stage():
    fm = compose_config("fit", ["experiment=real275"])
    assert (fm.preset.name, fm.preset.stage, fm.stage.name) == ("real275", "fm", "fm")
    ppo = compose_config("fit", ["stage=ppo", "experiment=real275_ppo"])
    assert (ppo.preset.name, ppo.preset.stage, ppo.stage.name) == ("real275_ppo", "ppo", "ppo")
    for cfg in (fm, ppo):
        assert (cfg.data.name, cfg.encoder.name, cfg.data.num_points, cfg.data.batch_size) == ("nocs", "pointnet2", 1024, 256)
        assert (cfg.sampling.num_candidates, cfg.sampling.steps) == (50, 20)
        assert cfg.trainer.accelerator == compose_config("fit", ["trainer=gpu"]).trainer.accelerator
    paper = compose_config("fit", ["stage=ppo", "experiment=ppo_paper"]).ppo
    assert OmegaConf.to_container(ppo.ppo, resolve=True) == OmegaConf.to_container(paper, resolve=True)


def test_ppo_config_defaults_are_the_modules():
    """`rfmpose fit stage=ppo` and `PPOModule.from_fm_checkpoint(path)` train the same way: the
    ppo section is PPOSettings, with the H of inference as the rollouts' H."""
    import dataclasses

    from rfmpose.training.ppo import PPOModule
    from rfmpose.training.settings import PPOSettings

    cfg = compose_config("fit", ["stage=ppo"])
    OmegaConf.resolve(cfg)
    section = OmegaConf.to_container(cfg.ppo)
    assert set(section) == {f.name for f in dataclasses.fields(PPOSettings)}
    assert section["rollout_steps"] is None  # the H of inference, resolved by the module
    assert PPOSettings(**section) == PPOSettings()
    module = PPOModule({"encoder": {"name": "pointnet", "widths": [16, 32]}})
    assert module.settings == PPOSettings(**{**section, "rollout_steps": module.validation.steps})


def test_fm_config_defaults_are_the_modules():
    """`rfmpose fit stage=fm` trains with the loss and optim defaults of FlowMatchingModule."""
    from rfmpose.training.fm import FlowMatchingModule
    from rfmpose.training.settings import LossSettings, OptimSettings

    cfg = compose_config("fit", [])
    assert LossSettings(**OmegaConf.to_container(cfg.loss, resolve=True)) == LossSettings()
    assert OptimSettings(**OmegaConf.to_container(cfg.optim, resolve=True)) == OptimSettings()
    module = FlowMatchingModule({"encoder": {"name": "pointnet", "widths": [16, 32]}})
    assert (module.loss_settings, module.optim_settings) == (LossSettings(), OptimSettings())


def test_inference_config_defaults_are_the_apis():
    """`rfmpose eval/predict/track` and `PoseEstimator` estimate alike by default: the config's
    groups choose the components InferenceSettings names, and its sampling section is the schema."""
    from rfmpose.inference.settings import InferenceSettings, from_config
    from rfmpose.registry import split_spec
    from rfmpose.tracking.module import TrackSettings

    default = InferenceSettings()
    read = from_config(compose_config("eval", []))
    for name in ("ranker", "aggregator", "cloud_filter"):
        assert split_spec(getattr(read, name))[0] == getattr(default, name)
    same = ("num_candidates", "steps", "keep_ratio", "refine", "backend", "precision", "num_points", "max_batch")
    assert all(getattr(read, name) == getattr(default, name) for name in same)
    assert TrackSettings().detect == default


def test_eval_config_defaults_are_the_settings_class():
    """The ``eval:`` section of config.yaml holds EvalSettings' defaults, key for key."""
    import dataclasses

    from omegaconf import OmegaConf

    from rfmpose.tasks.eval import EvalSettings

    section = OmegaConf.to_container(compose_config("eval", []).eval)
    assert section == dataclasses.asdict(EvalSettings())
    assert EvalSettings.from_config(compose_config("eval", ["eval.split=val"])).split == "val"


def test_track_config_defaults_are_the_settings_class():
    """The ``track:`` keys of TrackSettings default as in config.yaml (``steps: null`` is H′ of the
    single-frame steps, the class's 6 for H = 20)."""
    from rfmpose.tracking.module import TrackSettings
    from rfmpose.tracking.runner import settings_from_config

    read = settings_from_config(compose_config("track", []))
    default = TrackSettings(init=read.init, detect=read.detect)  # the detect settings: the test above
    assert read == default


def test_k_h_and_rho_have_one_default_in_the_code():
    """The one grep of the issue: K, H and ρ are given a default once, in InferenceSettings."""
    import re

    root = Path(__file__).resolve().parents[1] / "rfmpose"
    pattern = re.compile(r"\b(num_candidates|steps|keep_ratio)\s*(:\s*\w+\s*)?=\s*(50|20|0\.3)\b")
    hits = [f"{p.relative_to(root)}:{i}" for p in root.rglob("*.py")
            for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1) if pattern.search(line)]
    assert hits == ["inference/settings.py:" + str(i) for i in _lines_of_defaults()], hits


def _lines_of_defaults() -> list[int]:
    import inspect

    from rfmpose.inference import settings

    lines = inspect.getsource(settings).splitlines()
    return [i for i, line in enumerate(lines, 1)
            if line.strip().startswith(("num_candidates: int = 50", "steps: int = 20", "keep_ratio: float = 0.3"))]


@pytest.mark.e2e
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


def test_bundled_preset_is_the_recipe_of_the_bundled_model():
    from rfmpose.inference.checkpoints import load_pose_model

    cfg = compose_config("fit", ["experiment=bundled"])
    assert (cfg.preset.name, cfg.preset.stage, cfg.data.name) == ("bundled", "fm", "synth")
    assert (cfg.optim.schedule, cfg.trainer.max_epochs) == ("cosine", 40)
    assert cfg.data.train_mask_noise.strength > 0 and cfg.cloud_filter.name == "trim"
    model, _ = load_pose_model(ASSETS / "default_model.ckpt")
    assert model.spec["encoder"] == OmegaConf.to_container(cfg.encoder, resolve=True)
