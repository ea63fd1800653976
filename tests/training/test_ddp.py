"""``trainer=ddp_sim`` (two CPU processes over gloo) runs both stages through the CLI: the Hydra
subcommand survives Lightning's re-launch of the child process, one run folder is written, and
both ranks end with identical weights (PPO averages its gradients over the ranks itself)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
import torch

# `rfmpose ARGS` plus a callback that writes each rank's final weights to rank<R>.pt.
SCRIPT = textwrap.dedent("""
    import os, sys
    import lightning as L
    import torch
    from lightning.pytorch.callbacks import Callback

    class DumpWeights(Callback):
        def on_train_end(self, trainer, pl_module):
            state = {k: v.detach().cpu() for k, v in pl_module.state_dict().items()}
            torch.save(state, os.path.join(os.environ["DUMP_DIR"], f"rank{trainer.global_rank}.pt"))

    init = L.Trainer.__init__
    def patched(self, *args, callbacks=None, **kwargs):
        init(self, *args, callbacks=[*(callbacks or []), DumpWeights()], **kwargs)
    L.Trainer.__init__ = patched

    from rfmpose.cli import main
    sys.exit(main(sys.argv[1:]))
""")

COMMON = ["debug=fast", "trainer=ddp_sim", "trainer.limit_train_batches=3",
          "encoder.widths=[16,32]", "torch_threads=1"]


def _fit(tmp_path, name, args):
    script = tmp_path / "fit_and_dump.py"
    script.write_text(SCRIPT)
    dump = tmp_path / f"{name}_weights"
    dump.mkdir()
    run = tmp_path / name
    env = {**os.environ, "DUMP_DIR": str(dump)}
    proc = subprocess.run([sys.executable, str(script), "fit", *args, f"run_dir={run}"],
                          env=env, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ranks = [torch.load(dump / f"rank{r}.pt", weights_only=True) for r in (0, 1)]
    for key in ranks[0]:
        assert torch.equal(ranks[0][key], ranks[1][key]), f"ranks differ in {key}"
    assert (run / "checkpoints" / "last.ckpt").is_file() and (run / "config.yaml").is_file()
    assert not (tmp_path / "outputs").exists()  # the child used the parent's run folder
    return run / "checkpoints" / "last.ckpt", ranks[0]


@pytest.mark.e2e
@pytest.mark.skipif(not torch.distributed.is_available(), reason="no torch.distributed")
def test_ddp_sim_runs_both_stages_with_ranks_in_sync(tiny_world, tmp_path):
    fm_ckpt, fm_weights = _fit(tmp_path, "fm", ["stage=fm", *COMMON])
    ppo_ckpt, ppo_weights = _fit(tmp_path, "ppo", ["stage=ppo", f"init_from={fm_ckpt}", *COMMON,
                                                   "ppo.critic_warmup_updates=1",
                                                   "ppo.rollouts_per_object=2", "ppo.minibatch_size=16"])
    # PPO trained its policy (the velocity net moved away from the stage-1 EMA weights) ...
    moved = [k for k in ppo_weights if k.startswith("net.velocity.")
             and not torch.equal(ppo_weights[k], fm_weights["ema_" + k])]
    assert moved
    # ... and its checkpoint is a loadable stage-2 checkpoint.
    assert torch.load(ppo_ckpt, weights_only=True)["rfmpose"]["stage"] == "ppo"
