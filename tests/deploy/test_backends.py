"""Inference backends: every runner gives the torch backend's poses on the same inputs and prior
draws, through PoseModel, PoseEstimator and tracking; bad settings are one-line errors."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from deploy_helpers import clouds

from rfmpose import PoseEstimator, registry
from rfmpose.errors import UserError
from rfmpose.inference.backends import make_networks
from rfmpose.models.networks import FusedNetworks, TorchNetworks, single_time

#: Largest deviation from the torch backend: the fused float32 rearrangement, onnxruntime.
TOLERANCE = {"fused": 1e-5, "onnx": 1e-4}


def _estimate(model, networks, **kw):
    kw.setdefault("return_candidates", True)
    # 6 objects: more than the backends encode at a time (ENCODER_CHUNK)
    return model.estimate({"points": clouds(6)}, {"num_candidates": 12, "steps": 5}, generator=torch.Generator().manual_seed(3), networks=networks, **kw)


def _assert_close(got, ref, atol):
    assert set(got) == set(ref)
    for key, value in ref.items():
        assert torch.allclose(got[key].float(), value.float(), atol=atol, rtol=0), (key, (got[key] - value).abs().max())


@pytest.mark.parametrize("stage", ["fm", "ppo", "scorer"])
@pytest.mark.parametrize("backend", ["fused", "onnx"])
def test_backend_gives_the_torch_poses(models, stage, backend):
    model = models[stage]
    ref = _estimate(model, None)
    got = _estimate(model, make_networks(model, backend, "fp32", num_points=128))
    if stage == "ppo":
        assert "candidates_v_rot" in ref  # the critic's values are compared too
    elif stage == "scorer":
        assert "candidates_s_rot" in ref and "candidates_score_rot" in ref  # ranked by the scorer
    else:
        assert "size" in ref
    _assert_close(got, ref, TOLERANCE[backend])


def test_the_torch_backend_is_the_reference_path(models):
    model = models["ppo"]
    _assert_close(_estimate(model, TorchNetworks(model)), _estimate(model, None), 0.0)


def test_warm_started_flow_matches(models):
    model = models["ppo"]
    x_init = torch.randn(6, model.pose.dim, generator=torch.Generator().manual_seed(5))
    kw = dict(x_init=x_init, t0=0.7, return_candidates=False)
    ref = _estimate(model, None, **kw)
    for backend in ("fused", "onnx"):
        _assert_close(_estimate(model, make_networks(model, backend, "fp32", num_points=128), **kw), ref, TOLERANCE[backend])


@pytest.mark.parametrize("integrator", ["midpoint", "heun"])
def test_fused_buffers_are_safe_for_two_evaluation_schemes(models, integrator):
    # Heun keeps v0 while it evaluates v1: reused output buffers would overwrite it.
    model = models["fm"]
    old = model.integrator
    model.integrator = registry.build("integrator", integrator)
    try:
        _assert_close(_estimate(model, FusedNetworks(model)), _estimate(model, None), TOLERANCE["fused"])
    finally:
        model.integrator = old


def test_a_time_per_candidate_takes_the_general_path(models):
    # A plugin integrator may pass any times: every candidate gets its own time embedding.
    model = models["fm"]
    x = torch.randn(3, 12, model.pose.dim)
    t = torch.rand(3, 12)
    cond = model.velocity.condition(model.encoder(clouds()))
    ref = model.velocity.velocity(x, t, cond)
    for nets in (FusedNetworks(model), make_networks(model, "onnx", "fp32", num_points=128)):
        assert torch.allclose(nets.velocity(x, t, cond), ref, atol=1e-5)


def test_single_time():
    one = torch.full((), 0.25).expand(4, 6)
    assert single_time(one).shape == (1, 1) and float(single_time(one)) == 0.25
    assert single_time(torch.tensor(0.5)).shape == (1, 1)
    varied = torch.rand(4, 6)
    assert single_time(varied) is varied
    assert single_time(torch.full((4, 6), 0.3)).shape == (4, 6)  # equal values, not a broadcast: kept


def test_estimator_backend_parity(fm_ckpt, ppo_ckpt):
    rng = np.random.default_rng(0)
    batch = [(rng.normal(size=(300, 3)) * 0.05 + [0.1, 0, 0.9]).astype(np.float32) for _ in range(3)]
    for ckpt in (fm_ckpt, ppo_ckpt):
        ref = PoseEstimator.from_checkpoint(ckpt, {"num_candidates": 10, "steps": 4}).estimate_batch(batch, "mug")
        for backend in ("fused", "onnx"):
            est = PoseEstimator.from_checkpoint(ckpt, {"num_candidates": 10, "steps": 4, "backend": backend})
            assert est.settings.backend == backend and f"backend={backend!r}" in repr(est)
            for a, b in zip(est.estimate_batch(batch, "mug"), ref):
                assert np.allclose(a["R"], b["R"], atol=1e-4) and np.allclose(a["t"], b["t"], atol=1e-4)


def test_tracking_with_a_backend(models, tiny_world, tmp_path):
    from rfmpose.data.sequences import FrameSource
    from rfmpose.tracking import TrackSettings, track_sequence

    model = models["ppo"]
    frames = list(FrameSource(tiny_world / "seq" / "scene_1", num_points=64))
    settings = TrackSettings(num_candidates=4, steps=3)
    runs = {name: track_sequence(model, frames, tmp_path / name, settings, networks=nets)
            for name, nets in (("torch", None), ("onnx", make_networks(model, "onnx", "fp32", num_points=64)))}
    ref, got = runs["torch"].records, runs["onnx"].records
    assert len(ref) == len(got) > 0
    for a, b in zip(ref, got):
        assert np.allclose(a["R"], b["R"], atol=1e-4) and np.allclose(a["t"], b["t"], atol=1e-4)


@pytest.mark.parametrize("backend, precision, message", [
    ("tensorrt", "fp32", "backend='tensorrt'; expected one of torch, fused, compiled, onnx"),
    ("fused", "fp64", "precision='fp64'; expected one of fp32, bf16, fp16"),
    ("onnx", "bf16", "backend=onnx runs float32 graphs"),
])
def test_bad_settings_are_one_line_errors(fm_ckpt, backend, precision, message):
    with pytest.raises(UserError, match=message.replace("(", r"\(")):
        PoseEstimator.from_checkpoint(fm_ckpt, {"backend": backend, "precision": precision})


def test_missing_onnxruntime_names_the_extra(models, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime fails
    with pytest.raises(UserError, match=r"pip install 'rfmpose\[onnx\]'"):
        make_networks(models["fm"], "onnx", "fp32", 128)


def test_import_rfmpose_does_not_import_onnxruntime(fm_ckpt):
    code = ("import sys, rfmpose; from rfmpose import PoseEstimator; import rfmpose.inference.backends; "
            f"PoseEstimator.from_checkpoint({str(fm_ckpt)!r}, {{'backend': 'fused'}}); "
            "assert 'onnxruntime' not in sys.modules and 'onnx' not in sys.modules, 'imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_half_precision_keeps_the_state_float32(models):
    # bf16 networks on the CPU (autocast): poses stay rotations and near the float32 ones.
    model = models["fm"]
    ref = _estimate(model, None, return_candidates=False)
    got = _estimate(model, FusedNetworks(model, precision="bf16"), return_candidates=False)
    assert got["R"].dtype == torch.float32
    assert torch.allclose(got["R"] @ got["R"].transpose(-1, -2), torch.eye(3).expand(6, 3, 3), atol=1e-4)
    assert (got["R"] - ref["R"]).abs().max() < 0.1


@pytest.mark.slow
def test_compiled_backend_gives_the_torch_poses(models):
    # torch.compile takes tens of seconds on a CPU: in the slow tier (pytest -m slow).
    model = models["ppo"]
    _assert_close(_estimate(model, make_networks(model, "compiled", "fp32", 128)), _estimate(model, None), TOLERANCE["fused"])


def test_the_default_backend_is_fused_everywhere():
    from rfmpose.cli import compose_config
    from rfmpose.inference.settings import InferenceSettings, from_config

    assert InferenceSettings().backend == "fused"
    assert from_config(compose_config("eval")).backend == "fused"
