"""load_estimator: baselines, checkpoints of either stage as PoseEstimators, and every bad file
as a UserError."""

import sys
from pathlib import Path

import lightning
import pytest
import torch

from rfmpose import PoseEstimator
from rfmpose.errors import UserError
from rfmpose.inference.estimators import CentroidEstimator
from rfmpose.inference.loading import load_estimator
from rfmpose.models.pose_model import PoseModel

ROOT = Path(__file__).resolve().parents[2]

TINY = {"encoder": {"name": "pointnet", "widths": [16, 32]},
        "velocity": {"time_embed_dim": 16, "pose_embed_dim": 32, "hidden_dim": 32}}


def _save(module, path):
    """Save ``module`` as Lightning's trainer does (state, hyper-parameters, the rfmpose mark)."""
    ckpt = {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
            "pytorch-lightning_version": lightning.__version__}
    module.on_save_checkpoint(ckpt)
    torch.save(ckpt, path)
    return path


def _tiny_fm_checkpoint(path):
    from rfmpose.training.fm import FlowMatchingModule

    torch.manual_seed(0)
    return _save(FlowMatchingModule(TINY, loss={"repeats": 2}, optim={"ema_decay": 0.9}), path)


def test_centroid_baseline():
    est = load_estimator("baseline:centroid")
    assert isinstance(est, CentroidEstimator) and est.name == "baseline: centroid"
    pts = torch.tensor([[[0.0, 0, 1], [0.2, 0, 1], [0.1, 0.3, 1]]])
    out = est.estimate_samples({"points": pts})
    assert torch.allclose(out["t"], torch.tensor([[0.1, 0.1, 1.0]]))
    assert torch.equal(out["R"], torch.eye(3)[None])


def test_unknown_baseline_and_no_ckpt():
    with pytest.raises(UserError, match="nope.*centroid"):
        load_estimator("baseline:nope")
    with pytest.raises(UserError, match="ckpt="):
        load_estimator(None)


def test_missing_directory_corrupt_and_foreign_files(tmp_path):
    missing = tmp_path / "missing.ckpt"
    with pytest.raises(UserError, match=f"{missing}.*does not exist"):
        load_estimator(str(missing))
    with pytest.raises(UserError, match="not a file"):
        load_estimator(str(tmp_path))
    corrupt = tmp_path / "corrupt.ckpt"
    corrupt.write_bytes(b"\x00not a checkpoint at all" * 10)
    with pytest.raises(UserError, match=f"{corrupt}.*cannot be read.*expected"):
        load_estimator(str(corrupt))
    truncated = tmp_path / "truncated.ckpt"
    good = tmp_path / "good.ckpt"
    torch.save({"rfmpose": {"stage": "fm"}, "state_dict": {"w": torch.ones(100)}}, good)
    truncated.write_bytes(good.read_bytes()[:200])
    with pytest.raises(UserError, match="cannot be read"):
        load_estimator(str(truncated))
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(UserError, match=f"{foreign} is not an rfmpose checkpoint"):
        load_estimator(str(foreign))
    odd = tmp_path / "odd.ckpt"
    torch.save({"rfmpose": {"stage": "gan"}}, odd)
    with pytest.raises(UserError, match=f"{odd}: expected a stage fm, ppo or scorer checkpoint, got stage 'gan'"):
        load_estimator(str(odd))


def test_fm_checkpoint_gives_a_pose_estimator_with_the_configs_settings(tmp_path, monkeypatch):
    from rfmpose.inference import checkpoints
    from rfmpose.inference.aggregators import MeanAggregator
    from rfmpose.inference.rankers import RandomRanker
    from rfmpose.inference.refinement import Refinement

    path = _tiny_fm_checkpoint(tmp_path / "fm.ckpt")
    loads = []
    real_load = torch.load

    def spy_load(f, *args, **kwargs):
        loads.append((str(f), kwargs.get("map_location"), kwargs.get("weights_only")))
        return real_load(f, *args, **kwargs)

    monkeypatch.setattr(checkpoints.torch, "load", spy_load)
    cfg = {"sampling": {"num_candidates": 7, "steps": 3, "keep_ratio": 0.5, "refine": {"start": 0.8, "steps": 4}},
           "ranker": {"name": "random"}, "aggregator": {"name": "mean"}}
    est = load_estimator(str(path), device="cpu", cfg=cfg)
    assert isinstance(est, PoseEstimator) and est.name == "fm: fm" and est.stage == "fm"
    assert loads == [(str(path), "cpu", True)]  # one read, weights only
    assert not est.model.training  # eval mode
    assert (est.settings.num_candidates, est.settings.steps, est.keep_ratio) == (7, 3, 0.5)
    assert est.settings.refine == Refinement(passes=1, start=0.8, steps=4)
    assert isinstance(est.ranker, RandomRanker) and isinstance(est.settings.aggregator, MeanAggregator)
    calls = []
    inner = est.model.sample

    def spy_sample(points, num_candidates=50, steps=20, **kw):
        calls.append((num_candidates, steps))
        return inner(points, num_candidates, steps, **kw)

    est.model.sample = spy_sample
    out = est.estimate_samples({"points": torch.randn(2, 64, 3), "frame_id": ["a", "b"]},
                               return_candidates=True)
    assert out["R"].shape == (2, 3, 3) and out["t"].shape == (2, 3) and calls == [(7, 3), (7, 4)]
    assert out["candidates_R"].shape == (2, 7, 3, 3)


def test_a_ppo_checkpoint_loads_without_the_training_recipes(tmp_path, monkeypatch):
    """Inference builds the PoseModel a checkpoint describes; it needs neither training module."""
    from rfmpose.training.ppo import PPOModule

    fm_path = _tiny_fm_checkpoint(tmp_path / "fm.ckpt")
    path = _save(PPOModule.from_fm_checkpoint(str(fm_path), critic_hidden_dim=32, critic_points=8),
                 tmp_path / "ppo.ckpt")
    for name in ("rfmpose.training.ppo", "rfmpose.training.ppo.module", "rfmpose.training.fm"):
        monkeypatch.setitem(sys.modules, name, None)  # import → ImportError
    est = load_estimator(str(path), cfg={"sampling": {"num_candidates": 4, "steps": 2}})
    assert isinstance(est, PoseEstimator) and est.name == "ppo: ppo" and est.stage == "ppo"
    assert est.model.critic is not None
    out = est.estimate_samples({"points": torch.randn(2, 64, 3)}, return_candidates=True)
    assert out["R"].shape == (2, 3, 3) and out["candidates_v_rot"].shape == (2, 4)
    bare = tmp_path / "bare.ckpt"
    torch.save({"rfmpose": {"stage": "ppo"}}, bare)
    with pytest.raises(UserError, match=f"checkpoint {bare}: holds no .state_dict.") as info:
        load_estimator(str(bare))
    assert "\n" not in str(info.value)


class Opaque:
    """A picklable object that ``torch.load(weights_only=True)`` refuses."""

    def __init__(self, value=3):
        self.value = value


def test_a_checkpoint_holding_objects_is_refused_not_unpickled(tmp_path):
    from rfmpose.inference.checkpoints import read_checkpoint

    path = tmp_path / "hp.ckpt"
    torch.save({"rfmpose": {"stage": "fm"}, "hyper_parameters": {"cfg": Opaque()}}, path)
    with pytest.raises(Exception):
        torch.load(path, weights_only=True)  # the premise
    with pytest.raises(UserError, match=f"checkpoint {path} holds Python objects that are not plain data .*Opaque.*"
                                        "convert_checkpoint.py --i-trust-this-file") as info:
        read_checkpoint(path)
    assert "\n" not in str(info.value)
    plain = tmp_path / "plain.ckpt"
    torch.save({"rfmpose": {"stage": "fm"}, "state_dict": {"w": torch.zeros(2)}}, plain)
    assert torch.equal(read_checkpoint(plain)["state_dict"]["w"], torch.zeros(2))


def test_convert_checkpoint_tool_makes_a_refused_file_loadable(tmp_path, tool):
    from rfmpose.inference.checkpoints import read_checkpoint

    tool = tool("convert_checkpoint")
    from omegaconf import OmegaConf

    old, new = tmp_path / "old.ckpt", tmp_path / "new.ckpt"
    torch.save({"rfmpose": {"stage": "fm"}, "hyper_parameters": {"cfg": OmegaConf.create({"lr": 0.1})},
                "state_dict": {"w": torch.ones(2)}}, old)
    with pytest.raises(UserError):
        read_checkpoint(old)
    with pytest.raises(SystemExit):
        tool.main([str(old), str(new)])  # the confirmation flag is required
    assert tool.main(["--i-trust-this-file", str(old), str(new)]) == 0
    ckpt = read_checkpoint(new)
    assert ckpt["hyper_parameters"] == {"cfg": {"lr": 0.1}} and torch.equal(ckpt["state_dict"]["w"], torch.ones(2))
    # optimiser states keep their integer parameter keys (Adam's moments survive a resume)
    opt = tmp_path / "opt.ckpt"
    torch.save({"rfmpose": {"stage": "fm"}, "hyper_parameters": {"cfg": OmegaConf.create({"a": 1})},
                "optimizer_states": [{"state": {0: {"exp_avg": torch.ones(3)}}, "param_groups": [{"params": [0]}]}]}, opt)
    assert tool.main(["--i-trust-this-file", str(opt), str(new)]) == 0
    assert list(read_checkpoint(new)["optimizer_states"][0]["state"]) == [0]
    # a file that stays non-plain after conversion is refused, and NEW is not written
    still = tmp_path / "still.ckpt"
    torch.save({"rfmpose": {"stage": "fm"}, "loops": {"x": Opaque()}}, still)
    fresh = tmp_path / "fresh.ckpt"
    assert tool.main(["--i-trust-this-file", str(still), str(fresh)]) == 2 and not fresh.exists()


def test_a_plugin_estimator_without_estimate_samples_is_a_one_line_error(monkeypatch):
    from rfmpose import registry

    class OldStyle:
        def estimate(self, batch):
            return {}

    monkeypatch.setattr(registry, "build", lambda kind, spec, **kw: OldStyle())
    with pytest.raises(UserError, match="no estimate_samples.batch. method") as info:
        load_estimator("baseline:old_style")
    assert "\n" not in str(info.value)


def test_real_flow_matching_checkpoint(tmp_path):
    fm = pytest.importorskip("rfmpose.training.fm")

    path = _save(fm.FlowMatchingModule(), tmp_path / "fm.ckpt")
    cfg = {"sampling": {"num_candidates": 3, "steps": 2, "keep_ratio": 0.5},
           "ranker": {"name": "random"}, "aggregator": {"name": "mean"}}
    est = load_estimator(str(path), cfg=cfg)
    from rfmpose.inference.aggregators import MeanAggregator
    from rfmpose.inference.rankers import RandomRanker
    from rfmpose.inference.refinement import Refinement

    assert est.keep_ratio == 0.5
    assert isinstance(est.ranker, RandomRanker)
    assert isinstance(est.settings.aggregator, MeanAggregator)
    out = est.estimate_samples({"points": torch.randn(2, 64, 3)})
    assert out["R"].shape == (2, 3, 3) and out["t"].shape == (2, 3)
    eye = torch.eye(3).expand(2, 3, 3)
    assert torch.allclose(out["R"] @ out["R"].transpose(1, 2), eye, atol=1e-4)


class _MustNotRun(PoseModel):
    """A model whose estimates fail the test: settings must be refused before any work."""

    def estimate(self, *args, **kwargs):
        raise AssertionError("must not run")

    sample = estimate


@pytest.mark.parametrize("kwargs, message", [
    ({"keep_ratio": 0.0}, r"keep_ratio=0\.0; expected a fraction in \(0, 1\]"),
    ({"num_candidates": 0}, r"num_candidates=0; expected an integer >= 1"),
    ({"aggregator": {"name": "mean", "foo": 1}}, r"aggregator.*unknown option"),
    ({"aggregator": "nope"}, r"aggregator.*nope"),
    ({"ranker": {"name": "nope"}}, r"ranker.*nope"),
    ({"ranker": "oracle"}, r"reads ground truth.*rfmpose eval"),
])
def test_bad_inference_settings_are_one_line_errors_before_any_work(kwargs, message):
    with pytest.raises(UserError, match=message) as info:
        PoseEstimator(_MustNotRun(), {"num_candidates": 5, "steps": 2, **kwargs})
    assert "\n" not in str(info.value)


def test_the_oracle_ranker_is_for_evaluation_only(tmp_path):
    from rfmpose.inference.rankers import OracleRanker

    assert isinstance(PoseEstimator(_MustNotRun(), {"ranker": "oracle"}, evaluation=True).ranker, OracleRanker)
    path = _tiny_fm_checkpoint(tmp_path / "fm.ckpt")
    with pytest.raises(UserError, match="reads ground truth"):
        PoseEstimator.from_checkpoint(path, {"ranker": "oracle"})
    est = load_estimator(str(path), cfg={"sampling": {"num_candidates": 4, "steps": 2}, "ranker": "oracle"})
    assert isinstance(est.ranker, OracleRanker)  # `rfmpose eval` ablations may rank by ground truth


@pytest.mark.parametrize("cfg, message", [
    ({"aggregator": {"name": "mean", "foo": 1}}, r"aggregator.*unknown option"),
    ({"ranker": {"name": "nope"}}, r"ranker.*nope"),
])
def test_bad_inference_settings_of_the_config_are_one_line_errors(tmp_path, cfg, message):
    path = _tiny_fm_checkpoint(tmp_path / "fm.ckpt")
    with pytest.raises(UserError, match=message) as info:
        load_estimator(str(path), cfg=cfg)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("content, message", [
    (lambda p: torch.save(torch.ones(3), p), "is not an rfmpose checkpoint"),
    (lambda p: torch.save([1, 2, 3], p), "is not an rfmpose checkpoint"),
    (lambda p: torch.save({"rfmpose": "fm"}, p), "is not an rfmpose checkpoint"),
    (lambda p: p.write_bytes(__import__("numpy").random.default_rng(0).bytes(4096)), "cannot be read"),
    (lambda p: p.write_bytes(b""), r"is empty \(0 bytes\)"),
], ids=["tensor", "list", "rfmpose-not-a-dict", "random-bytes", "empty"])
def test_torch_files_that_are_not_checkpoint_dicts(tmp_path, content, message):
    path = tmp_path / "x.ckpt"
    content(path)
    with pytest.raises(UserError, match=f"checkpoint {path} {message}") as info:
        load_estimator(str(path))
    assert "\n" not in str(info.value)


def test_checkpoints_are_read_with_weights_only_and_once(tmp_path, monkeypatch):
    """Every read is weights_only=True, once: a refused or broken file is never read again."""
    from rfmpose.inference import checkpoints

    calls = []
    real_load = torch.load

    def spy(path, *args, **kwargs):
        calls.append(kwargs.get("weights_only"))
        return real_load(path, *args, **kwargs)

    monkeypatch.setattr(checkpoints.torch, "load", spy)
    plain = tmp_path / "plain.ckpt"
    torch.save({"rfmpose": {"stage": "fm"}, "state_dict": {"w": torch.zeros(2)}}, plain)
    checkpoints.read_checkpoint(plain)
    opaque = tmp_path / "opaque.ckpt"
    torch.save({"rfmpose": {"stage": "fm"}, "hyper_parameters": {"cfg": Opaque()}}, opaque)
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(plain.read_bytes()[:300])
    for bad, message in ((opaque, "not plain data"), (truncated, "cannot be read")):
        with pytest.raises(UserError, match=message):
            checkpoints.read_checkpoint(bad)
    assert calls == [True, True, True]


@pytest.mark.parametrize("sampling, message", [
    ({"num_candidates": -3}, r"sampling.num_candidates=-3; expected an integer >= 1"),
    ({"num_candidates": "abc"}, r"sampling.num_candidates='abc'"),
    ({"steps": 0}, r"sampling.steps=0"),
    ({"steps": 2.5}, r"sampling.steps=2.5"),
    ({"keep_ratio": 2}, r"sampling.keep_ratio=2; expected a fraction in \(0, 1\]"),
    ({"keep_ratio": "half"}, r"sampling.keep_ratio='half'"),
])
def test_bad_sampling_settings_are_refused_for_baselines_and_checkpoints(tmp_path, sampling, message):
    with pytest.raises(UserError, match=message):
        load_estimator("baseline:centroid", cfg={"sampling": sampling})
    path = tmp_path / "fm.ckpt"
    torch.save({"rfmpose": {"stage": "fm"}}, path)
    with pytest.raises(UserError, match=message):
        load_estimator(str(path), cfg={"sampling": sampling})


def test_checkpoint_that_does_not_fit_its_stage_module(tmp_path):
    path = tmp_path / "fm.ckpt"
    torch.save({"rfmpose": {"stage": "fm"}, "state_dict": {"net.w": torch.ones(2)}, "hyper_parameters": {}}, path)
    with pytest.raises(UserError, match=f"checkpoint {path}: its weights do not fit its own model") as info:
        load_estimator(str(path))
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("ckpt, expected", [
    ({"rfmpose": {"stage": "fm", "num_points": 256}}, 256),
    ({"rfmpose": {"stage": "fm", "num_points": None}, "hyper_parameters": {"num_points": 128}}, 128),
    ({"rfmpose": {"stage": "fm"}, "hyper_parameters": {"data": {"num_points": 64}}}, 64),
    ({"rfmpose": {"stage": "fm"}, "datamodule_hyper_parameters": {"num_points": 32}}, 32),
    ({"rfmpose": {"stage": "fm", "num_points": "many"}, "hyper_parameters": {"num_points": 0}}, None),
    ({"rfmpose": {"stage": "fm"}}, None),
], ids=["rfmpose", "hparams", "hparams-data", "datamodule", "invalid", "absent"])
def test_checkpoint_num_points(ckpt, expected):
    from rfmpose.inference.checkpoints import checkpoint_num_points

    assert checkpoint_num_points(ckpt) == expected


def test_the_training_point_count_reaches_the_estimator(tmp_path):
    from rfmpose.training.fm import FlowMatchingModule

    path = _save(FlowMatchingModule(TINY, num_points=96), tmp_path / "fm.ckpt")
    assert load_estimator(str(path)).num_points == 96
