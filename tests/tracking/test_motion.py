"""The frame-to-frame motion of a cloud (ICP) and tracking's seeds carried by it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rfmpose.geometry.rotations import geodesic_angle
from rfmpose.tracking import TrackSettings, track_sequence
from rfmpose.tracking.motion import register


def _box_surface(rng, n=800, half=(0.06, 0.03, 0.04)):
    """Points on three faces of a box (a partial view): enough structure to pin a rotation."""
    half = np.asarray(half)
    pts = rng.uniform(-1, 1, (n, 3)) * half
    face = rng.integers(0, 3, n)
    pts[np.arange(n), face] = half[face]
    return pts


def _rotation(rng, deg):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(deg) * axis).as_matrix()


@pytest.mark.parametrize("seed", range(4))
def test_register_recovers_a_small_rigid_motion(seed):
    rng = np.random.default_rng(seed)
    previous = _box_surface(rng) + np.array([0.1, -0.05, 0.7])
    R, t = _rotation(rng, 6.0), rng.normal(size=3) * 0.01
    current = previous @ R.T + t + rng.normal(size=previous.shape) * 0.0005
    current = current[rng.permutation(len(current))[:600]]  # another sample of the same surface
    R_est, t_est = register(previous, current)
    angle = float(geodesic_angle(torch.tensor(R_est)[None], torch.tensor(R)[None]))
    assert np.degrees(angle) < 1.5  # of 6°, from 256 points of each cloud
    centre = previous.mean(0)  # the motion of the cloud's centre, where a translation error shows
    assert np.linalg.norm((R_est @ centre + t_est) - (R @ centre + t)) < 0.002


def test_register_without_overlap_falls_back_to_the_centroid_offset():
    rng = np.random.default_rng(0)
    previous = _box_surface(rng)
    current = rng.uniform(-1, 1, (500, 3))  # noise a metre wide: nothing within the ICP distance
    R, t = register(previous, current)
    assert np.array_equal(R, np.eye(3))
    np.testing.assert_allclose(t, current[:256].mean(0) - previous[:256].mean(0))  # of the points ICP read


def test_motion_icp_carries_the_previous_pose_by_the_clouds_motion(fm, frames, tmp_path, monkeypatch):
    import rfmpose.tracking.motion as motion

    calls = []
    turn = torch.tensor(_rotation(np.random.default_rng(1), 10.0), dtype=torch.float32)

    def fake_register(previous, current):
        calls.append((previous, current))
        return turn.numpy(), np.array([0.01, 0.0, 0.0])

    monkeypatch.setattr(motion, "register", fake_register)
    seeds = []
    original = type(fm).encode_pose

    def spy(self, R, t, points):
        seeds.append((R.clone(), t.clone()))
        return original(self, R, t, points)

    monkeypatch.setattr(type(fm), "encode_pose", spy)
    settings = TrackSettings(start_time=0.7, turns=0, motion="icp", num_candidates=3, steps=2,
                             detect={"num_candidates": 3, "steps": 3, "refine": {"passes": 0}})
    track_sequence(fm, frames[:2], tmp_path, settings)
    keys = list(frames[0].samples)
    assert len(calls) == len(keys)
    for (previous, current), key in zip(calls, keys):
        np.testing.assert_array_equal(previous, frames[0].samples[key]["points"].numpy())
        np.testing.assert_array_equal(current, frames[1].samples[key]["points"].numpy())
    import json

    first = {r["instance"]: r for r in map(json.loads, (tmp_path / "track.jsonl").read_text().splitlines())
             if r["frame"] == 0}
    R_seed, t_seed = seeds[0]
    for i, key in enumerate(keys):
        R0, t0 = torch.tensor(first[key]["R"]), torch.tensor(first[key]["t"])
        torch.testing.assert_close(R_seed[i], turn @ R0, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(t_seed[i], turn @ t0 + torch.tensor([0.01, 0.0, 0.0]), atol=1e-5, rtol=1e-5)


def test_an_unknown_motion_is_refused():
    with pytest.raises(ValueError, match="track.motion must be one of centroid, icp, got 'flow'"):
        TrackSettings(motion="flow")


def _torch_rotation(rng, deg):
    return torch.tensor(_rotation(rng, deg), dtype=torch.float32)


@pytest.mark.parametrize("seed", range(3))
def test_smooth_moves_the_carried_pose_part_of_the_way_to_the_estimate(seed):
    from rfmpose.tracking.motion import smooth

    rng = np.random.default_rng(seed)
    R_c = torch.stack([_torch_rotation(rng, 120.0) for _ in range(4)])
    R_e = R_c @ torch.stack([_torch_rotation(rng, 8.0) for _ in range(4)])
    t_c, t_e = torch.zeros(4, 3), torch.full((4, 3), 0.02)
    none = torch.zeros(4, dtype=torch.bool)
    R, t, far = smooth(R_c, t_c, R_e, t_e, 0.25, none)
    assert not far.any()
    torch.testing.assert_close(geodesic_angle(R_c, R), 0.25 * geodesic_angle(R_c, R_e), atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(geodesic_angle(R, R_e), 0.75 * geodesic_angle(R_c, R_e), atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(t, torch.full((4, 3), 0.005))
    R1, t1, _ = smooth(R_c, t_c, R_e, t_e, 1.0, none)
    torch.testing.assert_close(R1, R_e, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(t1, t_e)


def test_smooth_ignores_a_symmetric_estimates_turn_and_keeps_a_far_estimate():
    from rfmpose.geometry.rotations import rotation_about_y
    from rfmpose.tracking.motion import smooth

    rng = np.random.default_rng(5)
    R_c = _torch_rotation(rng, 90.0)[None].repeat(2, 1, 1)
    R_e = R_c @ _torch_rotation(rng, 6.0)
    turned = R_e @ rotation_about_y(torch.tensor([1.3, -2.0]))
    t = torch.zeros(2, 3)
    symmetric = torch.tensor([True, True])
    R_a, _, far_a = smooth(R_c, t, R_e, t, 0.5, symmetric)
    R_b, _, far_b = smooth(R_c, t, turned, t, 0.5, symmetric)
    assert not far_a.any() and not far_b.any()
    torch.testing.assert_close(R_a, R_b, atol=1e-5, rtol=1e-5)
    assert float(geodesic_angle(R_c, R_a).max()) < np.radians(3.01)
    # without the symmetry the turned estimate is far (> 15°): taken as it is
    R_f, _, far = smooth(R_c, t, turned, t, 0.5, torch.tensor([False, False]))
    torch.testing.assert_close(R_f, turned)
    assert far.all()


def test_a_smoothing_outside_0_1_is_refused():
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match=f"track.smoothing must be in \\(0, 1\\], got {bad}"):
            TrackSettings(smoothing=bad)


def test_smoothing_records_and_carries_the_smoothed_pose(fm, frames, tmp_path, monkeypatch):
    """Each tracked frame records the smoothed pose; an estimate far from the carried pose is
    held off (the carried rotation recorded) unless the previous frame's was far too."""
    import json

    import rfmpose.tracking.motion as motion

    seen = []
    original = motion.smooth

    def spy(R_c, t_c, R_e, t_e, weight, symmetric):
        out = original(R_c, t_c, R_e, t_e, weight, symmetric)
        seen.append((R_c, weight, symmetric, out))
        return out

    monkeypatch.setattr(motion, "smooth", spy)
    settings = TrackSettings(start_time=0.7, turns=0, motion="icp", smoothing=0.5, num_candidates=3, steps=2,
                             detect={"num_candidates": 3, "steps": 3, "refine": {"passes": 0}})
    cb = track_sequence(fm, frames[:4], tmp_path, settings)
    assert len(seen) == 3 and all(w == 0.5 for _, w, _, _ in seen)  # frames 1-3; frame 0 is the seed
    keys = list(frames[0].samples)
    from rfmpose.categories import CATEGORIES, SYMMETRIC_CATEGORIES

    cats = [CATEGORIES[int(frames[1].samples[k]["category"])] for k in keys]
    assert seen[0][2].tolist() == [c in SYMMETRIC_CATEGORIES for c in cats]
    lines = [json.loads(x) for x in (tmp_path / "track.jsonl").read_text().splitlines()]
    for frame in (2, 3):
        R_c, _, _, (R_s, t_s, far) = seen[frame - 1]
        before = seen[frame - 2][3][2]
        for i, key in enumerate(keys):
            (rec,) = [r for r in lines if r["frame"] == frame and r["instance"] == key]
            held = bool(far[i]) and not bool(before[i])
            torch.testing.assert_close(torch.tensor(rec["R"]), R_c[i] if held else R_s[i], atol=1e-6, rtol=1e-6)
            torch.testing.assert_close(torch.tensor(rec["t"]), t_s[i], atol=1e-6, rtol=1e-6)
    for i, key in enumerate(keys):
        assert cb.states[key].far == bool(seen[-1][3][2][i])


class _OneCamera:
    """A TrackState fed frames of one camera instance whose estimate the test chooses."""

    def __init__(self, smoothing):
        from rfmpose.categories import CATEGORIES
        from rfmpose.tracking.state import TrackState

        self.state = TrackState(TrackSettings(smoothing=smoothing))
        self.points = torch.randn(1, 64, 3) * 0.02 + torch.tensor([0.0, 0.0, 0.7])
        self.category = torch.tensor([CATEGORIES.index("camera")])
        self.index = 0

    def frame(self, R_est):
        """Feed one frame; the recorded rotation."""
        batch = {"keys": ["cam"], "points": self.points, "category": self.category, "frame_index": self.index,
                 "frame_id": f"f{self.index}", "R": torch.eye(3)[None], "t": torch.tensor([[0.0, 0.0, 0.7]])}
        self.index += 1
        plan = self.state.plan(batch)
        (line,) = self.state.update(plan, {"R": R_est[None], "t": plan["seed_t"].clone()}, batch, {})
        return torch.tensor(line["R"])


def test_a_far_estimate_is_held_off_one_frame_then_taken():
    cam = _OneCamera(0.5)
    cam.frame(torch.eye(3))  # the perturbed ground truth, as it starts
    start = cam.state.states["cam"].R.clone()
    flipped = start @ torch.tensor(_rotation(np.random.default_rng(0), 40.0), dtype=torch.float32)
    torch.testing.assert_close(cam.frame(flipped), start, atol=1e-6, rtol=1e-6)  # held off: the carried rotation
    assert cam.state.states["cam"].far
    torch.testing.assert_close(cam.frame(flipped), flipped, atol=1e-6, rtol=1e-6)  # far again: taken
    near = flipped @ torch.tensor(_rotation(np.random.default_rng(1), 4.0), dtype=torch.float32)
    third = cam.frame(near)
    assert not cam.state.states["cam"].far
    angle = float(geodesic_angle(flipped[None], third[None]))
    torch.testing.assert_close(angle, 0.5 * float(geodesic_angle(flipped[None], near[None])), atol=1e-5, rtol=1e-4)
