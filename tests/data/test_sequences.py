import numpy as np
import torch

from rfmpose.data.readers import read_label
from rfmpose.data.sequences import FrameSource, list_sequences


def test_synthetic_sequence(tiny_world):
    scenes = list_sequences(tiny_world / "seq")
    assert [p.name for p in scenes] == ["scene_1"]
    src = FrameSource(scenes[0], num_points=32)
    frames = list(src)
    assert len(frames) == len(src) == 6
    assert [f.index for f in frames] == list(range(6))
    assert frames[0].frame_id == "synth/seq/scene_1/0000"
    keys = set(src.instances())
    for f in frames:
        assert set(f.samples) <= keys and f.samples
        lab = read_label(tiny_world / "seq" / "scene_1" / f"{f.frame_id[-4:]}_label.json")
        for key, s in f.samples.items():
            j = lab["model_list"].index(key)
            np.testing.assert_array_equal(s["R"].numpy(), lab["rotations"][j])
            assert s["points"].shape == (32, 3)
    # a static scene seen by a smoothly moving camera: small pose changes between frames
    key = next(k for k in keys if all(k in f.samples for f in frames))
    for a, b in zip(frames[:-1], frames[1:]):
        Ra, Rb = a.samples[key]["R"].double(), b.samples[key]["R"].double()
        ang = torch.rad2deg(torch.arccos(((torch.trace(Ra @ Rb.T) - 1) / 2).clamp(-1, 1)))
        assert ang < 60  # 6 frames over ≥120° of arc
        assert (a.samples[key]["t"] - b.samples[key]["t"]).norm() < 1.0
