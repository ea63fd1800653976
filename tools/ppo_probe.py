"""PPO diagnostics: updates with paired, seeded evaluations of the deterministic policy mean.

    python tools/ppo_probe.py --fm FM.ckpt --out probe.jsonl [--updates 45] [--every 15]
        [--val 448] [--set sigma=0.05 --set advantage=per_head ...] [--shuffle-advantages]
        [--fixed-train 64]

Runs ``PPOModule.ppo_update`` on training batches of the synthetic world (``--root``) and,
every ``--every`` updates, evaluates the policy mean (K = 30, H = 20, chordal mean, and value
ranking + mean) on the first ``--val`` test objects with the same prior draws each time, so
the numbers of one run are paired. One JSON line per update (rewards, KL, clip fraction) and
per evaluation goes to ``--out`` and stdout.

* ``--set KEY=VALUE``: a ``PPOModule`` setting (values parsed as JSON, else kept as strings).
* ``--shuffle-advantages``: the control: GAE (or, with ``exploration=one_step``, group)
  advantages permuted over the whole rollout, so the
  updates have the same sizes but carry no information about which actions were better.
* ``--zero-advantages``: the other control: every advantage 0, so the actor follows only its
  penalties (the anchor and, with ``fm_coef``, the flow-matching loss): what stage 2 does
  without its reinforcement-learning signal.
* ``--fixed-train N``: train on the same N training objects (no augmentation) every update and
  also evaluate on them, plus the median final errors of stochastic rollouts of those objects:
  does PPO improve the stochastic policy, the deterministic mean, or neither?

The figures of ``docs/results.md`` ("Why RL does not improve the averaged estimate") come from this script.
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


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    import torch

    import rfmpose.training.ppo as ppo_mod
    from rfmpose.data.datamodules import SynthDataModule
    from rfmpose.metrics.pose_accuracy import PoseAccuracy

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fm", required=True, help="stage=fm checkpoint")
    ap.add_argument("--root", default="data_cache/synth/default", help="synthetic world")
    ap.add_argument("--out", required=True, help="JSON lines file")
    ap.add_argument("--updates", type=int, default=45)
    ap.add_argument("--every", type=int, default=15)
    ap.add_argument("--val", type=int, default=448, help="test objects evaluated (multiple of 32)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--shuffle-advantages", action="store_true")
    ap.add_argument("--zero-advantages", action="store_true")
    ap.add_argument("--fixed-train", type=int, default=0, metavar="N")
    ap.add_argument("--batch-size", type=int, default=32, help="training objects per update")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    settings = dict(kv.split("=", 1) for kv in args.set)
    if args.shuffle_advantages:
        gae = ppo_mod.gae

        def shuffled(rewards, values, lam):
            adv, ret = gae(rewards, values, lam)
            # shuffle the finite entries only: with critic_states=last the states the critic
            # does not value have NaN advantages, which must stay where they are
            flat = adv.flatten().clone()
            ok = torch.isfinite(flat)
            flat[ok] = flat[ok][torch.randperm(int(ok.sum()))]
            return flat.view_as(adv), ret

        ppo_mod.gae = shuffled
        group_advantages = ppo_mod.group_advantages

        def shuffled_groups(returns, group_size):
            adv = group_advantages(returns, group_size)
            return adv.flatten()[torch.randperm(adv.numel())].view_as(adv)

        ppo_mod.group_advantages = shuffled_groups
    if args.fixed_train and args.batch_size != 32:
        ap.error("--fixed-train trains on batches of 32 fixed objects; --batch-size does not apply")
    if args.shuffle_advantages and args.zero_advantages:
        ap.error("--shuffle-advantages and --zero-advantages exclude each other")
    if args.zero_advantages:
        gae = ppo_mod.gae
        ppo_mod.gae = lambda rewards, values, lam: (lambda adv, ret: (adv * 0, ret))(*gae(rewards, values, lam))
        ppo_mod.group_advantages = lambda returns, group_size: returns * 0
    module = ppo_mod.PPOModule.from_fm_checkpoint(args.fm, **{k: _value(v) for k, v in settings.items()})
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
            acc.update(module.estimate(b, num_candidates=30, steps=20, aggregator="mean", ranker=ranker, generator=g), b)
        return {k: round(100 * float(v), 1) for k, v in zip(acc.threshold_keys, acc.compute()["mean_acc"])}

    def evaluate(update):
        module.eval()
        rec = {"update": update, "mean": accuracy(val, "none"), "value": accuracy(val, "value")}
        if fixed:
            rec["train_mean"] = accuracy(fixed, "none")
            g, rot, trans = torch.Generator().manual_seed(2), [], []
            for b in fixed:
                roll = module.rollout(b, generator=g)
                rot.append(roll["final_rot_err"].flatten())
                trans.append(roll["final_trans_err"].flatten())
            rec["stochastic_median_rot_deg"] = round(float(torch.cat(rot).median()), 3)
            rec["stochastic_median_trans_cm"] = round(float(torch.cat(trans).median()), 3)
        module.train()
        return rec

    keys = ("reward_rot", "reward_trans", "final_rot_err_deg", "final_trans_err_cm",
            "explained_var_rot", "explained_var_trans", "approx_kl", "clip_frac", "fm_loss", "anchor")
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
