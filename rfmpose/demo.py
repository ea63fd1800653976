"""The quick start's main job (``python -m rfmpose.demo``, run by ``tools/demo.sh``).

Trains the bundled model's recipe, shortened, on the default synthetic world (generated on first
use) and evaluates it beside the bundled model and the centroid baseline:

1. ``rfmpose fit stage=fm experiment=bundled``: the flow (PCN encoder, cosine schedule),
   :data:`FLOW_EPOCHS` epochs instead of the recipe's 40;
2. ``rfmpose fit stage=scorer init_from=<1>``: the candidate scorer, :data:`SCORER_EPOCHS`
   epochs instead of 14;
3. ``rfmpose eval`` on the test split of the centroid baseline, the flow of step 1 alone (ranked
   by the box fit of its size head), the flow with its scorer (the bundled pipeline; candidates
   saved for ``rfmpose view``) and the bundled model (``ckpt=bundled``, trained longer on a
   wider world: docs/results.md);

and ends with the one command that opens the viewer on the demo model's evaluation.

``--ppo`` adds stage 2 (``rfmpose fit stage=ppo init_from=<1>``, which the bundled model does not
use: docs/training.md says what it does and does not gain) and its evaluation, ranked by its
critic. Other arguments are Hydra overrides passed to every step (``debug=fast`` for a
minute-long smoke run, which also drops the demo's epoch counts); ``ppo.*`` overrides go to
the PPO step only, ``scorer.*`` to the scorer step only. Everything goes into one folder,
``outputs/demo/<timestamp>``.
"""

from __future__ import annotations

import json
import os
import sys
from datetime import datetime

from rfmpose.cli import main as cli

#: Epochs of the demo's flow (the bundled recipe trains 40, then 24 more).
FLOW_EPOCHS = 20
#: Epochs of the demo's scorer (the recipe's 14).
SCORER_EPOCHS = 4

#: The table's rows, in order.
LABELS = {"baseline": "baseline: centroid", "fm": "demo flow, box-fit ranking (stage 1)",
          "scorer": "demo flow + scorer (the bundled pipeline)", "ppo": "demo flow + PPO, critic ranking (stage 2)",
          "bundled": "bundled model (ckpt=bundled)"}


def _step(title: str, args: list[str]) -> None:
    print(f"\n=== {title}: rfmpose {' '.join(args)}", flush=True)
    code = cli(args)
    if code != 0:
        raise SystemExit(code)


def _epochs(n: int, overrides: list[str]) -> list[str]:
    """The demo's epoch count, unless the user's overrides set the schedule (``debug=...``)."""
    if any(o.startswith(("debug=", "trainer.max_epochs=")) for o in overrides):
        return []
    return [f"trainer.max_epochs={n}", f"trainer.check_val_every_n_epoch={n}"]


def run(overrides: list[str], root: str | None = None, ppo: bool = False) -> dict[str, str]:
    """Run the demo; returns the paths of its checkpoints, metrics files and the viewed run."""
    root = os.path.abspath(root or os.path.join("outputs", "demo", datetime.now().strftime("%Y-%m-%d_%H-%M-%S")))
    only = {stage: [o for o in overrides if o.lstrip("+~").startswith(f"{stage}.")] for stage in ("ppo", "scorer")}
    common = [o for o in overrides if not any(o in group for group in only.values())]
    ckpts = {name: os.path.join(root, name, "checkpoints", "last.ckpt") for name in ("fm", "scorer", "ppo")}
    total = 4 if ppo else 3
    _step(f"1/{total} the flow (bundled recipe, shortened)",
          ["fit", "stage=fm", "experiment=bundled", f"run_dir={os.path.dirname(os.path.dirname(ckpts['fm']))}",
           *_epochs(FLOW_EPOCHS, common), *common])
    _step(f"2/{total} the candidate scorer",
          ["fit", "stage=scorer", f"init_from={ckpts['fm']}", f"run_dir={os.path.join(root, 'scorer')}",
           *_epochs(SCORER_EPOCHS, common), *common, *only["scorer"]])
    if ppo:
        _step(f"3/{total} PPO refinement (not in the bundled model)",
              ["fit", "stage=ppo", f"init_from={ckpts['fm']}", f"run_dir={os.path.join(root, 'ppo')}",
               *common, *only["ppo"]])
    evaluated = {"baseline": "baseline:centroid", "fm": ckpts["fm"], "scorer": ckpts["scorer"],
                 **({"ppo": ckpts["ppo"]} if ppo else {}), "bundled": "bundled"}
    rows = {}
    for name, ckpt in evaluated.items():
        out = os.path.join(root, f"eval_{name}")
        keep = ["eval.save_candidates=true"] if name == "scorer" else []
        _step(f"{total}/{total} evaluation ({LABELS[name]})", ["eval", f"ckpt={ckpt}", f"run_dir={out}", *common, *keep])
        rows[name] = os.path.join(out, "metrics.json")
    _summary(rows)
    view_dir = os.path.join(root, "eval_scorer")
    print(f"\nEverything is in {root}")
    print(f"See the estimates, their candidates and the failures in your browser:\n  rfmpose view {view_dir}")
    return {**{f"{k}_ckpt": v for k, v in ckpts.items() if k != "ppo" or ppo}, "view": view_dir,
            **{f"metrics_{k}": v for k, v in rows.items()}}


def _summary(metrics_files: dict[str, str]) -> None:
    from rfmpose.metrics.report import format_table

    rows = []
    for name, path in metrics_files.items():
        with open(path, encoding="utf-8") as fh:
            rows.append((LABELS[name], json.load(fh)["accuracy"]["mean"]))
    print("\n" + format_table(rows, title="Test accuracy on the synthetic world (%)"))


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``python -m rfmpose.demo [--ppo] [overrides...]``."""
    args = list(sys.argv[1:] if argv is None else argv)
    ppo = "--ppo" in args
    run([a for a in args if a != "--ppo"], ppo=ppo)
    return 0


if __name__ == "__main__":
    sys.exit(main())
