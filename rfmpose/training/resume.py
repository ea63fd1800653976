"""Exact resumption of a killed ``rfmpose fit`` (either stage, one process).

A fit resumed with ``stage.resume=RUN/checkpoints/last.ckpt`` continues to the same weights as
an uninterrupted run with the same seed, because everything random is either in the checkpoint
or a function of it:

* :class:`ResumableTraining` writes ``last.ckpt`` atomically (:class:`AtomicCheckpointIO`)
  every ``every_n_batches`` training batches (a SIGKILL loses at most that many), at every
  epoch end and at the end, and stores the torch, numpy and Python RNG states in it; they are
  restored when training restarts, after Lightning's own restore.
* :class:`ResumableDataLoader` shuffles each epoch with a permutation seeded by
  ``(seed, epoch)`` and has its own torch generator, so neither the order nor the creation of
  an iterator touches the global RNG; it reports how many batches of the epoch it has handed
  out, Lightning stores that in the checkpoint (its stateful-loader interface) and the resumed
  loader skips those batches. With a sized loader Lightning fetches no batch ahead, so the
  count is exactly the number of finished training steps.
* A periodic save that falls on a batch followed by validation (or ending the epoch) waits
  until after it, so that Lightning does not skip that validation on resume.

Limits: exactness needs ``num_workers=0`` (the synthetic default; worker processes draw their
own random numbers for point sampling and augmentation, and restart fresh on resume); a run
stopped by ``max_steps`` in the middle of an epoch is resumed by Lightning as if the epoch had
ended. Under DDP, Lightning wraps the sampler in a distributed one and the skip is not applied:
the resumed epoch trains the remaining batches of a fresh pass over that epoch's order (weights,
optimisers, schedule and counters are still restored).
"""

from __future__ import annotations

import os
import random
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.plugins.io import TorchCheckpointIO
from torch.utils.data import DataLoader, Sampler

from rfmpose.fileio import torch_save


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint I/O, saving with :func:`rfmpose.fileio.torch_save`.

    Lightning's own save stages the bytes in the system temp folder, where a killed save
    leaves them; this one writes in the checkpoint's folder, into a file that vanishes if the
    save is killed (see :mod:`rfmpose.fileio`). Loading is Lightning's, as data only
    (``weights_only=True``, as everywhere in rfmpose); remote paths (``s3://...``) and
    ``storage_options`` are left to Lightning too.
    """

    def load_checkpoint(self, path: Any, map_location: Any = None, weights_only: bool | None = None) -> dict[str, Any]:
        """Lightning's load, never with the full unpickler (a resumed file cannot run code)."""
        if map_location is None:
            return super().load_checkpoint(path, weights_only=True)
        return super().load_checkpoint(path, map_location=map_location, weights_only=True)

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any = None) -> None:
        """Write ``checkpoint`` to the local ``path`` atomically."""
        if storage_options is not None or "://" in str(path):
            return super().save_checkpoint(checkpoint, path, storage_options)
        torch_save(checkpoint, path)
        return None


def save_checkpoint_atomically(trainer: Any, path: str | os.PathLike, weights_only: bool = False) -> None:
    """``trainer.save_checkpoint(path)``: the previous ``path`` stays until the new one is complete.

    Saves through :class:`AtomicCheckpointIO`, which replaces Lightning's default I/O if the
    trainer still has it. Call it on every rank: rank 0 writes, the others wait for it.
    A trainer with some other checkpoint I/O saves to ``path.tmp``, renamed onto ``path``.
    """
    strategy = getattr(trainer, "strategy", None)
    if strategy is not None and type(strategy.checkpoint_io) is TorchCheckpointIO:
        strategy.checkpoint_io = AtomicCheckpointIO()
    if strategy is not None and isinstance(strategy.checkpoint_io, AtomicCheckpointIO):
        trainer.save_checkpoint(str(path), weights_only)
        return
    path = str(path)
    tmp = f"{path}.tmp"
    try:
        trainer.save_checkpoint(tmp, weights_only)
        if trainer.is_global_zero and os.path.exists(tmp):
            os.replace(tmp, path)
    finally:
        if trainer.is_global_zero and os.path.exists(tmp):
            os.unlink(tmp)


def capture_rng() -> dict[str, Any]:
    """The torch (CPU and CUDA), numpy and Python RNG states, as tensors and plain Python
    values (so checkpoints holding them still load with ``weights_only=True``)."""
    _, key, pos, has_gauss, gauss = np.random.get_state(legacy=True)
    version, py_state, py_gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"key": torch.from_numpy(np.asarray(key, np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "gauss": float(gauss)},
        "python": {"version": int(version), "state": torch.tensor(py_state, dtype=torch.int64),
                   "gauss": py_gauss},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any]) -> None:
    """Set the RNG states of :func:`capture_rng`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    p = state["python"]
    random.setstate((p["version"], tuple(int(v) for v in p["state"].tolist()), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


class ResumableTraining(Callback):
    """Owns ``last.ckpt``: saved atomically every ``every_n_batches`` training batches, at the end
    of every epoch and when training ends; every checkpoint carries the RNG states.

    (Lightning's ``ModelCheckpoint(save_last=True)`` writes ``last.ckpt`` only when it also
    writes a top-k file, so its ``last.ckpt`` can be older than the run's final weights.)

    Args:
        ckpt_dir: Folder of ``last.ckpt``.
        every_n_batches: Save after every this many training batches (0: only at epoch ends).
    """

    def __init__(self, ckpt_dir: str | os.PathLike, every_n_batches: int = 0) -> None:
        self.ckpt_dir, self.every_n_batches = Path(ckpt_dir), int(every_n_batches)
        self._rng_to_restore: dict[str, Any] | None = None
        self._saved_at: int | None = None
        self._pending = False

    @property
    def last_path(self) -> Path:
        """``ckpt_dir/last.ckpt``."""
        return self.ckpt_dir / "last.ckpt"

    def save(self, trainer: Any, force: bool = False) -> None:
        """Write ``last.ckpt`` now (unless already written at this batch and ``force`` is off)."""
        done = int(trainer.fit_loop.epoch_loop.batch_progress.total.processed)
        if trainer.sanity_checking or (self._saved_at == done and not force):
            return
        if trainer.is_global_zero:
            self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        save_checkpoint_atomically(trainer, self.last_path)
        trainer.strategy.barrier("rfmpose_last_checkpoint")
        self._saved_at = done

    @staticmethod
    def _validation_or_epoch_end_follows(trainer: Any) -> bool:
        """Whether this training batch is followed by a validation run or ends the epoch.

        A checkpoint saved at such a batch end would be restored as "before that validation"
        and Lightning would skip the validation on resume, so those saves wait for
        :meth:`on_validation_end` / :meth:`on_train_epoch_end` instead.
        """
        loop = trainer.fit_loop.epoch_loop
        if loop.batch_progress.is_last_batch:
            return True
        try:  # Lightning's own decision, made again after this hook
            return bool(loop._should_check_val_fx(trainer.fit_loop._data_fetcher))
        except Exception:  # pragma: no cover (a Lightning without this private helper)
            return False

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        """Save every ``every_n_batches`` batches (after the validation, if one follows)."""
        if self.every_n_batches > 0 and (batch_idx + 1) % self.every_n_batches == 0:
            if self._validation_or_epoch_end_follows(trainer):
                self._pending = True
            else:
                self.save(trainer)

    def on_validation_end(self, trainer, pl_module) -> None:
        """Save a periodic checkpoint that waited for this mid-epoch validation."""
        if self._pending and not trainer.sanity_checking and not trainer.fit_loop.epoch_loop.batch_progress.is_last_batch:
            self._pending = False
            self.save(trainer, force=True)

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        """Save at the end of every epoch (after its validation)."""
        self._pending = False
        self.save(trainer, force=True)

    def on_train_end(self, trainer, pl_module) -> None:
        """Save the final state (a run stopped by ``max_steps`` mid-epoch ends here)."""
        self.save(trainer)

    def state_dict(self) -> dict[str, Any]:
        """The RNG states at the time of the save."""
        return {"rng": capture_rng()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Keep the saved RNG states until training restarts."""
        self._rng_to_restore = state_dict.get("rng")

    def on_train_start(self, trainer, pl_module) -> None:
        """Restore the saved RNG states (after Lightning's restore and sanity check)."""
        if self._rng_to_restore is not None:
            restore_rng(self._rng_to_restore)
            self._rng_to_restore = None


class EpochShuffleSampler(Sampler[int]):
    """A permutation per epoch from ``numpy.random.default_rng([*seed, epoch])``, optionally
    starting ``skip`` samples in (set by :class:`ResumableDataLoader` on resume).

    Args:
        num_samples: Dataset length.
        seed: An int or a tuple of ints.
    """

    def __init__(self, num_samples: int, seed: int | tuple[int, ...] = 0) -> None:
        self.num_samples = int(num_samples)
        self.seed = tuple(int(s) for s in (seed if isinstance(seed, (tuple, list)) else (seed,)))
        self.epoch, self.skip, self._skip_epoch = 0, 0, None

    def set_epoch(self, epoch: int) -> None:
        """Called by Lightning before each epoch."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.num_samples

    def __iter__(self) -> Iterator[int]:
        perm = np.random.default_rng([*self.seed, self.epoch]).permutation(self.num_samples)
        start = self.skip if self._skip_epoch == self.epoch else 0
        self.skip, self._skip_epoch = 0, None
        return iter(perm[start:].tolist())


class ResumableDataLoader(DataLoader):
    """A training DataLoader whose position in the epoch is saved and restored by Lightning.

    Build it with ``sampler=EpochShuffleSampler(...)`` (or no shuffling at all).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._batches, self._start = 0, 0

    def __iter__(self):
        it = super().__iter__()
        self._batches, self._start = self._start, 0
        return _Counting(it, self)

    def state_dict(self) -> dict[str, Any]:
        """``{"epoch", "batches"}``: batches of the current epoch handed out so far."""
        return {"epoch": int(getattr(self.sampler, "epoch", 0)), "batches": int(self._batches)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Skip the first ``batches`` batches of epoch ``epoch`` on the next iteration."""
        sampler = self.sampler
        if not isinstance(sampler, EpochShuffleSampler) or self.batch_size is None:
            return
        batches, epoch = int(state.get("batches", 0)), int(state.get("epoch", 0))
        if batches >= len(self):  # saved at the end of an epoch: the next one starts afresh
            sampler.epoch, sampler.skip, sampler._skip_epoch, self._start = epoch + 1, 0, None, 0
            return
        sampler.skip, sampler._skip_epoch = batches * int(self.batch_size), epoch
        sampler.epoch = epoch
        self._start = batches


class _Counting:
    """An iterator that counts the batches it yields into its loader."""

    def __init__(self, it: Any, loader: ResumableDataLoader) -> None:
        self._it, self._loader = it, loader

    def __iter__(self):
        return self

    def __next__(self):
        batch = next(self._it)
        self._loader._batches += 1
        return batch

    def __len__(self) -> int:
        return len(self._it)
