"""A tiny fake data module for training tests: a few rigid objects in random poses.

Each object is a box with a smaller box stuck to one corner side (so no rotation maps it onto
itself and the pose is unique, which makes mean aggregation meaningful). A sample is the
object's surface points in a random rotation and a random translation near (0, 0, 0.6) m,
with the keys of the object-sample contract (docs/developer/contracts.md). Items are
deterministic per split and index.

It also writes checkpoints in the layout of the code before the model/recipe split (flat
hyper-parameters; stage-2 weights under ``net.*``, ``critic.*``, ``reference.*`` and optionally
``policy_ema.*``), with random weights, for the tests that such checkpoints still load.
"""

from __future__ import annotations

import lightning as L
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from rfmpose.categories import CATEGORIES
from rfmpose.geometry.rotations import random_rotation

#: Non-symmetric categories, so the geodesic rotation error applies.
FAKE_CATEGORIES = (CATEGORIES.index("camera"), CATEGORIES.index("laptop"))


def _box_surface(n: int, size: torch.Tensor, centre: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """``n`` points uniform on the faces of an axis-aligned box (area-weighted faces)."""
    sx, sy, sz = size.tolist()
    areas = torch.tensor([sy * sz, sy * sz, sx * sz, sx * sz, sx * sy, sx * sy])
    face = torch.multinomial(areas, n, replacement=True, generator=g)
    p = (torch.rand(n, 3, generator=g) - 0.5) * size
    axis = face // 2
    sign = (face % 2).float() * 2 - 1
    p[torch.arange(n), axis] = sign * size[axis] / 2
    return p + centre


def make_objects(num_objects: int, num_points: int, seed: int) -> list[dict[str, torch.Tensor]]:
    """Canonical point sets and sizes of ``num_objects`` asymmetric two-box objects."""
    g = torch.Generator().manual_seed(10_000 + seed)
    objects = []
    for i in range(num_objects):
        size = 0.08 + 0.12 * torch.rand(3, generator=g)
        nub = size * 0.35
        nub_centre = torch.tensor([0.5, 0.25, 0.0]) * size + torch.tensor([nub[0] / 2, 0.0, 0.0])
        n_nub = num_points // 4
        pts = torch.cat([_box_surface(num_points - n_nub, size, torch.zeros(3), g),
                         _box_surface(n_nub, nub, nub_centre, g)])
        lo, hi = pts.min(0).values, pts.max(0).values
        pts = pts - (lo + hi) / 2  # origin at the bounding-box centre, as in NOCS
        objects.append({"points": pts, "size": hi - lo, "category": FAKE_CATEGORIES[i % 2]})
    return objects


_SPLIT_SALT = {"train": 0, "val": 1, "test": 2}


class FakePoseDataset(Dataset):
    """Random poses of a few fixed objects."""

    def __init__(self, objects: list[dict[str, torch.Tensor]], length: int, seed: int, split: str,
                 num_points: int) -> None:
        self.objects, self.length, self.seed, self.split = objects, length, seed, split
        self.num_points = num_points

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, idx: int) -> dict:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + idx * 7 + _SPLIT_SALT[self.split])
        obj = self.objects[idx % len(self.objects)]
        rot = random_rotation(generator=g)
        trans = torch.tensor([0.0, 0.0, 0.6]) + 0.05 * torch.randn(3, generator=g)
        pts = obj["points"]
        pick = torch.randperm(pts.shape[0], generator=g)[: self.num_points]
        cam = pts[pick] @ rot.T + trans + 0.001 * torch.randn(self.num_points, 3, generator=g)
        return {
            "points": cam.float(),
            "R": rot.float(),
            "t": trans.float(),
            "size": obj["size"].float(),
            "scale": torch.tensor(float(obj["size"].norm())),
            "category": torch.tensor(obj["category"], dtype=torch.int64),
            "handle_visible": torch.tensor(True),
            "frame_id": f"fake/{self.split}/{idx:05d}",
            "instance_id": torch.tensor(idx % len(self.objects) + 1, dtype=torch.int64),
            "score": torch.tensor(1.0),
        }


class FakeDataModule(L.LightningDataModule):
    """Train/val/test loaders over :class:`FakePoseDataset` (the same objects in every split).

    Args:
        num_points: Points per sample.
        batch_size: Batch size of every loader.
        train_size: Training samples per epoch.
        val_size: Validation (and test) samples.
        num_objects: Distinct objects.
        seed: Seed of the objects and the poses.
    """

    def __init__(self, num_points: int = 128, batch_size: int = 8, train_size: int = 64,
                 val_size: int = 16, num_objects: int = 3, seed: int = 0) -> None:
        super().__init__()
        self.num_points, self.batch_size = num_points, batch_size
        self.objects = make_objects(num_objects, max(num_points, 256), seed)
        self.train = FakePoseDataset(self.objects, train_size, seed, "train", num_points)
        self.val = FakePoseDataset(self.objects, val_size, seed + 1, "val", num_points)

    def train_dataloader(self) -> DataLoader:
        return DataLoader(self.train, batch_size=self.batch_size, shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return DataLoader(self.val, batch_size=self.batch_size)

    def test_dataloader(self) -> DataLoader:
        return DataLoader(self.val, batch_size=self.batch_size)


# -- checkpoints in the layout before the model/recipe split -------------------------------------

#: The flat hyper-parameters the old ``FlowMatchingModule.save_hyperparameters`` wrote (its defaults).
OLD_FM_HPARAMS = dict(
    encoder="pointnet", pose="rot6d", velocity=None, integrator="euler", aggregator="markley", ranker="none",
    val_aggregator="mean", repeats=20, time_sampling="uniform", logit_normal_mean=0.0, logit_normal_std=1.0,
    optimizer="adam", lr=1e-3, weight_decay=0.0, betas=[0.9, 0.999], warmup_steps=100, schedule="exponential",
    decay_rate=0.5, decay_steps=10000, min_lr_ratio=0.0, total_steps=None, clip_grad_norm=1.0, ema_decay=0.999,
    ema_warmup=True, val_num_candidates=50, val_steps=20, keep_ratio=0.6, num_points=None, size_head=None,
    size_weight=1.0,
)

#: The flat stage-2 settings the old ``PPOModule.save_hyperparameters`` wrote next to the stage-1 ones.
OLD_PPO_HPARAMS = dict(
    sigma=0.2, rollout_steps=20, rollouts_per_object=8, ppo_epochs=1, minibatch_size=0, clip_range=0.1,
    gae_lambda=0.95, target_kl=0.02, actor_lr=0.07, critic_lr=1e-3, critic_warmup_updates=10, anchor_coef=0.0,
    value_target="return", value_coef=1.0, tau_rot_deg=5.0, tau_trans_cm=2.0, reward_bonus=1.0,
    train_encoder=False, actor_clip_grad_norm=0.35, critic_clip_grad_norm=1.0, critic_hidden_dim=256,
    critic_points=64, critic_states="auto", critic_epochs=8, critic_minibatch_size=1024, max_ratio=100.0,
    advantage="joint", reward_steps="every", exploration="one_step", groups_per_object=4, fm_coef=0.0,
    policy_ema_decay=0.0, actor_optimizer="sgd", actor_return="sample",
)

#: Settings that checkpoints from before the point-reading critic do not have.
POINT_CRITIC_KEYS = ("critic_points", "critic_states", "critic_epochs", "critic_minibatch_size")


@torch.no_grad()
def _randomise(module: nn.Module, g: torch.Generator) -> nn.Module:
    """Random parameters (buffers such as batch-norm statistics keep their values)."""
    for p in module.parameters():
        p.copy_(0.2 * torch.randn(p.shape, generator=g))
    return module.eval()


def old_fm_networks(hp: dict, g: torch.Generator) -> nn.ModuleDict:
    """The old stage-1 ``nn.ModuleDict`` (``encoder``, ``velocity``, [``size``]) of flat
    hyper-parameters ``hp``, with random weights."""
    from rfmpose.models.velocity import VelocityNet
    from rfmpose.registry import build

    pose = build("pose", hp["pose"])
    encoder = build("encoder", hp["encoder"])
    nets = {"encoder": encoder, "velocity": VelocityNet(feature_dim=encoder.feature_dim, pose_dim=pose.dim,
                                                        rot_dim=pose.rot_dim, **(hp["velocity"] or {}))}
    if hp.get("size_head") is not None:
        nets["size"] = build("size_head", hp["size_head"], feature_dim=encoder.feature_dim)
    return _randomise(nn.ModuleDict(nets), g)


def _prefixed(prefix: str, module: nn.Module) -> dict[str, torch.Tensor]:
    return {f"{prefix}.{k}": v.clone() for k, v in module.state_dict().items()}


def _save_old(path, hp: dict, state: dict, stage: str) -> dict:
    ckpt = {"hyper_parameters": hp, "state_dict": state, "rfmpose": {"stage": stage, "version": "0.9.0"},
            "epoch": 0, "global_step": 3, "pytorch-lightning_version": L.__version__}
    torch.save(ckpt, path)
    return ckpt


def old_fm_checkpoint(path, seed: int = 0, drop: tuple[str, ...] = (), **hparams) -> dict:
    """Write an old-layout stage-1 checkpoint: flat hyper-parameters (``OLD_FM_HPARAMS`` updated
    with ``hparams``, without the keys ``drop``), ``net.*``, ``ema_net.*`` and ``ema_updates``
    with different random weights in the two copies.

    Returns:
        ``{"ckpt", "hparams", "net", "ema_net"}`` (the two ``nn.ModuleDict`` whose weights it holds).
    """
    g = torch.Generator().manual_seed(seed)
    hp = {**OLD_FM_HPARAMS, **hparams}
    net, ema = old_fm_networks(hp, g), old_fm_networks(hp, g)
    state = {**_prefixed("net", net), **_prefixed("ema_net", ema), "ema_updates": torch.tensor(3)}
    saved = {k: v for k, v in hp.items() if k not in drop}
    return {"ckpt": _save_old(path, saved, state, "fm"), "hparams": saved, "net": net, "ema_net": ema}


def old_ppo_checkpoint(path, fm_hparams: dict, seed: int = 1, policy_ema: bool = False, point_critic: bool = True,
                       **ppo) -> dict:
    """Write an old-layout stage-2 checkpoint as the old ``PPOModule`` did: flat hyper-parameters
    (the stage-1 ones with ``ema_decay=0``, ``fm`` nesting them, the ``OLD_PPO_HPARAMS`` updated
    with ``ppo``; without ``POINT_CRITIC_KEYS`` unless ``point_critic``), weights ``net.*`` (the
    policy), ``critic.*``, ``reference.*`` (the frozen stage-1 networks), optionally
    ``policy_ema.*`` (what inference ran), ``ema_updates`` and ``updates``.

    The size head never trained in stage 2, so it is the same in every copy.

    Returns:
        ``{"ckpt", "hparams", "net", "critic", "reference", "policy_ema"}``.
    """
    from rfmpose.models.critic import Critic
    from rfmpose.registry import build

    g = torch.Generator().manual_seed(seed)
    settings = {**OLD_PPO_HPARAMS, **ppo}
    if not point_critic:
        settings = {k: v for k, v in settings.items() if k not in POINT_CRITIC_KEYS}
    fm = dict(fm_hparams)
    hp = {**fm, "ema_decay": 0.0, "fm": fm, **settings}
    reference = old_fm_networks(fm, g)
    net = old_fm_networks(fm, g)
    average = old_fm_networks(fm, g) if policy_ema else None
    for nets in (net, average):
        if nets is not None and "size" in reference:
            nets["size"].load_state_dict(reference["size"].state_dict())
    pose = build("pose", fm["pose"])
    critic = Critic(reference["encoder"].feature_dim, pose.dim, hidden_dim=int(settings["critic_hidden_dim"]),
                    num_points=int(settings.get("critic_points", 0)))  # 0: the paper's critic, before critic_points
    critic = _randomise(critic, g)
    state = {**_prefixed("net", net), "ema_updates": torch.tensor(0), **_prefixed("critic", critic),
             **_prefixed("reference", reference), "updates": torch.tensor(7)}
    if average is not None:
        state.update(_prefixed("policy_ema", average))
    return {"ckpt": _save_old(path, hp, state, "ppo"), "hparams": hp, "net": net, "critic": critic,
            "reference": reference, "policy_ema": average}
