from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from rfmpose.registry import build

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "data"


def test_synth_datamodule_batches(tiny_world):
    dm = build("datamodule", {"name": "synth", "root": str(tiny_world), "num_points": 64,
                              "batch_size": 4, "augment": {"rot_deg": 10}})
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["points"].shape == (4, 64, 3) and batch["points"].dtype == torch.float32
    assert batch["R"].shape == (4, 3, 3) and batch["t"].shape == (4, 3)
    assert batch["size"].shape == (4, 3) and batch["scale"].shape == (4,)
    assert batch["category"].dtype == torch.int64 and batch["handle_visible"].dtype == torch.bool
    assert batch["instance_id"].dtype == torch.int64 and batch["score"].dtype == torch.float32
    assert isinstance(batch["frame_id"], list) and batch["frame_id"][0].startswith("synth/train/")
    # validation: no augmentation, the same batch twice
    v1 = next(iter(dm.val_dataloader()))
    v2 = next(iter(dm.val_dataloader()))
    assert torch.equal(v1["points"], v2["points"])
    assert v1["frame_id"][0].startswith("synth/test/")
    test = next(iter(dm.test_dataloader()))
    p_obj = torch.einsum("bij,bni->bnj", test["R"], test["points"] - test["t"][:, None])
    inside = (p_obj.abs() <= test["size"][:, None] / 2 + 0.01).float().mean()
    assert inside > 0.97  # unaugmented clouds sit in their labelled boxes
    assert (tiny_world / "cache").is_dir()


def test_prepare_data_generates_a_missing_world_only_when_asked(tmp_path, capsys):
    from rfmpose.errors import UserError

    world = dict(train_scenes=1, test_scenes=1, seq_count=0, frames_per_scene=1,
                 test_frames_per_scene=1, train_shapes=1, test_shapes=1, progress=False)
    spec = {"name": "synth", "root": str(tmp_path / "w"), "world": world}
    reader = build("datamodule", spec)
    for step in (reader.prepare_data, reader.setup):
        with pytest.raises(UserError, match=f"no synthetic world at {tmp_path / 'w'} .*"
                                            f"`rfmpose data synth data.root={tmp_path / 'w'}`"):
            step()
    assert not (tmp_path / "w").exists() and not list(tmp_path.iterdir())
    dm = build("datamodule", spec, generate=True)
    dm.prepare_data()
    assert (tmp_path / "w" / "world.json").exists()
    said = [ln for ln in capsys.readouterr().err.splitlines() if "generating" in ln]
    assert said == [f"[rfmpose.data] no synthetic world at {tmp_path / 'w'}: generating it there "
                    "(first use; `rfmpose data synth` builds one explicitly)"]
    dm.setup()
    assert len(dm.train_set) > 0 and len(dm.test_set) > 0
    reader.setup("test")  # a world that exists is read without the flag
    assert len(reader.test_set) == len(dm.test_set)


@pytest.mark.parametrize("data, generate", [("synth_tiny", True), ("nocs", None)])
def test_fit_builds_a_generating_synth_datamodule(data, generate, tmp_path):
    from rfmpose.cli import compose_config
    from rfmpose.tasks.fit import _build

    cfg = compose_config("fit", ["stage=fm", f"data={data}", f"data.root={tmp_path / 'w'}"])
    dm, _ = _build(cfg, "fm")
    assert getattr(dm, "generate", None) is generate
    assert not (tmp_path / "w").exists()  # building generates nothing; prepare_data does


@pytest.mark.parametrize("name", ["synth", "synth_tiny", "nocs", "omni6dpose"])
def test_config_keys_are_constructor_kwargs(name, tmp_path, monkeypatch):
    monkeypatch.setenv("RFMPOSE_DATA", str(tmp_path))
    cfg = OmegaConf.load(CONFIGS / f"{name}.yaml")
    dm = build("datamodule", cfg)
    assert dm.num_points == cfg.num_points
    if name.startswith("synth"):
        assert str(dm.root).startswith(str(tmp_path))


def test_nocs_missing_root_is_a_user_error(tmp_path):
    from rfmpose.errors import UserError

    dm = build("datamodule", {"name": "nocs", "root": str(tmp_path)})
    with pytest.raises(UserError, match="CAMERA/train"):
        dm.setup("fit")


def test_synth_config_world_matches_generator_defaults():
    import inspect

    from rfmpose.data.synth import generate_world

    world = OmegaConf.to_container(OmegaConf.load(CONFIGS / "synth.yaml").world)
    sig = inspect.signature(generate_world).parameters
    for key, value in world.items():
        default = sig[key].default
        assert (list(default) if isinstance(default, tuple) else default) == value, key
