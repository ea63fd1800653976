"""Why ``experiment=ppo_paper`` stops in its first update: the PPO ratio step by step.

    python experiments/probes/ppo_ratio_drift.py --fm FM.ckpt [--batch-size 64] [--set KEY=VALUE ...]

Builds the stage-2 module of ``rfmpose fit stage=ppo experiment=ppo_paper init_from=FM.ckpt``
(plus ``--set`` overrides of the ``ppo`` section, e.g. ``--set train_encoder=false``), runs one
PPO update on one training batch of the default synthetic world, and prints for every actor
step (epoch, minibatch) the largest |log ratio| and the approximate KL, and the step where the
ratio guard (|log ratio| > log max_ratio) would stop the run. One JSON line per step goes to
``--out`` if given. ``experiments/findings/ppo.md`` ("The paper's form") reports what it found.
"""

from __future__ import annotations

import argparse
import json
import math
import sys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fm", required=True, help="stage-1 checkpoint (or bundled)")
    ap.add_argument("--root", default="data_cache/synth/default", help="synthetic world")
    ap.add_argument("--batch-size", type=int, default=64, help="training objects of the update")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a ppo.* setting")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", help="JSON lines file")
    args = ap.parse_args(argv)

    import torch

    from rfmpose.cli import compose_config
    from rfmpose.registry import build
    from rfmpose.training.ppo import PPOModule

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    overrides = ["stage=ppo", "experiment=ppo_paper", f"init_from={args.fm}", f"data.root={args.root}",
                 f"data.batch_size={args.batch_size}", *[f"ppo.{kv}" for kv in args.set]]
    cfg = compose_config("fit", overrides)
    module = PPOModule.from_config(cfg)
    data = build("datamodule", cfg.data)
    data.setup("fit")
    batch = next(iter(data.train_dataloader()))
    steps = []
    original = module._check_ratios

    def record(ratio, log_ratio, loss, first):
        lr = log_ratio.detach()
        steps.append({"step": len(steps), "max_abs_log_ratio": float(lr.abs().max()),
                      "approx_kl": float(((ratio.detach() - 1) - lr).mean()),
                      "clip_frac": float(((ratio.detach() - 1).abs() > module.settings.clip_range).float().mean())})
        try:
            original(ratio, log_ratio, loss, first)
        except FloatingPointError:
            steps[-1]["guard"] = "tripped"
            module.settings.max_ratio = float("inf")  # go on: measure the whole update

    module._check_ratios = record
    actor, critic = module.configure_optimizers()
    module._optimizers = lambda: (actor, critic)
    s = module.settings
    module.ppo_update({**batch, "points": module.net.observe(batch["points"])[0]})
    limit = math.log(float(cfg.ppo.max_ratio))
    first_trip = next((r["step"] for r in steps if r["max_abs_log_ratio"] > limit), None)
    per_epoch = max(1, len(steps) // max(1, int(s.ppo_epochs)))
    print(f"settings: {' '.join(args.set) or 'experiment=ppo_paper as it is'}; {len(steps)} actor steps "
          f"({s.ppo_epochs} epochs x {per_epoch} minibatches of {s.minibatch_size})")
    for r in steps[:: max(1, len(steps) // 10)] + steps[-1:]:
        print(f"  step {r['step']:4d}: max |log ratio| {r['max_abs_log_ratio']:.3f}, approx KL {r['approx_kl']:.2e}, "
              f"clipped {100 * r['clip_frac']:.1f} %")
    print(f"the ratio guard (|log ratio| > {limit:.2f}) trips at step: {first_trip}")
    if args.out:
        with open(args.out, "a", encoding="utf-8") as fh:
            for r in steps:
                fh.write(json.dumps({"settings": args.set, **r}) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
