#!/usr/bin/env bash
# Stage 2's positive control (docs: experiments/findings/ppo.md, "Positive control").
#
# For each training seed: a dispersed flow (the bundled recipe stopped after EPOCHS epochs on
# the default synthetic world), then from that same checkpoint
#   P: the default stage 2 (stage=ppo, 44 updates), timed;
#   C: stage 1 continued for the same wall time (the bundled recipe at 3e-4, trainer.max_time).
# Each of A (the dispersed flow), P and C is evaluated on the test split with the pipeline users
# get (`rfmpose eval` defaults) and with the mean of all K candidates (ranker=none
# aggregator=mean, the paper's "+ mean" rows); evaluation seed = training seed.
#
#   bash experiments/probes/positive_control.sh OUT_DIR [SEEDS] [EPOCHS]
set -euo pipefail
out=${1:?usage: positive_control.sh OUT_DIR [SEEDS] [EPOCHS]}
seeds=${2:-"0 1 2"}
epochs=${3:-6}
mkdir -p "$out"
common="torch_threads=1 data.root=data_cache/synth/default"
for s in $seeds; do
  a="$out/A_s$s"; p="$out/P_s$s"; c="$out/C_s$s"
  [ -f "$a/checkpoints/last.ckpt" ] || rfmpose fit stage=fm experiment=bundled seed=$s $common \
      trainer.max_epochs=$epochs trainer.check_val_every_n_epoch=$epochs run_dir="$a" > "$a.log" 2>&1
  if [ ! -f "$p/checkpoints/last.ckpt" ]; then
    t0=$(date +%s)
    rfmpose fit stage=ppo init_from="$a/checkpoints/last.ckpt" seed=$s $common run_dir="$p" > "$p.log" 2>&1
    echo $(( $(date +%s) - t0 )) > "$p.seconds"
  fi
  secs=$(cat "$p.seconds")
  hms=$(printf '00:%02d:%02d:%02d' $((secs / 3600)) $((secs % 3600 / 60)) $((secs % 60)))
  [ -f "$c/checkpoints/last.ckpt" ] || rfmpose fit stage=fm experiment=bundled seed=$s $common \
      init_from="$a/checkpoints/last.ckpt" optim.lr=3e-4 trainer.max_epochs=1000 \
      +trainer.max_time=$hms trainer.check_val_every_n_epoch=1000 run_dir="$c" > "$c.log" 2>&1
  for m in A P C; do
    ck="$out/${m}_s$s/checkpoints/last.ckpt"
    [ -f "$out/eval_${m}_s$s/metrics.json" ] || rfmpose eval ckpt="$ck" seed=$s $common \
        run_dir="$out/eval_${m}_s$s" > "$out/eval_${m}_s$s.log" 2>&1
    [ -f "$out/evalmean_${m}_s$s/metrics.json" ] || rfmpose eval ckpt="$ck" seed=$s $common \
        ranker=none aggregator=mean run_dir="$out/evalmean_${m}_s$s" > "$out/evalmean_${m}_s$s.log" 2>&1
  done
done
echo done > "$out/DONE"
