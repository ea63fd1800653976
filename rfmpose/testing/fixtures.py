"""Reusable data fixtures: a tiny synthetic world generated in seconds."""

from __future__ import annotations

from pathlib import Path

#: Generator parameters of the tiny world (configs/data/synth_tiny.yaml mirrors them).
TINY_WORLD = dict(train_scenes=3, test_scenes=2, seq_count=1, seq_frames=6,
                  objects_per_scene=(3, 4), frames_per_scene=2, test_frames_per_scene=2,
                  train_shapes=2, test_shapes=1, distractors=(1, 1), color=False, noise=True)


def make_tiny_world(root: str | Path, seed: int = 0) -> Path:
    """Generate the tiny synthetic world at ``root`` (if it has no world.json yet); returns root.

    Splits: ``train`` (3 scenes × 2 frames), ``test`` (2 × 2), ``seq`` (1 sequence of 6 frames),
    3–4 objects per scene, in the REAL275/SPD layout that ``rfmpose.data.crops`` reads.
    """
    from rfmpose.data.synth import generate_world

    root = Path(root)
    if (root / "world.json").exists():
        return root
    return generate_world(root, seed=seed, progress=False, **TINY_WORLD)
