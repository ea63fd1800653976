"""PPO diagnostics: updates with paired, seeded evaluations of the deterministic policy mean.

    python experiments/probes/ppo_probe.py --fm FM.ckpt --out probe.jsonl [--updates 45] [--every 15]
        [--val 448] [--set sigma=0.05 --set exploration=every_step ...] [--shuffle-advantages]
        [--fixed-train 64] [--batch-size 256]

What it measures: whether stage-2 updates improve the policy mean that inference integrates.
It runs ``PPOModule.ppo_update`` (no Trainer) on training batches of the synthetic world
(``--root``) and, every ``--every`` updates, evaluates the policy mean (K = 30, H = 20,
chordal mean of all candidates, and value ranking + mean) on the first ``--val`` test objects
with the same prior draws each time, so the numbers of one run are paired. One JSON line per
update (rewards, explained variance, KL, clip fraction) and per evaluation goes to ``--out``
and stdout. ``experiments/findings/ppo.md`` ("Why RL does not improve the averaged estimate",
points 1 to 7) reports what it found.

* ``--set KEY=VALUE``: a stage-2 setting (``rfmpose.training.settings.PPOSettings``; values
  parsed as JSON, else kept as strings), e.g. ``--set exploration=one_step_aggregate`` with the
  research plugin (``experiments/``) installed.
* ``--shuffle-advantages``: the control: the rollout's actor advantages permuted over the whole
  rollout, so the updates have the same sizes but carry no information about which actions
  were better (the critic's targets are untouched).
* ``--fixed-train N``: train on the same N training objects (no augmentation) every update and
  also evaluate on them, plus the median final errors of stochastic rollouts of those objects
  (one noisy step per trajectory for one-step strategies, every step noisy otherwise): does
  PPO improve the stochastic policy, the deterministic mean, or neither?

The retired switches measured in ``ppo.md`` (``anchor_coef``, ``fm_coef``, ``advantage``,
``reward_steps``, ...) and the ``--zero-advantages`` control, which showed what those
penalties did alone, need the code before the model/recipe split (rfmpose 0.1.0 with one
``rfmpose/training/ppo.py`` module; the probe was ``tools/ppo_probe.py`` there).
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


class ShuffledAdvantages:
    """The control strategy: ``inner``'s rollouts with their actor advantages permuted."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.advantages_read_critic = inner.advantages_read_critic

    def rollout(self, model, batch, settings, generator=None):
        import torch

        roll = self.inner.rollout(model, batch, settings, generator)
        adv = roll.actor["adv"]
        roll.actor["adv"] = adv[torch.randperm(adv.numel(), device=adv.device)]
        return roll


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    import torch

    from rfmpose.data.datamodules import SynthDataModule
    from rfmpose.metrics.pose_accuracy import PoseAccuracy
    from rfmpose.training.ppo.exploration import OneStepExploration, simulate
    from rfmpose.training.ppo.module import PPOModule

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fm", required=True, help="stage=fm checkpoint")
    ap.add_argument("--root", default="data_cache/synth/default", help="synthetic world")
    ap.add_argument("--out", required=True, help="JSON lines file")
    ap.add_argument("--updates", type=int, default=45)
    ap.add_argument("--every", type=int, default=15)
    ap.add_argument("--val", type=int, default=448, help="test objects evaluated (multiple of 32)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--shuffle-advantages", action="store_true")
    ap.add_argument("--fixed-train", type=int, default=0, metavar="N")
    ap.add_argument("--batch-size", type=int, default=32, help="training objects per update")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    if args.fixed_train and args.batch_size != 32:
        ap.error("--fixed-train trains on batches of 32 fixed objects; --batch-size does not apply")

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    settings = {k: _value(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    module = PPOModule.from_fm_checkpoint(args.fm, **settings)
    strategy = module.exploration
    if args.shuffle_advantages:
        module.exploration = ShuffledAdvantages(strategy)
    augment = None if args.fixed_train else dict(enabled=True, rot_deg=15.0, scale_range=[0.8, 1.2],
                                                  jitter_std=0.002, jitter_clip=0.005)
    dm = SynthDataModule(root=args.root, batch_size=32, augment=augment or dict(enabled=False))
    dm.setup("fit")
    val = [b for _, b in zip(range(args.val // 32), dm.val_dataloader())]
    fixed = [b for _, b in zip(range(max(1, args.fixed_train // 32)), dm.train_dataloader())] if args.fixed_train else []
    dm.batch_size = args.batch_size

    def accuracy(batches, ranker):
        acc, g = PoseAccuracy(), torch.Generator().manual_seed(1)
        for b in batches:
            acc.update(module.net.estimate(b, {"num_candidates": 30, "steps": 20, "ranker": ranker, "aggregator": "mean"}, generator=g), b)
        return {k: round(100 * float(v), 1) for k, v in zip(acc.threshold_keys, acc.compute()["mean_acc"])}

    def stochastic_errors(batches):
        """Median final errors of rollouts of the policy with its exploration noise."""
        s, g, rot, trans = module.settings, torch.Generator().manual_seed(2), [], []
        k, h = int(s.rollouts_per_object), int(s.rollout_steps)
        for b in batches:
            n = b["points"].shape[0]
            x = torch.randn(n, k, module.net.pose.dim, generator=g)
            noisy = torch.randint(0, h, (n, k), generator=g) if isinstance(strategy, OneStepExploration) else None
            sim = simulate(module.net, b, x, s, noisy_step=noisy, generator=g)
            rot.append(sim["final_rot_err"].flatten())
            trans.append(sim["final_trans_err"].flatten())
        return round(float(torch.cat(rot).median()), 3), round(float(torch.cat(trans).median()), 3)

    def evaluate(update):
        module.eval()
        rec = {"update": update, "mean": accuracy(val, "none"), "value": accuracy(val, "value")}
        if fixed:
            rec["train_mean"] = accuracy(fixed, "none")
            rec["stochastic_median_rot_deg"], rec["stochastic_median_trans_cm"] = stochastic_errors(fixed)
        module.train()
        return rec

    keys = ("reward_rot", "reward_trans", "final_rot_err_deg", "final_trans_err_cm",
            "explained_var_rot", "explained_var_trans", "approx_kl", "clip_frac",
            "aggregate_reward_rot", "aggregate_reward_trans")
    with open(args.out, "w", encoding="utf-8") as log:
        def emit(rec):
            line = json.dumps(rec)
            log.write(line + "\n")
            log.flush()
            print(line, flush=True)

        emit(evaluate(0))
        loader, epoch = dm.train_dataloader(), 0
        start, batches = time.perf_counter(), iter(loader)
        for update in range(1, args.updates + 1):
            if fixed:
                batch = fixed[update % len(fixed)]
            else:
                try:
                    batch = next(batches)
                except StopIteration:  # a new epoch: a new shuffle order
                    epoch += 1
                    loader.sampler.set_epoch(epoch)
                    batches = iter(loader)
                    batch = next(batches)
            stats = module.ppo_update(batch)
            emit({"u": update, **{k: round(stats[k], 4) for k in keys if k in stats},
                  "s": round(time.perf_counter() - start, 1)})
            if update % args.every == 0:
                emit(evaluate(update))
    return 0


if __name__ == "__main__":
    sys.exit(main())
