"""The detector and sensor models: each effect does what it says on a tiny rendered window, and
noisy datasets are seeded and reproducible."""

from __future__ import annotations

import numpy as np
import pytest

from rfmpose.data.noise import DetectorNoise, LowResMaskNoise, build_mask_noise, signed_distance
from rfmpose.data.windows import OTHER, build_windowset, window_bounds
from rfmpose.testing.contracts import tiny_window

# Every effect off: a model that one test switches on one effect at a time.
OFF = dict(dilation=0.0, dilation_std=0.0, shift=0.0, jag=0.0, closing=0.0, fragment_prob=0.0, cut_prob=0.0,
           flying=0.0, holes=0.0, disparity_step=0.0)


def corrupt(seed: int = 0, **effects):
    window = tiny_window()
    depth, mask = DetectorNoise(**{**OFF, **effects}).corrupt(window, np.random.default_rng(seed))
    return window, depth, mask


def test_strength_zero_and_none_are_the_exact_mask_and_depth():
    window = tiny_window()
    for model in (DetectorNoise(strength=0.0), build_mask_noise("none"), LowResMaskNoise(strength=0.0)):
        depth, mask = model.corrupt(window, np.random.default_rng(0))
        assert np.array_equal(mask, window.mask) and np.array_equal(depth, window.depth)


def test_prob_is_the_share_of_objects_corrupted():
    window = tiny_window()
    exact = [np.array_equal(DetectorNoise(prob=p).corrupt(window, np.random.default_rng(s))[1], window.mask)
             for p in (0.0, 0.5) for s in range(40)]
    assert all(exact[:40]) and 8 < sum(exact[40:]) < 32
    with pytest.raises(ValueError, match="prob"):
        DetectorNoise(prob=1.5)


def test_every_effect_off_is_the_exact_mask():
    window, depth, mask = corrupt()
    assert np.array_equal(mask, window.mask) and np.array_equal(depth, window.depth)


def test_dilation_adds_only_pixels_outside_the_exact_mask_and_bleeds_onto_the_neighbours():
    window, depth, mask = corrupt(dilation=0.2)
    assert (mask & window.mask).sum() == window.mask.sum()  # keeps every exact pixel
    added = mask & ~window.mask
    assert added.sum() > 0.3 * window.mask.sum()
    # the added pixels form a band around the object, at most 0.2 L (+1 px) outside it
    assert signed_distance(window.mask)[added].max() <= 0.2 * np.sqrt(window.mask.sum()) + 1
    table = window.points(depth, added)
    assert (table[:, 2] > 0.55).all()  # what the bleed adds is the table behind, not the object


def test_erosion_removes_only_exact_pixels():
    window, _, mask = corrupt(dilation=-0.15)
    assert not (mask & ~window.mask).any()
    assert 0 < mask.sum() < 0.8 * window.mask.sum()


def test_shift_moves_the_mask_without_changing_its_area_much():
    window, _, mask = corrupt(seed=3, shift=0.3)
    v0, u0 = np.argwhere(window.mask).mean(0)
    v1, u1 = np.argwhere(mask).mean(0)
    assert np.hypot(v1 - v0, u1 - u0) > 1.0
    assert abs(int(mask.sum()) - int(window.mask.sum())) < 0.25 * window.mask.sum()


def test_closing_fills_a_hole_and_adds_nothing_else():
    window = tiny_window()
    window.labels[30:34, 26:30] = 0  # a 4 x 4 px hole (a mug's handle gap)
    depth, mask = DetectorNoise(**{**OFF, "closing": 0.25}).corrupt(window, np.random.default_rng(0))
    assert mask[30:34, 26:30].all()
    assert not (mask & ~window.mask)[signed_distance(window.mask) > 3].any()


def test_fragments_add_blobs_beside_the_object_cuts_remove_a_part():
    window, _, mask = corrupt(seed=1, fragment_prob=1.0)
    added = mask & ~window.mask
    assert added.sum() > 10 and (mask & window.mask).sum() == window.mask.sum()
    window, _, mask = corrupt(seed=1, cut_prob=1.0, cut_max=0.5)
    assert not (mask & ~window.mask).any() and mask.sum() < window.mask.sum()


def test_flying_pixels_lie_between_the_two_sides_of_a_depth_edge():
    window, depth, _ = corrupt(flying=1.0)
    changed = depth != window.depth
    assert changed.any()
    v, u = np.nonzero(changed)
    assert ((depth[changed] >= 500) & (depth[changed] <= 2500)).all()
    # only at discontinuities: every changed pixel has a neighbour more than 3 cm away in depth
    padded = np.pad(window.depth.astype(int), 1, mode="edge")
    jumps = [np.abs(padded[v + 1 + dv, u + 1 + du] - window.depth[v, u].astype(int))
             for dv in (-1, 0, 1) for du in (-1, 0, 1)]
    assert (np.max(jumps, axis=0) > 30).all()


def test_holes_drop_about_the_given_fraction_of_pixels():
    window, depth, _ = corrupt(holes=0.1)
    lost = (depth == 0) & (window.depth > 0)
    assert 0.07 < lost.mean() < 0.13


def test_quantisation_rounds_depth_to_disparity_steps_that_grow_with_depth():
    window, depth, _ = corrupt(disparity_step=1.0)
    far = depth[window.depth == 2500]
    near = depth[window.depth == 500]
    assert np.ptp(near) == 0 and np.ptp(far) == 0
    assert abs(int(far[0]) - 2500) > abs(int(near[0]) - 500)  # 2.5 m: steps of ~14 cm
    assert abs(int(far[0]) - 2500) < 1000 * 2.5 ** 2 / 43.5


def test_default_detector_bleeds_masks_and_lowres_pastes_a_coarse_one():
    window = tiny_window()
    ious = []
    for seed in range(20):
        _, mask = DetectorNoise().corrupt(window, np.random.default_rng(seed))
        ious.append((mask & window.mask).sum() / (mask | window.mask).sum())
    assert 0.6 < np.mean(ious) < 0.95
    _, mask = LowResMaskNoise(box_jitter=0.0).corrupt(window, np.random.default_rng(0))
    assert (mask & window.mask).sum() / (mask | window.mask).sum() > 0.9


def test_bad_strength_and_unknown_option_are_refused():
    with pytest.raises(ValueError, match="strength"):
        DetectorNoise(strength=-1)
    from rfmpose import registry

    with pytest.raises(Exception, match="dilaton"):
        registry.build("mask_noise", {"name": "detector", "dilaton": 0.1})


def test_windows_hold_the_instance_and_its_neighbours_and_back_project_like_crops(tiny_world, tmp_path):
    from rfmpose.data.crops import build_cropset

    ws = build_windowset(tiny_world / "test", "synth", cache_dir=tmp_path, progress=False)
    cs = build_cropset(tiny_world / "test", "synth", cache_points=10**6, cache_dir=None, progress=False,
                       verbose=False)
    assert len(ws) == len(cs) > 0
    assert list(ws.fields["instance_id"]) == list(cs.fields["instance_id"])
    for key in ("bbox", "gt_bbox"):  # the 2D boxes of the instance masks, as the crops have them
        assert np.array_equal(ws.fields[key], cs.fields[key]), key
    for i in range(len(ws)):
        w = ws.window(i)
        if w.stride == 1:  # the exact window cloud is the crop cloud
            assert np.allclose(np.sort(w.points(w.depth, w.mask), 0), np.sort(cs.cloud(i), 0), atol=1e-6)
        else:  # a subset of its rows, at every stride-th pixel
            assert len(w.points(w.depth, w.mask)) < len(cs.cloud(i))
        assert w.mask.any() and (w.labels <= OTHER).all()
    again = build_windowset(tiny_world / "test", "synth", cache_dir=tmp_path, progress=False)
    assert np.array_equal(again.depth, ws.depth) and len(list(tmp_path.glob("windows_*.npz"))) == 1


def test_window_bounds_grow_the_box_and_clip_to_the_image():
    mask = np.zeros((40, 50), bool)
    mask[2:12, 30:48] = True
    v0, v1, u0, u1 = window_bounds(mask, 0.5)
    assert (v0, u0) == (0, 21) and (v1, u1) == (21, 50)


def test_noisy_evaluation_data_is_seeded_and_reproducible(tiny_world):
    from rfmpose.data.datamodules import SynthDataModule

    def points(seed):
        dm = SynthDataModule(root=str(tiny_world), num_points=64, seed=seed,
                             mask_noise={"name": "detector", "strength": 1.0})
        dm.setup("test")
        return next(iter(dm.test_dataloader()))["points"]

    clean = SynthDataModule(root=str(tiny_world), num_points=64)
    clean.setup("test")
    assert np.array_equal(points(0).numpy(), points(0).numpy())
    assert not np.array_equal(points(0).numpy(), points(1).numpy())
    assert not np.array_equal(points(0).numpy(), next(iter(clean.test_dataloader()))["points"].numpy())


@pytest.mark.parametrize("spec, message", [
    ({"name": "detector", "strength": -1}, "strength"),
    ({"strength": 1.0}, "name"),
    ({"name": "no_such_noise"}, "no_such_noise"),
])
def test_bad_noise_settings_are_one_line_errors(tiny_world, spec, message):
    from rfmpose.data.datamodules import SynthDataModule

    with pytest.raises(Exception, match=message):
        SynthDataModule(root=str(tiny_world), mask_noise=spec)


def test_eval_under_noise_is_reproducible_and_worse_for_the_centroid_baseline(tiny_world, tmp_path):
    import json

    from rfmpose.cli import main

    def run(name, *overrides):
        out = tmp_path / name
        assert main(["eval", "ckpt=baseline:centroid", "data=synth_tiny", f"data.root={tiny_world}",
                     "eval.map=false", f"run_dir={out}", *overrides]) == 0
        return json.loads((out / "metrics.json").read_text())["median"]

    clean = run("clean")
    noisy = run("noisy", "data.mask_noise.strength=1.5")
    assert run("noisy_again", "data.mask_noise.strength=1.5") == noisy
    assert noisy["trans_err"] > clean["trans_err"] + 0.5  # the bleed drags the centroid (cm)


def test_a_bad_noise_option_value_is_a_user_error(tiny_world):
    from rfmpose.data.datamodules import SynthDataModule
    from rfmpose.errors import UserError

    with pytest.raises(UserError, match="prob"):
        SynthDataModule(root=str(tiny_world), train_mask_noise={"name": "detector", "prob": 1.5})
