"""The quick start's main job (``python -m rfmpose.demo``, run by ``tools/demo.sh``).

Trains RFM-Pose on the default synthetic world (generated on first use) and evaluates it:

1. ``rfmpose fit stage=fm``: flow-matching pretraining;
2. ``rfmpose fit stage=ppo init_from=<1>``: PPO refinement with the two-headed critic;
3. ``rfmpose eval`` of the centroid baseline and of both checkpoints on the test split (the
   stage-2 one with its candidates saved, for ``rfmpose view``),

and ends with the one command that opens the viewer on the stage-2 evaluation.

Extra arguments are Hydra overrides passed to every step (e.g. ``debug=fast`` for a
seconds-long smoke run); ``ppo.*`` overrides go to the PPO step only. Everything goes into one folder, ``outputs/demo/<timestamp>``.
"""

from __future__ import annotations

import json
import os
import sys
from datetime import datetime

from rfmpose.cli import main as cli


def _step(title: str, args: list[str]) -> None:
    print(f"\n=== {title}: rfmpose {' '.join(args)}", flush=True)
    code = cli(args)
    if code != 0:
        raise SystemExit(code)


def run(overrides: list[str], root: str | None = None) -> dict[str, str]:
    """Run the demo; returns the paths of its checkpoints and metrics files."""
    root = root or os.path.join("outputs", "demo", datetime.now().strftime("%Y-%m-%d_%H-%M-%S"))
    root = os.path.abspath(root)
    fm_dir, ppo_dir = os.path.join(root, "fm"), os.path.join(root, "ppo")
    fm_ckpt = os.path.join(fm_dir, "checkpoints", "last.ckpt")
    ppo_ckpt = os.path.join(ppo_dir, "checkpoints", "last.ckpt")
    # ppo.* keys exist only under stage=ppo; everything else applies to every step.
    ppo_only = [o for o in overrides if o.lstrip("+~").startswith("ppo.")]
    common = [o for o in overrides if o not in ppo_only]
    overrides = common
    _step("1/3 flow-matching pretraining", ["fit", "stage=fm", f"run_dir={fm_dir}", *common])
    _step("2/3 PPO refinement",
          ["fit", "stage=ppo", f"init_from={fm_ckpt}", f"run_dir={ppo_dir}", *common, *ppo_only])
    rows = {}
    for name, ckpt in (("baseline", "baseline:centroid"), ("fm", fm_ckpt), ("ppo", ppo_ckpt)):
        out = os.path.join(root, f"eval_{name}")
        keep = ["eval.save_candidates=true"] if name == "ppo" else []
        _step(f"3/3 evaluation ({name})", ["eval", f"ckpt={ckpt}", f"run_dir={out}", *overrides, *keep])
        rows[name] = os.path.join(out, "metrics.json")
    _summary(rows)
    view_dir = os.path.join(root, "eval_ppo")
    print(f"\nEverything is in {root}")
    print(f"See the estimates, their candidates and the failures in your browser:\n  rfmpose view {view_dir}")
    return {"fm_ckpt": fm_ckpt, "ppo_ckpt": ppo_ckpt, "view": view_dir,
            **{f"metrics_{k}": v for k, v in rows.items()}}


def _summary(metrics_files: dict[str, str]) -> None:
    from rfmpose.metrics.report import format_table

    labels = {"baseline": "baseline: centroid", "fm": "RFM-Pose flow (stage 1)", "ppo": "RFM-Pose RL + value (stage 2)"}
    rows = []
    for name, path in metrics_files.items():
        with open(path, encoding="utf-8") as fh:
            rows.append((labels[name], json.load(fh)["accuracy"]["mean"]))
    print("\n" + format_table(rows, title="Test accuracy on the synthetic world (%)"))


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``python -m rfmpose.demo [overrides...]``."""
    run(list(sys.argv[1:] if argv is None else argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
