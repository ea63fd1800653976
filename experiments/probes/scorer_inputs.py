"""What should the candidate scorer read (``findings/scorer_inputs.md``)?

The bundled scorer (``stage=scorer``) reads 128 points of the cloud in each candidate's frame.
The camera and laptop stay below 45 % at 5°2cm while the oracle shows good candidates exist, so
this probe asks whether more points, surface normals (local geometry: the smallest principal
axis of each point's 16 nearest neighbours, oriented towards the camera, rotated into the
candidate's frame) or more training candidates rank them better.

The frozen flow's candidates are drawn once and cached (``--cache``): the training split of the
bundled recipe (detector noise) over ``--passes`` passes at 32 candidates, and a validation world
(``--val-root``, not the test split) at K = 50, H = 20, clean and under the detector model, two
draw seeds. Each variant is then fitted on the cache (listwise loss, as ``stage=scorer``) and
ranks the validation candidates with the defaults (ρ = 0.3, ``mode``).

    python experiments/probes/scorer_inputs.py --variants base,p512,normals,normals_p512 --seeds 0,1,2
"""

from __future__ import annotations

import argparse
import os
import time

import torch
from torch import nn

from rfmpose.categories import CATEGORIES
from rfmpose.cli import compose_config
from rfmpose.inference.settings import InferenceSettings

DEFAULT_KEEP_RATIO = InferenceSettings().keep_ratio
from rfmpose.inference.checkpoints import load_pose_model
from rfmpose.inference.pipeline import build_component, candidate_errors
from rfmpose.inference.rankers import keep_count, top_k_mask
from rfmpose.metrics.errors import pose_errors
from rfmpose.models.scorer import even_stride, listwise_loss
from rfmpose.registry import build

def normals(points: torch.Tensor, num_points: int, k: int = 16) -> torch.Tensor:
    """Unit normals ``(B, P, 3)`` at the even-stride points of clouds ``(B, N, 3)``: the smallest
    principal axis of each point's ``k`` nearest neighbours, pointing towards the camera (origin)."""
    p = even_stride(points, num_points)
    idx = torch.cdist(p, points).topk(k, largest=False).indices
    nb = torch.gather(points[:, None].expand(-1, p.shape[1], -1, -1), 2, idx[..., None].expand(-1, -1, -1, 3))
    nb = nb - nb.mean(2, keepdim=True)
    n = torch.linalg.eigh(nb.transpose(2, 3) @ nb).eigenvectors[..., 0]
    return torch.where(((n * p).sum(-1, keepdim=True) > 0), -n, n)


class Scorer(nn.Module):
    """The bundled scorer's network (``frame_pointnet``), optionally reading normals too."""

    def __init__(self, num_points: int, use_normals: bool, offset: bool = False, width: int = 128,
                 hidden: int = 256, point_norm: bool = True, fourier: int = 0) -> None:
        super().__init__()
        self.num_points, self.use_normals, self.offset, self.fourier = num_points, use_normals, offset, fourier
        d = (9 if use_normals else 6) + 6 * fourier
        norm = [nn.LayerNorm(64)] if point_norm else []
        self.point = nn.Sequential(nn.Linear(d, 64), *norm, nn.ReLU(), nn.Linear(64, width))
        self.head = nn.Sequential(nn.Linear(2 * width + 3, hidden), nn.LayerNorm(hidden), nn.ReLU(),
                                  nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 5 if offset else 2))

    def forward(self, points, nrm, R, t, size):
        """Scores ``(B, K, 2)`` of candidates ``R (B, K, 3, 3)``, ``t (B, K, 3)`` (with ``offset``,
        then the predicted translation error ``Rᵀ(t_true − t)`` in cm, ``(B, K, 5)``)."""
        p = even_stride(points, self.num_points)
        local = torch.einsum("bkji,bknj->bkni", R, p[:, None] - t[:, :, None])
        half = (0.5 * size).clamp_min(1e-3)[:, None, None].expand(-1, R.shape[1], 1, -1)
        x = [local * 10.0, local / half]
        if self.use_normals:
            x.append(torch.einsum("bkji,bnj->bkni", R, even_stride(nrm, self.num_points)))
        for j in range(self.fourier):  # fine position in the box: sin and cos at 2^j · π
            a = (2.0 ** j * torch.pi) * x[1]
            x += [torch.sin(a), torch.cos(a)]
        f = self.point(torch.cat(x, -1))
        return self.head(torch.cat([f.amax(2), f.mean(2), half[:, :, 0] * 10.0], -1))


def diagnose(name: str, seed, net: Scorer, rows: list[dict]) -> None:
    """The clean accuracy with each part ranked by the truth, and with other translation rankings."""
    for label, kw in (("oracle rot", dict(oracle="rot")), ("oracle trans", dict(oracle="trans")),
                      ("trans by s_rot", dict(trans_by="rot")), ("trans by sum", dict(trans_by="sum"))):
        a = evaluate(net, rows, **kw)
        print(f"{name} {label} | {seed} | " + " | ".join(f"{x:.1f}" for x in a[:-1]) + f" | {a[-1]:.1f} |",
              flush=True)


class Ensemble(nn.Module):
    """The mean output of several scorers."""

    def __init__(self, nets: list[Scorer]) -> None:
        super().__init__()
        self.nets, self.offset = nn.ModuleList(nets), nets[0].offset

    def forward(self, *args):
        return torch.stack([n(*args) for n in self.nets]).mean(0)


@torch.no_grad()
def build_cache(fm, path: str, passes: int, val_root: str, train_root: str | None = None) -> dict:
    """Training candidates (32 per object, ``passes`` passes) and validation candidates."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    cfg = compose_config("fit", ["experiment=bundled", *([f"data.root={train_root}"] if train_root else [])])
    dm = build("datamodule", cfg.data)
    dm.setup("fit")
    train, start = [], time.time()
    for e in range(passes):
        for batch in dm.train_dataloader():
            points = fm.observe(batch["points"])[0]
            c = fm.sample(points, 32, 20, generator=g)
            rot_err, trans_err = candidate_errors(c["R"], c["t"], batch)
            train.append(dict(points=points, R=c["R"], t=c["t"], size=c["size"], rot_err=rot_err.float(),
                              trans_err=trans_err.float(), t_gt=batch["t"].float()))
        print(f"train pass {e + 1}: {len(train)} batches {time.time() - start:.0f}s", flush=True)
    val = {}
    for strength in (0, 1):
        cfg = compose_config("eval", [f"data.root={val_root}", f"data.mask_noise.strength={strength}"])
        dm = build("datamodule", cfg.data)
        dm.setup("test")
        for seed in (0, 1):
            rows = []
            for i, batch in enumerate(dm.test_dataloader()):
                points = fm.observe(batch["points"])[0]
                c = fm.sample(points, 50, 20, generator=torch.Generator().manual_seed(1000 * seed + i))
                rows.append(dict(points=points, R=c["R"], t=c["t"], size=c["size"], R_gt=batch["R"],
                                 t_gt=batch["t"], category=batch["category"],
                                 handle_visible=batch["handle_visible"]))
            val[(strength, seed)] = rows
    cache = dict(train=train, val=val)
    torch.save(cache, path)
    return cache


def with_normals(rows: list[dict]) -> None:
    for r in rows:
        if "normals" not in r:
            r["normals"] = normals(r["points"], r["points"].shape[1])


def make(variant: dict) -> Scorer:
    return Scorer(variant["points"], variant["normals"], variant.get("offset", False),
                  variant.get("width", 128), variant.get("hidden", 256), variant.get("point_norm", True),
                  variant.get("fourier", 0))


def fit(variant: dict, train: list[dict], steps: int, seed: int) -> Scorer:
    """A scorer fitted on the cached training candidates."""
    torch.manual_seed(seed)
    net = make(variant)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-3, total_steps=steps,
                                                pct_start=max(0.05, 2.0 / steps))
    g = torch.Generator().manual_seed(seed)
    kt = variant["train_k"]
    for step in range(steps):
        r = train[int(torch.randint(len(train), (1,), generator=g))]
        sel = torch.randperm(32, generator=g)[:kt]
        s = net(r["points"], r.get("normals"), r["R"][:, sel], r["t"][:, sel], r["size"])
        loss = (listwise_loss(s[..., 0], r["rot_err"][:, sel], 5.0)
                + listwise_loss(s[..., 1], r["trans_err"][:, sel], 1.0))
        if net.offset:
            R, t = r["R"][:, sel], r["t"][:, sel]
            target = 100.0 * torch.einsum("bkji,bkj->bki", R, r["t_gt"][:, None] - t)
            loss = loss + nn.functional.huber_loss(s[..., 2:], target)
        opt.zero_grad(), loss.backward(), opt.step(), sched.step()
    return net.eval()


@torch.no_grad()
def evaluate(net: Scorer, rows: list[dict], oracle: str = "", trans_by: str = "trans",
             ratios: tuple[float, float] = (DEFAULT_KEEP_RATIO, DEFAULT_KEEP_RATIO)) -> list[float]:
    """5°2cm per category and the mean, ρ = the default, ``mode``; ``oracle`` ("rot" or "trans")
    ranks that part by the true errors instead (which head limits the accuracy); ``trans_by``
    ranks the translations by ``s_trans`` ("trans"), ``s_rot`` ("rot") or the sum of the two
    standardised over each object's candidates ("sum"); ``ratios``: ρ of rotations and of translations."""
    agg = build_component("aggregator", "mode")
    keep, keep_t = (keep_count(50, r) for r in ratios)
    errs = []
    for r in rows:
        s = net(r["points"], r.get("normals"), r["R"], r["t"], r["size"])
        t = r["t"] + torch.einsum("bkij,bkj->bki", r["R"], s[..., 2:]) / 100.0 if net.offset else r["t"]
        if oracle:
            true = candidate_errors(r["R"], t, dict(R=r["R_gt"], t=r["t_gt"], category=r["category"],
                                                         handle_visible=r["handle_visible"]))
            j = ("rot", "trans").index(oracle)
            s[..., j] = -true[j]
        if trans_by == "rot":
            s[..., 1] = s[..., 0]
        elif trans_by == "sum":
            z = (s[..., :2] - s[..., :2].mean(1, keepdim=True)) / s[..., :2].std(1, keepdim=True).clamp_min(1e-6)
            s[..., 1] = z.sum(-1)
        Rp, tp = agg(r["R"], t, top_k_mask(s[..., 0], keep), top_k_mask(s[..., 1], keep_t))
        rot, trans = pose_errors(Rp.double(), tp.double(), r["R_gt"].double(), r["t_gt"].double(),
                                 r["category"], r["handle_visible"])
        errs.append((rot, trans, r["category"]))
    rot, trans, cat = (torch.cat([e[j] for e in errs]) for j in range(3))
    ok = ((rot <= 5) & (trans <= 2)).double()
    cells = [100 * ok[cat == ci].mean().item() for ci in range(len(CATEGORIES)) if (cat == ci).any()]
    return cells + [sum(cells) / len(cells)]


VARIANTS = {
    "base": dict(points=128, normals=False, train_k=16),
    "k32": dict(points=128, normals=False, train_k=32),
    "p256": dict(points=256, normals=False, train_k=16),
    "p512": dict(points=512, normals=False, train_k=16),
    "normals": dict(points=128, normals=True, train_k=16),
    "normals_p256": dict(points=256, normals=True, train_k=16),
    "normals_p512": dict(points=512, normals=True, train_k=16),
    "normals_k32": dict(points=128, normals=True, train_k=32),
    "nonorm": dict(points=128, normals=False, train_k=16, point_norm=False),
    "fourier": dict(points=128, normals=False, train_k=16, fourier=4),
    "wide": dict(points=128, normals=False, train_k=16, width=256, hidden=512),
    "offset": dict(points=128, normals=False, train_k=16, offset=True),
    "normals_offset": dict(points=128, normals=True, train_k=16, offset=True),
}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", default="rfmpose/assets/default_model.ckpt",
                        help="the frozen flow (the bundled model's is v4's; its own scorer is not used)")
    parser.add_argument("--train-root", default=None, help="world of the training candidates (default: the default)")
    parser.add_argument("--cache", default="outputs/scorer_inputs_cache.pt")
    parser.add_argument("--passes", type=int, default=4)
    parser.add_argument("--val-root", default="data_cache/synth/val_seed1")
    parser.add_argument("--variants", default="base,p512,normals,normals_p512")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--steps", type=int, default=1200)
    parser.add_argument("--save-dir", default="outputs/scorer_inputs_nets")
    parser.add_argument("--ensemble", action="store_true", help="also rank by the mean score of the seeds' nets")
    parser.add_argument("--diagnose", action="store_true", help="also rank each part by the truth (clean)")
    parser.add_argument("--ratio-grid", default="", help="e.g. 0.2,0.3,0.5: also every (ρ_rot, ρ_trans) pair")
    args = parser.parse_args(argv)
    fm, _ = load_pose_model(args.ckpt)
    fm.eval()
    if os.path.exists(args.cache):
        cache = torch.load(args.cache)
    else:
        cache = build_cache(fm, args.cache, args.passes, args.val_root, args.train_root)
    rows = [r for v in cache["val"].values() for r in v]
    results = {}
    print("variant | seed | " + " | ".join(c for c in CATEGORIES) + " | mean (clean) | mean (detector)")
    for name in args.variants.split(","):
        v = VARIANTS[name]
        if v["normals"]:
            with_normals(cache["train"]), with_normals(rows)
        clean = [x for k, vv in cache["val"].items() if k[0] == 0 for x in vv]
        noisy = [x for k, vv in cache["val"].items() if k[0] == 1 for x in vv]
        nets = []
        for seed in (int(s) for s in args.seeds.split(",")):
            start = time.time()
            path = os.path.join(args.save_dir, f"{name}_{args.steps}_s{seed}.pt")
            if os.path.exists(path):
                net = make(v)
                net.load_state_dict(torch.load(path))
                net.eval()
            else:
                net = fit(v, cache["train"], args.steps, seed)
                os.makedirs(args.save_dir, exist_ok=True)
                torch.save(net.state_dict(), path)
            nets.append(net)
            a, b = evaluate(net, clean), evaluate(net, noisy)
            results[(name, seed)] = (a, b)
            print(f"{name} | {seed} | " + " | ".join(f"{x:.1f}" for x in a[:-1]) + f" | {a[-1]:.1f} | {b[-1]:.1f}"
                  f"  ({time.time() - start:.0f}s)", flush=True)
            if args.diagnose:
                diagnose(name, seed, net, clean)
            if args.ratio_grid:
                grid = [float(x) for x in args.ratio_grid.split(",")]
                for pair in ((a_, b_) for a_ in grid for b_ in grid):
                    a, b = evaluate(net, clean, ratios=pair), evaluate(net, noisy, ratios=pair)
                    print(f"{name} rho_rot {pair[0]:g} rho_trans {pair[1]:g} | {seed} | "
                          + " | ".join(f"{x:.1f}" for x in a[:-1]) + f" | {a[-1]:.1f} | {b[-1]:.1f}", flush=True)
        if args.ensemble and len(nets) > 1:
            net = Ensemble(nets)
            a, b = evaluate(net, clean), evaluate(net, noisy)
            results[(name, "ensemble")] = (a, b)
            print(f"{name} | mean of {len(nets)} | " + " | ".join(f"{x:.1f}" for x in a[:-1])
                  + f" | {a[-1]:.1f} | {b[-1]:.1f}", flush=True)
            if args.diagnose:
                diagnose(name, "mean", net, clean)
    return results


if __name__ == "__main__":
    main()
