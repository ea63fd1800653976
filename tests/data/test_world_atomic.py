"""An interrupted ``rfmpose data synth`` leaves an existing world as it was and no partial one."""

import pytest

from rfmpose.data import synth

TINY = dict(train_scenes=1, test_scenes=1, seq_count=0, frames_per_scene=1, test_frames_per_scene=1,
            train_shapes=1, test_shapes=1, objects_per_scene=[2, 2], distractors=[0, 0])


def test_an_interrupted_generation_keeps_the_previous_world(tmp_path, monkeypatch):
    root = tmp_path / "world"
    synth.generate_world(root, seed=0, progress=False, **TINY)
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    info = (root / "world.json").read_text()

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(synth, "write_frame", killed)
    with pytest.raises(KeyboardInterrupt):
        synth.generate_world(root, seed=1, progress=False, overwrite=True, **TINY)
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before
    assert (root / "world.json").read_text() == info
    assert [p.name for p in tmp_path.iterdir()] == ["world"]  # no .world.partial-* left
