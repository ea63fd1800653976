"""Distributed reduction, simulated: a metric whose all-gather returns its own state and a
second rank's must compute what one process seeing all the data computes."""

import numpy as np
import torch
from torchmetrics.utilities import dim_zero_cat

from rfmpose.metrics.nocs_map import NocsMAP
from rfmpose.metrics.pose_accuracy import PoseAccuracy

D = torch.float64


def fake_world(cls, **kw):
    """Rank 0 (returned) whose gather pairs each state with that of rank 1 (also returned)."""
    other = cls(**kw)
    pending = []

    def gather(tensor, group=None):
        if not pending:
            for attr in other._reductions:
                v = getattr(other, attr)
                pending.append(dim_zero_cat(v) if isinstance(v, list) else v)
        return [tensor, pending.pop(0)]

    rank0 = cls(dist_sync_fn=gather, distributed_available_fn=lambda: True, **kw)
    return rank0, other


def scene(seed, frames):
    rng = np.random.default_rng(seed)
    g, p = [], []
    for f in frames:
        for c in range(6):
            t = rng.normal(size=3) * 0.2
            g.append((f, c, t, bool(rng.random() > 0.5)))
            for _ in range(rng.integers(1, 3)):
                p.append((f, c, float(rng.random()), t + rng.normal(size=3) * 0.02))
    preds = {"frame_id": [x[0] for x in p], "category": torch.tensor([x[1] for x in p]),
             "score": torch.tensor([x[2] for x in p], dtype=D),
             "R": torch.eye(3, dtype=D).expand(len(p), 3, 3),
             "t": torch.tensor(np.stack([x[3] for x in p]), dtype=D),
             "size": torch.full((len(p), 3), 0.1, dtype=D)}
    target = {"frame_id": [x[0] for x in g], "category": torch.tensor([x[1] for x in g]),
              "R": torch.eye(3, dtype=D).expand(len(g), 3, 3),
              "t": torch.tensor(np.stack([x[2] for x in g]), dtype=D),
              "handle_visible": torch.tensor([x[3] for x in g]),
              "size": torch.full((len(g), 3), 0.1, dtype=D)}
    return preds, target


def test_nocs_map_cat_states_gather_like_one_process():
    a_p, a_g = scene(0, ["f0", "f1", "f2"])
    b_p, b_g = scene(1, ["f3", "f4"])
    rank0, rank1 = fake_world(NocsMAP)
    rank0.update(a_p, a_g)
    rank1.update(b_p, b_g)
    synced = rank0.compute()
    ref = NocsMAP()
    ref.update(a_p, a_g)
    ref.update(b_p, b_g)
    expected = ref.compute()
    for key in ("pose_ap", "mean_pose_ap", "iou_ap", "num_gt"):
        np.testing.assert_allclose(synced[key].numpy(), expected[key].numpy(), atol=1e-9)
    assert 0.0 < float(expected["mean_pose_ap"][10, 10]) < 1.0


def test_pose_accuracy_sum_states_reduce_like_one_process():
    rng = np.random.default_rng(2)
    errs = [{"rot_err": torch.tensor(rng.uniform(0, 15, 50)),
             "trans_err": torch.tensor(rng.uniform(0, 7, 50))} for _ in range(2)]
    cats = [{"category": torch.tensor(rng.integers(0, 6, 50))} for _ in range(2)]
    rank0, rank1 = fake_world(PoseAccuracy)
    rank0.update(errs[0], cats[0])
    rank1.update(errs[1], cats[1])
    synced = rank0.compute()
    ref = PoseAccuracy()
    ref.update(errs[0], cats[0])
    ref.update(errs[1], cats[1])
    expected = ref.compute()
    for key in expected:
        np.testing.assert_allclose(synced[key].numpy(), expected[key].numpy(), atol=1e-9)
    assert int(synced["count"].sum()) == 100
