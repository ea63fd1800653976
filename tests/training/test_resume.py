"""A fit killed with SIGKILL mid-epoch resumes from ``last.ckpt`` to exactly the weights of an
uninterrupted run (both stages, one CPU process, same seed)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import pytest
import torch

from rfmpose.cli import main

# Runs `rfmpose ARGS` with a callback that SIGKILLs the process after training batch
# KILL_BATCH (within-epoch index) of epoch KILL_EPOCH.
KILLER = textwrap.dedent("""
    import os, signal, sys
    import lightning as L
    from lightning.pytorch.callbacks import Callback

    epoch, batch = int(os.environ["KILL_EPOCH"]), int(os.environ["KILL_BATCH"])

    class Kill(Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, b, batch_idx):
            if trainer.current_epoch == epoch and batch_idx == batch:
                os.kill(os.getpid(), signal.SIGKILL)

    init = L.Trainer.__init__
    def patched(self, *args, callbacks=None, **kwargs):
        init(self, *args, callbacks=[*(callbacks or []), Kill()], **kwargs)
    L.Trainer.__init__ = patched

    from rfmpose.cli import main
    sys.exit(main(sys.argv[1:]))
""")

COMMON = ["debug=fast", "trainer.max_epochs=2", "trainer.limit_train_batches=5",
          "stage.save_every_n_batches=2", "encoder.widths=[16,32]", "torch_threads=1"]


def _val_rows(run):
    """The (step, val/loss) rows of a run's CSV, without repeats (the resumed run appends to
    the killed run's file, so rows logged after the last checkpoint appear twice)."""
    import csv

    rows = csv.DictReader((run / "csv" / "metrics.csv").open())
    return sorted({(r["step"], r["val/loss"]) for r in rows if r.get("val/loss")})


def _state(path):
    return torch.load(path, map_location="cpu", weights_only=True)


def _assert_same_weights(a, b):
    sa, sb = _state(a)["state_dict"], _state(b)["state_dict"]
    assert sa.keys() == sb.keys()
    for key in sa:
        if sa[key].is_floating_point():
            assert torch.equal(sa[key], sb[key]), key
        else:
            assert torch.equal(sa[key], sb[key]), key


def _kill_then_resume(tmp_path, name, args, kill_batch=2, saved_epoch=1):
    run = tmp_path / name
    env = {**os.environ, "KILL_EPOCH": "1", "KILL_BATCH": str(kill_batch)}
    proc = subprocess.run([sys.executable, "-c", KILLER, "fit", *args, f"run_dir={run}"],
                          env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    last = run / "checkpoints" / "last.ckpt"
    # kill_batch=2: saved after batch index 1 of epoch 1 (7 batches in), batch 2 lost with the
    # kill; kill_batch=0: saved at the end of epoch 0, batch 0 of epoch 1 lost.
    killed = _state(last)
    assert killed["epoch"] == saved_epoch
    assert not list((run / "checkpoints").glob("*.tmp"))
    assert main(["fit", *args, f"run_dir={run}", f"stage.resume={last}"]) == 0
    return last


@pytest.mark.e2e
def test_killed_fm_and_ppo_fits_resume_to_the_uninterrupted_result(tiny_world, tmp_path):
    fm_args = ["stage=fm", *COMMON]
    assert main(["fit", *fm_args, f"run_dir={tmp_path / 'fm_ref'}"]) == 0
    fm_ref = tmp_path / "fm_ref" / "checkpoints" / "last.ckpt"
    fm_resumed = _kill_then_resume(tmp_path, "fm_killed", fm_args)
    _assert_same_weights(fm_ref, fm_resumed)
    assert _state(fm_ref)["global_step"] == _state(fm_resumed)["global_step"] == 10
    assert not list((tmp_path / "fm_killed" / "checkpoints").glob("last-v*.ckpt"))

    # Killed right after an end-of-epoch checkpoint.
    _assert_same_weights(fm_ref, _kill_then_resume(tmp_path, "fm_killed_at_0", fm_args, kill_batch=0, saved_epoch=0))

    # Validation in the middle of the epoch, on the batches where the periodic saves fall
    # (after batch indices 1 and 3 of 5): the saves wait for the validation, which the
    # resumed run must not skip.
    val_args = [*fm_args, "trainer.val_check_interval=0.4"]
    assert main(["fit", *val_args, f"run_dir={tmp_path / 'fm_val_ref'}"]) == 0
    val_ref = tmp_path / "fm_val_ref" / "checkpoints" / "last.ckpt"
    val_resumed = _kill_then_resume(tmp_path, "fm_val_killed", val_args)
    _assert_same_weights(val_ref, val_resumed)
    # every validation ran once, with the same result, and the CSV kept the rows from before the kill
    ref_rows = _val_rows(tmp_path / "fm_val_ref")
    assert len(ref_rows) == 4 and ref_rows == _val_rows(tmp_path / "fm_val_killed")

    ppo_args = ["stage=ppo", f"init_from={fm_ref}", *COMMON, "ppo.critic_warmup_updates=2",
                "ppo.rollouts_per_object=2", "ppo.minibatch_size=16"]
    assert main(["fit", *ppo_args, f"run_dir={tmp_path / 'ppo_ref'}"]) == 0
    ppo_ref = tmp_path / "ppo_ref" / "checkpoints" / "last.ckpt"
    ppo_resumed = _kill_then_resume(tmp_path, "ppo_killed", ppo_args)
    _assert_same_weights(ppo_ref, ppo_resumed)
    assert int(_state(ppo_resumed)["state_dict"]["updates"]) == 10


def test_an_interrupted_checkpoint_save_leaves_the_previous_file_intact(tmp_path):
    from rfmpose.training.resume import save_checkpoint_atomically

    class Trainer:
        is_global_zero = True

        def save_checkpoint(self, path, weights_only=False):
            with open(path, "wb") as fh:
                fh.write(b"half a checkpo")
            raise KeyboardInterrupt  # killed in the middle of the write

    last = tmp_path / "last.ckpt"
    last.write_bytes(b"the good checkpoint")
    try:
        save_checkpoint_atomically(Trainer(), last)
    except KeyboardInterrupt:
        pass
    assert last.read_bytes() == b"the good checkpoint"
    assert [p.name for p in tmp_path.iterdir()] == ["last.ckpt"]
