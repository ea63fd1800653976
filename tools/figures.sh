#!/usr/bin/env bash
# Rebuild every figure of docs/ from trained checkpoints, in one command:
#   bash tools/figures.sh RUN_FM/checkpoints/last.ckpt RUN_PPO/checkpoints/last.ckpt [TRACK_RUN/track.jsonl]
# (the default synthetic world must exist: `rfmpose data synth`).
set -euo pipefail
cd "$(dirname "$0")/.."
FM=${1:?usage: bash tools/figures.sh FM.ckpt PPO.ckpt [track.jsonl]}
PPO=${2:?usage: bash tools/figures.sh FM.ckpt PPO.ckpt [track.jsonl]}
python tools/plot_scenes.py --out docs/figures/synth_scenes.png
python tools/plot_scenes.py --ckpt "$FM" --split test --out docs/figures/predictions.png
python tools/make_figures.py --fm "$FM" --ppo "$PPO"
if [ -n "${3:-}" ]; then
  python tools/plot_drift.py "$3" --by category --out docs/figures/tracking_drift_scene_1.png
fi
