"""Does a PPO gradient from some objects improve the policy on others? A transfer diagnosis.

    python tools/gradient_transfer.py --fm FM.ckpt [--sizes 64 256 1024] [--held-out 128]
        [--steps 0.03 0.1 0.3 1] [--set tau_rot_deg=30 ...] [--out transfer.json]

From the stage-1 policy, estimates three descent directions on training objects of the
synthetic world (``--root``): the PPO policy gradient (one-step exploration, group advantages,
the surrogate at ratio 1, as the first minibatch of an update sees it) from ``--sizes``
objects each, the flow-matching loss gradient from the largest size, and a random direction.
For each unit direction and step length it moves the velocity network's weights, then scores
the deterministic policy mean (K = 30, H = 20, the same prior draws every time) on
``--held-out`` test objects and on the first 64 objects the gradients came from: the mean final
reward (rotation + translation heads), the fraction of candidates within 5°2cm, and the 5°2cm
accuracy of the candidates' chordal mean (what ``ranker=none aggregator=mean`` reports).

A direction that only raises the in-sample score has fitted those objects; one that raises the
held-out score carries what RL fine-tuning needs, a correction shared across objects.
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    import torch

    import rfmpose.training.ppo as ppo_mod
    from rfmpose.data.datamodules import SynthDataModule
    from rfmpose.inference.pipeline import rank_and_aggregate
    from rfmpose.machine import describe
    from rfmpose.metrics.pose_accuracy import PoseAccuracy
    from rfmpose.registry import build

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fm", required=True, help="stage=fm checkpoint")
    ap.add_argument("--root", default="data_cache/synth/default", help="synthetic world")
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 256, 1024], help="objects per PPO gradient (multiples of --batch)")
    ap.add_argument("--held-out", type=int, default=128, help="test objects scored (a multiple of --batch)")
    ap.add_argument("--batch", type=int, default=32, help="objects per rollout batch")
    ap.add_argument("--steps", type=float, nargs="+", default=[0.03, 0.1, 0.3, 1.0], help="step lengths (weight-space norm)")
    ap.add_argument("--out", default=None, help="also write the results as JSON here")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a PPOModule setting (JSON value)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    settings = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    if settings.get("exploration", "one_step") != "one_step" or settings.get("policy_ema_decay", 0):
        ap.error("the directions are one-step policy gradients scored on the policy itself: "
                 "exploration=every_step and policy_ema_decay are not supported")
    module = ppo_mod.PPOModule.from_fm_checkpoint(args.fm, **{"anchor_coef": 0.0, **settings})
    params = list(module.net["velocity"].parameters())
    dm = SynthDataModule(root=args.root, batch_size=args.batch, augment=dict(enabled=False))
    dm.setup("fit")
    train_batches = [b for _, b in zip(range(max(args.sizes) // args.batch), dm.train_dataloader())]
    held_out = [b for _, b in zip(range(args.held_out // args.batch), dm.val_dataloader())]
    if len(train_batches) * args.batch < max(args.sizes) or len(held_out) * args.batch < args.held_out:
        ap.error(f"{args.root}: fewer training or test objects than --sizes / --held-out ask for")
    in_sample = train_batches[: max(1, 64 // args.batch)]
    none, mean = build("ranker", "none"), build("aggregator", "mean")

    def pg_gradient(batches):
        """Gradient of the PPO surrogate at ratio 1, advantages normalised over all batches."""
        xs, ts, acts, feats, advs = [], [], [], [], []
        for b in batches:
            roll = module.rollout(b)
            data = module.one_step_actor_set(roll)
            xs.append(data["x"])
            ts.append(data["t"])
            acts.append(data["a"])
            feats.append(roll["feature"][data["obj"]])
            advs.append(module.joint_advantage(data))
        adv = torch.cat(advs)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        module.zero_grad(set_to_none=True)
        start = 0
        for x, t, a, f in zip(xs, ts, acts, feats):
            n = x.shape[0]
            mu = module.net["velocity"].velocity(x, t, module.net["velocity"].condition(f))
            logp = module._joint(module._log_probs(a, mu))
            (-(adv[start : start + n] * logp).sum() / adv.numel()).backward()
            start += n
        return [p.grad.detach().clone() for p in params]

    def fm_gradient(batches):
        module.zero_grad(set_to_none=True)
        for b in batches:
            x1 = module.encode_pose(b["R"], b["t"], b["points"])
            with torch.no_grad():
                feature = module.net["encoder"](b["points"])
            (module._fm_loss(x1, module.net["velocity"].condition(feature)) / len(batches)).backward()
        return [p.grad.detach().clone() for p in params]

    @torch.no_grad()
    def score(batches):
        """(mean final reward, % candidates within 5°2cm, % objects whose chordal mean is)."""
        reward, hits, n, acc = 0.0, 0.0, 0, PoseAccuracy()
        for i, b in enumerate(batches):
            cands = module.sample_with_values(b["points"], 30, 20, generator=torch.Generator().manual_seed(100 + i))
            e_rot, e_trans = module._errors(cands["x"], b["points"].mean(1), b["R"], b["t"], module._symmetric_for(b))
            r1, r2 = ppo_mod.step_rewards(e_rot, e_trans, module.hparams.tau_rot_deg, module.hparams.tau_trans_cm,
                                          module.hparams.reward_bonus)
            reward += float((r1 + r2).sum())
            hits += float(((e_rot < 5) & (e_trans < 2)).float().sum())
            n += e_rot.numel()
            R, t = rank_and_aggregate(cands["R"], cands["t"], none, mean, 1.0, batch=b)
            acc.update({"R": R, "t": t}, b)
        return round(reward / n, 4), round(100 * hits / n, 2), round(100 * float(acc.compute()["mean_acc"][0]), 1)

    @torch.no_grad()
    def moved(direction, step):
        norm = torch.sqrt(sum(d.square().sum() for d in direction))
        saved = [p.detach().clone() for p in params]
        for p, d in zip(params, direction):
            p -= step * d / norm
        out = {"held_out": score(held_out), "in_sample": score(in_sample)}
        for p, s in zip(params, saved):
            p.copy_(s)
        return out

    directions = {f"ppo_{n}": pg_gradient(train_batches[: n // args.batch]) for n in args.sizes}
    directions[f"fm_{max(args.sizes)}"] = fm_gradient(train_batches)
    gen = torch.Generator().manual_seed(7)
    directions["random"] = [torch.randn(p.shape, generator=gen) for p in params]
    flat = {k: torch.cat([d.flatten() for d in v]) for k, v in directions.items()}
    names = list(flat)
    cosines = {f"{a}|{b}": round(float(torch.nn.functional.cosine_similarity(flat[a], flat[b], dim=0)), 4)
               for i, a in enumerate(names) for b in names[i + 1 :]}
    norms = {k: round(float(v.norm()), 5) for k, v in flat.items()}
    results = {"machine": describe(), "base": {"held_out": score(held_out), "in_sample": score(in_sample)},
               "gradient_norms": norms, "cosines": cosines, "moves": {}}
    print("gradient norms:", json.dumps(norms))
    print(f"score = (mean final reward, % candidates within 5°2cm, % objects within 5°2cm by the candidates' mean); base: {results['base']}")
    for name, direction in directions.items():
        for step in args.steps:
            res = moved(direction, step)
            results["moves"][f"{name}@{step:g}"] = res
            print(f"{name:>10} step {step:>5g}: held-out {res['held_out']}  in-sample {res['in_sample']}", flush=True)
    print("cosines:", json.dumps(cosines))
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
