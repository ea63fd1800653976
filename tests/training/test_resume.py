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


# `rfmpose fit`'s own Trainer (`rfmpose.tasks.fit._trainer`) training a module of 8 MB of
# weights for one epoch; the write of `last.ckpt` at the epoch end stalls after 1 MB, wherever
# it is written (in the checkpoint folder or in the system temp folder).
STALLED_FIT = """
import os, pathlib, tempfile
import lightning as L
import torch
from omegaconf import OmegaConf
from rfmpose.tasks.fit import _trainer

class Big(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(2_000_000))
    def training_step(self, batch, batch_idx):
        return (self.w[:10] * batch).sum()
    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)
    def train_dataloader(self):
        return torch.utils.data.DataLoader(torch.ones(2, 10), batch_size=1)

cfg = OmegaConf.create({"trainer": {"accelerator": "cpu", "devices": 1, "max_epochs": 1, "enable_progress_bar": False,
                                    "enable_model_summary": False, "num_sanity_val_steps": 0},
                        "stage": {"save_every_n_batches": 0}})
stalled_writes.install(os.path.join(RUN, "checkpoints"), tempfile.gettempdir())
trainer, _ = _trainer(cfg, pathlib.Path(RUN), False)
trainer.fit(Big())
"""


def test_a_killed_checkpoint_save_leaves_nothing_in_the_checkpoint_or_temp_folder(tmp_path):
    import stalled_writes

    run, system_tmp = tmp_path / "run", tmp_path / "system_tmp"
    system_tmp.mkdir()
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.ckpt").write_bytes(b"the previous checkpoint")
    env = {**os.environ, "TMPDIR": str(system_tmp)}
    stalled_writes.kill_when_stalled(f"RUN = {str(run)!r}\n{STALLED_FIT}", env=env)
    assert os.listdir(run / "checkpoints") == ["last.ckpt"]
    assert (run / "checkpoints" / "last.ckpt").read_bytes() == b"the previous checkpoint"
    assert os.listdir(system_tmp) == []


def _tiny_module():
    import lightning as L

    class Tiny(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(10))

        def training_step(self, batch, batch_idx):
            return (self.w * batch).sum()

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

        def train_dataloader(self):
            return torch.utils.data.DataLoader(torch.ones(2, 10), batch_size=1)

    return Tiny()


def test_fit_trainers_save_and_resume_through_the_atomic_checkpoint_io(tmp_path, monkeypatch):
    from lightning.pytorch.plugins.io import TorchCheckpointIO
    from omegaconf import OmegaConf

    from rfmpose.tasks.fit import _trainer
    from rfmpose.training.resume import AtomicCheckpointIO

    loaded = []
    monkeypatch.setattr(AtomicCheckpointIO, "load_checkpoint",
                        lambda self, path, **kw: loaded.append(path) or TorchCheckpointIO.load_checkpoint(self, path, **kw))

    def fit(epochs, resume=None, **trainer):
        cfg = OmegaConf.create({"trainer": {"accelerator": "cpu", "devices": 1, "max_epochs": epochs,
                                            "enable_progress_bar": False, "enable_model_summary": False, **trainer},
                                "stage": {"save_every_n_batches": 0}})
        tr, _ = _trainer(cfg, tmp_path, resume is not None)
        assert type(tr.strategy.checkpoint_io) is AtomicCheckpointIO
        if epochs:
            tr.fit(_tiny_module(), ckpt_path=resume)
        return tr

    fit(0, devices=2, strategy="ddp")  # the DDP strategy gets it too (not run here)
    last = tmp_path / "checkpoints" / "last.ckpt"
    fit(1)
    assert torch.load(last, weights_only=True)["global_step"] == 2
    assert fit(2, resume=str(last)).global_step == 4 and [str(p) for p in loaded] == [str(last)]
    assert sorted(os.listdir(last.parent)) == ["last.ckpt"]


def test_a_trainer_with_lightnings_default_io_is_switched_to_the_atomic_one(tmp_path):
    import lightning as L

    from rfmpose.training.resume import AtomicCheckpointIO, ResumableTraining

    trainer = L.Trainer(max_epochs=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, callbacks=[ResumableTraining(tmp_path)])
    trainer.fit(_tiny_module())
    assert type(trainer.strategy.checkpoint_io) is AtomicCheckpointIO
    assert torch.load(tmp_path / "last.ckpt", weights_only=True)["global_step"] == 2
    assert os.listdir(tmp_path) == ["last.ckpt"]
