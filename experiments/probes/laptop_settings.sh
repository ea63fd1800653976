#!/usr/bin/env bash
# Tracker settings on the laptop scene (experiments/findings/laptop_tracking.md).
# Run from the repository root:  bash experiments/probes/laptop_settings.sh [SEEDS...]   (default: 0 1)
# Each run writes outputs/probe_trk/<name>_s<seed>/{track.jsonl,summary.json} (10–30 s each on
# 2 CPU cores); the table: python experiments/probes/laptop_settings_table.py
set -euo pipefail
SEQ=data_cache/synth/default/seq/scene_2
declare -A RUNS=(
  [default]=""
  [detect_init]="track.init=detect"
  [detect_every]="track.init=detect track.reinit_confidence=1.0"
  [reinit03]="track.init=detect track.reinit_confidence=0.3"
  [reinit05]="track.init=detect track.reinit_confidence=0.5"
  [k30]="track.num_candidates=30"
  [t05]="track.start_time=0.5"
  [t085]="track.start_time=0.85"
  [t095]="track.start_time=0.95"
)
SEEDS=${*:-0 1}
for name in default detect_init detect_every reinit03 reinit05 k30 t05 t085 t095; do
  for s in $SEEDS; do
    out=outputs/probe_trk/${name}_s${s}
    [ -f "$out/summary.json" ] && continue
    rfmpose track --seq $SEQ ckpt=bundled seed=$s torch_threads=1 ${RUNS[$name]} run_dir=$out > "$out.log" 2>&1
    echo "$name seed $s done"
  done
done
