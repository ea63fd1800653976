"""load_estimator: baselines, checkpoint dispatch by stage, and every bad file as a UserError."""

import sys
import types

import pytest
import torch

from rfmpose.errors import UserError
from rfmpose.inference.estimators import CentroidEstimator
from rfmpose.inference.loading import ModuleEstimator, load_estimator


def test_centroid_baseline():
    est = load_estimator("baseline:centroid")
    assert isinstance(est, CentroidEstimator) and est.name == "baseline: centroid"
    pts = torch.tensor([[[0.0, 0, 1], [0.2, 0, 1], [0.1, 0.3, 1]]])
    out = est.estimate({"points": pts})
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
    with pytest.raises(UserError, match="unknown stage 'gan'"):
        load_estimator(str(odd))


def test_stage_dispatch_to_the_fm_module(tmp_path, monkeypatch):
    calls = {}

    class FakeFM:
        @classmethod
        def load_from_checkpoint(cls, path, map_location=None, weights_only=None):
            calls["load"] = (path, map_location, weights_only)
            return cls()

        def eval(self):
            calls["eval"] = True
            return self

        def to(self, device):
            return self

        def estimate(self, batch, num_candidates, steps):
            calls["estimate"] = (num_candidates, steps)
            b = batch["points"].shape[0]
            return {"R": torch.eye(3).expand(b, 3, 3), "t": torch.zeros(b, 3)}

    fake = types.ModuleType("rfmpose.training.fm")
    fake.FlowMatchingModule = FakeFM
    monkeypatch.setitem(sys.modules, "rfmpose.training.fm", fake)
    path = tmp_path / "fm.ckpt"
    torch.save({"rfmpose": {"stage": "fm", "version": "0.1.0"}, "state_dict": {}}, path)
    cfg = {"sampling": {"num_candidates": 7, "steps": 3, "keep_ratio": 0.5},
           "ranker": {"name": "random"}, "aggregator": {"name": "mean"}}
    est = load_estimator(str(path), device="cpu", cfg=cfg)
    assert isinstance(est, ModuleEstimator) and est.name == "fm: fm"
    assert calls["load"] == (str(path), "cpu", True) and calls["eval"]
    out = est.estimate({"points": torch.zeros(2, 5, 3), "frame_id": ["a", "b"]})
    assert out["R"].shape == (2, 3, 3) and calls["estimate"] == (7, 3)
    # FakeFM.estimate takes no ranker/aggregator/keep_ratio: none is passed.
    assert est.options == {}


def test_stage_whose_module_is_missing(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "rfmpose.training.ppo", None)  # import → ImportError
    path = tmp_path / "ppo.ckpt"
    torch.save({"rfmpose": {"stage": "ppo"}}, path)
    with pytest.raises(UserError, match="stage-ppo.*PPOModule"):
        load_estimator(str(path))


class Opaque:
    """A picklable object that ``torch.load(weights_only=True)`` refuses."""

    def __init__(self, value=3):
        self.value = value


def test_checkpoint_needing_full_unpickling_falls_back(tmp_path, monkeypatch):
    from rfmpose.inference.loading import read_checkpoint

    path = tmp_path / "hp.ckpt"
    torch.save({"rfmpose": {"stage": "fm"}, "hyper_parameters": {"cfg": Opaque()}}, path)
    with pytest.raises(Exception):
        torch.load(path, weights_only=True)  # the premise
    ckpt, weights_only = read_checkpoint(path)
    assert weights_only is False and ckpt["hyper_parameters"]["cfg"].value == 3
    plain = tmp_path / "plain.ckpt"
    torch.save({"rfmpose": {"stage": "fm"}, "state_dict": {"w": torch.zeros(2)}}, plain)
    assert read_checkpoint(plain)[1] is True


def test_real_flow_matching_checkpoint(tmp_path):
    fm = pytest.importorskip("rfmpose.training.fm")
    import lightning

    module = fm.FlowMatchingModule()
    ckpt = {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
            "pytorch-lightning_version": lightning.__version__}
    module.on_save_checkpoint(ckpt)
    path = tmp_path / "fm.ckpt"
    torch.save(ckpt, path)
    cfg = {"sampling": {"num_candidates": 3, "steps": 2, "keep_ratio": 0.5},
           "ranker": {"name": "random"}, "aggregator": {"name": "mean"}}
    est = load_estimator(str(path), cfg=cfg)
    from rfmpose.inference.aggregators import MeanAggregator
    from rfmpose.inference.rankers import RandomRanker

    assert est.options["keep_ratio"] == 0.5
    assert isinstance(est.options["ranker"], RandomRanker)
    assert isinstance(est.options["aggregator"], MeanAggregator)
    out = est.estimate({"points": torch.randn(2, 64, 3)})
    assert out["R"].shape == (2, 3, 3) and out["t"].shape == (2, 3)
    eye = torch.eye(3).expand(2, 3, 3)
    assert torch.allclose(out["R"] @ out["R"].transpose(1, 2), eye, atol=1e-4)


def test_bad_inference_settings_are_one_line_errors_before_any_work(tmp_path):
    from rfmpose.errors import UserError
    from rfmpose.inference.loading import ModuleEstimator

    class Module:
        def estimate(self, batch, num_candidates, steps, ranker=None, aggregator=None, keep_ratio=None):
            raise AssertionError("must not run")

    with pytest.raises(UserError, match="keep_ratio"):
        ModuleEstimator(Module(), 5, 2, options={"keep_ratio": 0.0})
    with pytest.raises(UserError, match="aggregator.*unknown option"):
        ModuleEstimator(Module(), 5, 2, options={"aggregator": {"name": "mean", "foo": 1}})


@pytest.mark.parametrize("content, message", [
    (lambda p: torch.save(torch.ones(3), p), "is not an rfmpose checkpoint"),
    (lambda p: torch.save([1, 2, 3], p), "is not an rfmpose checkpoint"),
    (lambda p: torch.save({"rfmpose": "fm"}, p), "is not an rfmpose checkpoint"),
    (lambda p: p.write_bytes(__import__("numpy").random.default_rng(0).bytes(4096)), "cannot be read"),
    (lambda p: p.write_bytes(b""), "cannot be read"),
], ids=["tensor", "list", "rfmpose-not-a-dict", "random-bytes", "empty"])
def test_torch_files_that_are_not_checkpoint_dicts(tmp_path, content, message):
    path = tmp_path / "x.ckpt"
    content(path)
    with pytest.raises(UserError, match=f"checkpoint {path} {message}") as info:
        load_estimator(str(path))
    assert "\n" not in str(info.value)


def test_checkpoints_are_read_with_weights_only_first(tmp_path, monkeypatch):
    """weights_only=True is always tried first; the full unpickler only after torch's weights-only
    refusal of the file the user named."""
    from rfmpose.inference import loading

    calls = []
    real_load = torch.load

    def spy(path, *args, **kwargs):
        calls.append(kwargs.get("weights_only"))
        return real_load(path, *args, **kwargs)

    monkeypatch.setattr(loading.torch, "load", spy)
    plain = tmp_path / "plain.ckpt"
    torch.save({"rfmpose": {"stage": "fm"}, "state_dict": {"w": torch.zeros(2)}}, plain)
    assert loading.read_checkpoint(plain)[1] is True and calls == [True]
    calls.clear()
    opaque = tmp_path / "opaque.ckpt"
    torch.save({"rfmpose": {"stage": "fm"}, "hyper_parameters": {"cfg": Opaque()}}, opaque)
    assert loading.read_checkpoint(opaque)[1] is False and calls == [True, False]
    calls.clear()
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(plain.read_bytes()[:300])
    with pytest.raises(UserError, match="cannot be read"):
        loading.read_checkpoint(truncated)
    assert calls == [True]  # a broken zip is refused without a second, full unpickling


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
    with pytest.raises(UserError, match=f"checkpoint {path} does not fit FlowMatchingModule"):
        load_estimator(str(path))
