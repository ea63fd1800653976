from omegaconf import OmegaConf

from rfmpose.tasks import data as data_task
from rfmpose.testing.fixtures import TINY_WORLD


def test_data_info_counts(tiny_world, capsys):
    cfg = OmegaConf.create({"data_action": "info", "data": {"name": "synth", "root": str(tiny_world)}})
    assert data_task.run(cfg) == 0
    out = capsys.readouterr().out
    lines = {ln.split()[0]: ln.split() for ln in out.splitlines()[3:]}
    assert set(lines) == {"train", "test", "seq"}
    assert lines["train"][1] == str(TINY_WORLD["train_scenes"] * TINY_WORLD["frames_per_scene"])
    assert lines["seq"][1] == str(TINY_WORLD["seq_frames"])


def test_data_synth_writes_world(tmp_path, capsys):
    world = dict(train_scenes=1, test_scenes=1, seq_count=0, frames_per_scene=1,
                 test_frames_per_scene=1, train_shapes=1, test_shapes=1, progress=False)
    cfg = OmegaConf.create({"data_action": "synth",
                            "data": {"name": "synth", "root": str(tmp_path / "w"), "world": world}})
    assert data_task.run(cfg) == 0
    assert (tmp_path / "w" / "world.json").exists()
    assert "MB on disk" in capsys.readouterr().out


def test_data_info_names_a_label_without_class_ids(tmp_path):
    import pickle

    import pytest

    from rfmpose.errors import UserError

    scene = tmp_path / "train" / "scene_1"
    scene.mkdir(parents=True)
    (scene / "0000_label.pkl").write_bytes(pickle.dumps({"instance_ids": [1]}))
    cfg = OmegaConf.create({"data_action": "info", "data": {"name": "synth", "root": str(tmp_path)}})
    with pytest.raises(UserError, match=r"0000_label.pkl: expected a dict whose class_ids is a list of integers"):
        data_task.run(cfg)
