"""An interrupted ``rfmpose data synth`` leaves an existing world as it was and no partial one."""

import os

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


def test_staging_folders_of_killed_generations_are_removed_by_the_next(tmp_path):
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()  # a pid that has exited
    stale = [tmp_path / f".w.partial-{dead}", tmp_path / f".w.old-{dead}"]
    live = tmp_path / f".w.partial-{os.getppid()}"  # a live process's: kept
    for folder in (*stale, live):
        (folder / "train").mkdir(parents=True)
    unrelated = tmp_path / ".w.notes"
    unrelated.mkdir()
    synth.generate_world(tmp_path / "w", seed=0, progress=False, **TINY)
    assert not any(f.exists() for f in stale)
    assert live.exists() and unrelated.exists() and (tmp_path / "w" / "world.json").exists()
