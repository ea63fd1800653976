"""Does a PPO gradient from some objects improve the policy on others? A transfer diagnosis.

    python experiments/probes/gradient_transfer.py --fm FM.ckpt [--sizes 64 256 1024] [--held-out 128]
        [--steps 0.03 0.1 0.3 1] [--set tau_rot_deg=30 ...] [--out transfer.json]

What it measures: whether the policy-gradient signal of stage 2 is a correction shared across
objects or a fit of the objects it came from. From the stage-1 policy, it estimates three
descent directions on training objects of the synthetic world (``--root``): the PPO policy
gradient (the configured exploration's rollouts and advantages, one-step by default; the
surrogate at ratio 1, as the first minibatch of an update sees it, with the advantages
normalised over all objects) from ``--sizes`` objects each, the stage-1 flow-matching loss
gradient from the largest size (with the checkpoint's loss settings), and a random direction.
For each unit direction and step length it moves the velocity network's weights, then scores
the deterministic policy mean (K = 30, H = 20, the same prior draws every time) on
``--held-out`` test objects and on the first 64 objects the gradients came from: the mean final
reward (rotation + translation heads), the fraction of candidates within 5°2cm, and the 5°2cm
accuracy of the candidates' chordal mean (what ``ranker=none aggregator=mean`` reports).

A direction that only raises the in-sample score has fitted those objects; one that raises the
held-out score carries what RL fine-tuning needs, a correction shared across objects.
``experiments/findings/ppo.md`` (points 7 and 8) reports what it found.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys


def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    from pathlib import Path

    import torch

    from rfmpose.data.datamodules import SynthDataModule
    from rfmpose.inference.checkpoints import read_checkpoint
    from rfmpose.inference.pipeline import rank_and_aggregate
    from rfmpose.machine import describe
    from rfmpose.metrics.pose_accuracy import PoseAccuracy
    from rfmpose.registry import build
    from rfmpose.training.fm import cfm_loss, sample_times
    from rfmpose.training.ppo.module import PPOModule
    from rfmpose.training.ppo.objectives import gaussian_log_prob, vector_pose_errors, step_rewards, symmetric_for
    from rfmpose.training.settings import LossSettings, settings

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fm", required=True, help="stage=fm checkpoint")
    ap.add_argument("--root", default="data_cache/synth/default", help="synthetic world")
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 256, 1024], help="objects per PPO gradient (multiples of --batch)")
    ap.add_argument("--held-out", type=int, default=128, help="test objects scored (a multiple of --batch)")
    ap.add_argument("--batch", type=int, default=32, help="objects per rollout batch")
    ap.add_argument("--steps", type=float, nargs="+", default=[0.03, 0.1, 0.3, 1.0], help="step lengths (weight-space norm)")
    ap.add_argument("--out", default=None, help="also write the results as JSON here")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a stage-2 setting (JSON value, else a string)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    ppo_settings = {k: _value(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    module = PPOModule.from_fm_checkpoint(args.fm, **ppo_settings)
    if module.exploration.advantages_read_critic:
        ap.error(f"exploration={module.settings.exploration}: its advantages read the critic, which is untrained "
                 "here; the directions need advantages without one (one_step, one_step_aggregate)")
    net, s = module.net, module.settings
    hp = read_checkpoint(Path(args.fm)).get("hyper_parameters") or {}
    # the stage-1 loss settings (checkpoints written before the settings split keep them flat)
    flat_loss = {f.name: hp[f.name] for f in dataclasses.fields(LossSettings) if f.name in hp}
    loss = settings(LossSettings, hp["loss"] if isinstance(hp.get("loss"), dict) else flat_loss, "loss")
    params = list(net.velocity.parameters())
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
        rollouts = [module.exploration.rollout(net, b, s) for b in batches]
        adv = torch.cat([r.actor["adv"] for r in rollouts])
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        module.zero_grad(set_to_none=True)
        start = 0
        for r in rollouts:
            data = r.actor
            n = data["x"].shape[0]
            mu = net.velocity.velocity(data["x"], data["t"], net.velocity.condition(r.feature[data["obj"]]))
            logp = gaussian_log_prob(data["a"], mu, s.sigma)
            (-(adv[start : start + n] * logp).sum() / adv.numel()).backward()
            start += n
        return [p.grad.detach().clone() for p in params]

    def fm_gradient(batches):
        """Gradient of the stage-1 loss on ``repeats`` fresh (t, x0) draws per object."""
        module.zero_grad(set_to_none=True)
        for b in batches:
            x1 = net.encode_pose(b["R"], b["t"], b["points"])
            with torch.no_grad():
                feature = net.encoder(b["points"])
            cond = net.velocity.condition(feature)
            n, r = x1.shape[0], int(loss.repeats)
            t = sample_times((n, r), loss.time_sampling, loss.logit_normal_mean, loss.logit_normal_std, device=x1.device)
            x0 = torch.randn(n, r, x1.shape[-1], device=x1.device, dtype=x1.dtype)
            (cfm_loss(lambda x, tt: net.velocity.velocity(x, tt, cond), x1, x0, t) / len(batches)).backward()
        return [p.grad.detach().clone() for p in params]

    @torch.no_grad()
    def score(batches):
        """(mean final reward, % candidates within 5°2cm, % objects whose chordal mean is)."""
        reward, hits, n, acc = 0.0, 0.0, 0, PoseAccuracy()
        for i, b in enumerate(batches):
            cands = net.sample(b["points"], 30, 20, generator=torch.Generator().manual_seed(100 + i))
            e_rot, e_trans = vector_pose_errors(net.pose, cands["x"], b["points"].mean(1), b["R"], b["t"], symmetric_for(b))
            r1, r2 = step_rewards(e_rot, e_trans, s.tau_rot_deg, s.tau_trans_cm, s.reward_bonus)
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
        for p, saved_p in zip(params, saved):
            p.copy_(saved_p)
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
