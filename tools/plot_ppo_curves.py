"""Training curves of a PPO run: mean reward per head and validation 5°2cm over PPO updates.

    python tools/plot_ppo_curves.py RUN [--out ppo_curves.png]

Reads ``RUN/csv/metrics.csv`` written by ``rfmpose fit stage=ppo`` and draws two panels: the
rollouts' mean reward per step for the rotation and the translation head (and the final step's
reward, dashed) against ``train/update``; validation ``val/5deg2cm`` (and 10°5cm) against
``val/update`` (the stage validates ``trainer.val_check_interval`` of the way through, 4 times
per epoch by default). Writes a PNG (matplotlib, Agg backend) and prints its path.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

TRAIN_KEYS = ("train/reward_rot", "train/reward_trans", "train/final_reward_rot", "train/final_reward_trans")
VAL_KEYS = ("val/5deg2cm", "val/10deg5cm")


def read_curves(run: str | Path) -> dict[str, tuple[list[float], list[float]]]:
    """``{key: (updates, values)}`` for the reward and validation keys present in the run's CSV.

    Raises:
        SystemExit: If the CSV is missing or holds no PPO curves.
    """
    path = Path(run) / "csv" / "metrics.csv"
    if not path.is_file():
        raise SystemExit(f"plot_ppo_curves: {path} not found; expected the folder of an `rfmpose fit stage=ppo` run")
    rows = list(csv.DictReader(path.open(encoding="utf-8")))
    curves: dict[str, tuple[list[float], list[float]]] = {}
    for keys, x_key in ((TRAIN_KEYS, "train/update"), (VAL_KEYS, "val/update")):
        for key in keys:
            pts = [(float(r[x_key]), float(r[key])) for r in rows if r.get(key) and r.get(x_key)]
            if pts:
                curves[key] = ([p[0] for p in pts], [p[1] for p in pts])
    if "train/reward_rot" not in curves:
        raise SystemExit(f"plot_ppo_curves: {path} has no train/reward_rot with train/update; is it a PPO run?")
    return curves


def plot(curves: dict[str, tuple[list[float], list[float]]], out: str | Path, title: str = "") -> Path:
    """Draw the two panels into ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_v) = plt.subplots(1, 2, figsize=(10, 3.6))
    styles = {"train/reward_rot": ("C0", "-", "rotation (mean over steps)"),
              "train/reward_trans": ("C1", "-", "translation (mean over steps)"),
              "train/final_reward_rot": ("C0", "--", "rotation (last step)"),
              "train/final_reward_trans": ("C1", "--", "translation (last step)")}
    for key, (color, ls, label) in styles.items():
        if key in curves:
            ax_r.plot(*curves[key], color=color, ls=ls, lw=1.2, label=label)
    ax_r.set_xlabel("PPO update")
    ax_r.set_ylabel("reward per step")
    ax_r.legend(fontsize=7)
    ax_r.set_title("rollout rewards")
    for key, color in (("val/5deg2cm", "C2"), ("val/10deg5cm", "C3")):
        if key in curves:
            x, y = curves[key]
            ax_v.plot(x, [100 * v for v in y], "o-", color=color, label=key.split("/")[1])
    ax_v.set_xlabel("PPO update")
    ax_v.set_ylabel("accuracy (%)")
    ax_v.set_title("validation (value ranking + Markley)")
    ax_v.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="folder of a `rfmpose fit stage=ppo` run")
    ap.add_argument("--out", default="ppo_curves.png")
    ap.add_argument("--title", default="")
    args = ap.parse_args(argv)
    print(plot(read_curves(args.run), args.out, args.title))
    return 0


if __name__ == "__main__":
    sys.exit(main())
