"""``rfmpose fit``: train a model.

``stage=fm`` pretrains the flow (:class:`rfmpose.training.fm.FlowMatchingModule`);
``stage=ppo init_from=FM.ckpt`` refines it with PPO (:class:`rfmpose.training.ppo.PPOModule`);
``stage=scorer init_from=CKPT`` fits a candidate scorer to a frozen model's candidates
(:class:`rfmpose.training.scorer.ScorerModule`). Each stage is a registered recipe (registry kind
``recipe``, :class:`rfmpose.training.recipe.Recipe`), so a plugin adds ``stage=NAME`` as it adds an
encoder. The run folder ``cfg.run_dir`` receives
``checkpoints/last.ckpt`` and ``checkpoints/best-*.ckpt`` (best by ``val/5deg2cm``, both
written atomically), CSV logs (``csv/metrics.csv``) and TensorBoard logs (``tb/``).
``stage.resume=PATH`` continues an interrupted run from a checkpoint (weights, EMA, optimiser,
schedule, step counters, RNG states and the position in the epoch), to the same result as an
uninterrupted run: :mod:`rfmpose.training.resume`. ``last.ckpt`` is also written every
``stage.save_every_n_batches`` training batches, so a killed run loses at most that many.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from rfmpose.errors import UserError

def stage_names() -> list[str]:
    """The stages ``rfmpose fit`` can train: the registered recipes (kind ``recipe``), built-in
    and from plugins."""
    from rfmpose.registry import names

    return names("recipe")

#: Validation metric that picks the best checkpoint.
MONITOR = "val/5deg2cm"


def _atomic_checkpoint_class():
    from lightning.pytorch.callbacks import ModelCheckpoint

    class AtomicModelCheckpoint(ModelCheckpoint):
        """A ModelCheckpoint that saves atomically (``save_checkpoint_atomically``): an
        interrupted save leaves neither a truncated checkpoint nor a temporary file."""

        def _save_checkpoint(self, trainer: Any, filepath: str) -> None:
            from rfmpose.training.resume import save_checkpoint_atomically

            save_checkpoint_atomically(trainer, filepath, self.save_weights_only)
            trainer.strategy.barrier("atomic_checkpoint")
            self._last_global_step_saved = trainer.global_step
            self._last_checkpoint_saved = filepath
            if trainer.is_global_zero:
                from weakref import proxy

                for logger in trainer.loggers:
                    logger.after_save_checkpoint(proxy(self))

    return AtomicModelCheckpoint


def _check_resume(path: Path, stage: str) -> dict[str, Any]:
    """Refuse a missing, unreadable, foreign or other-stage ``stage.resume`` before training."""
    from rfmpose.inference.checkpoints import read_checkpoint

    if not path.is_file():
        raise UserError(f"stage.resume={path}: no such checkpoint file")
    ckpt = read_checkpoint(path)  # UserError naming the file if unreadable or foreign
    found = (ckpt.get("rfmpose") or {}).get("stage")
    if found != stage:
        raise UserError(f"stage.resume={path} is a stage={found} checkpoint; this run is stage={stage}")
    if "loops" not in ckpt or "optimizer_states" not in ckpt:
        raise UserError(f"stage.resume={path} holds no training state (an exported model?); "
                        "resume from RUN/checkpoints/last.ckpt")
    return ckpt


def _check_resume_fits(module: Any, path: Path, ckpt: dict[str, Any]) -> None:
    """Refuse a ``stage.resume`` whose weights do not fit ``module``, the one this config builds
    (another encoder, size head or critic); nothing is written."""
    module.on_load_checkpoint(ckpt)  # stage 2: refuses settings that shape the weights
    own, theirs = module.state_dict(), ckpt.get("state_dict") or {}
    differ = sorted(set(own) ^ set(theirs)) + [k for k in own if k in theirs and own[k].shape != theirs[k].shape]
    if differ:
        key = differ[0]
        shapes = " vs ".join(str(tuple(d[key].shape)) if key in d else "absent" for d in (own, theirs))
        raise UserError(f"stage.resume={path}: its weights do not fit the model this config builds ({len(differ)} "
                        f"tensors differ, e.g. {key}: {shapes}); resume with the settings the run started with "
                        "(its config.yaml)")


def _csv_logger(run_dir: Path, resuming: bool) -> Any:
    """The run's CSVLogger; when resuming, the rows logged before the interruption are kept.

    (Lightning's CSV writer deletes an existing ``metrics.csv`` when it starts; the rows logged
    between the last checkpoint and the interruption then appear twice.)
    """
    import os

    from lightning.pytorch.loggers import CSVLogger

    logger = CSVLogger(str(run_dir), name="csv", version="")
    path = Path(logger.log_dir) / "metrics.csv"
    rank0 = os.environ.get("RANK", os.environ.get("LOCAL_RANK", "0")) == "0"
    if resuming and rank0 and path.is_file():
        import csv

        text = path.read_text(encoding="utf-8")
        header = next(csv.reader(text.splitlines()[:1]), [])
        writer = logger.experiment  # this deletes metrics.csv
        path.write_text(text, encoding="utf-8")
        writer.metrics_keys = list(header)
    return logger


def trainer_kwargs(cfg_trainer: Any) -> dict[str, Any]:
    """Plain Trainer keyword arguments of ``cfg.trainer`` (OmegaConf → Python)."""
    from omegaconf import OmegaConf

    kw = OmegaConf.to_container(cfg_trainer, resolve=True) if cfg_trainer is not None else {}
    return {str(k): v for k, v in dict(kw).items()}


def format_table(metrics: dict[str, float]) -> str:
    """A two-column text table of validation metrics."""
    if not metrics:
        return "(no validation metrics)"
    width = max(len(k) for k in metrics)
    rows = [f"{k:<{width}}  {v:8.4f}" for k, v in metrics.items()]
    return "\n".join(rows)


def _stage(cfg: Any) -> str:
    """The stage to train, refused if unknown or if the config's preset belongs to the other."""
    stage = str(cfg.stage.name)
    known = stage_names()
    if stage not in known:
        raise UserError(f"unknown stage {stage!r}; expected one of {', '.join(f'stage={n}' for n in known)} "
                        "(the registered recipes)")
    preset = cfg.get("preset") or {}
    if preset.get("stage") and preset.get("stage") != stage:
        raise UserError(f"experiment={preset.get('name')} is a stage={preset.get('stage')} preset, this run is "
                        f"stage={stage}; use the preset of stage {stage} (docs/training.md, presets)")
    return stage


def _checked_module(cfg: Any, stage: str) -> Any:
    """The stage's module of the config (its settings validated, ``init_from`` read), with a
    ``stage.resume`` checked against it."""
    module = _build_module(cfg, stage)
    resume = cfg.stage.get("resume")
    if resume:
        _check_resume_fits(module, Path(str(resume)), _check_resume(Path(str(resume)), stage))
    return module


def check(cfg: Any) -> str:
    """The stage to train; a config that cannot train it (stage, preset, settings, ``init_from``,
    ``stage.resume``) is refused. The CLI calls this before it writes anything of the run; the
    module built here is thrown away (``run`` builds its own after seeding)."""
    import torch

    stage = _stage(cfg)
    with torch.random.fork_rng(devices=[]):
        _checked_module(cfg, stage)
    return stage


def _build(cfg: Any, stage: str) -> tuple[Any, Any]:
    """The data module and the stage's (checked) LightningModule of a composed config."""
    from rfmpose.registry import RegistryError, build

    # fitting may generate the synthetic world on first use; the tasks that only read data never do
    generate = {"generate": True} if cfg.data.get("name") == "synth" else {}
    try:
        datamodule = build("datamodule", cfg.data, **generate)
    except (RegistryError, TypeError) as exc:
        raise UserError(f"data: {exc}") from None
    return datamodule, _checked_module(cfg, stage)


def _build_module(cfg: Any, stage: str) -> Any:
    """The stage's LightningModule of a composed config."""
    from rfmpose.registry import RegistryError, get

    module_class = get("recipe", stage)
    try:
        return module_class.from_config(cfg)
    except (RegistryError, ValueError, TypeError) as exc:
        raise UserError(f"stage={stage}: {exc}") from None


def _checkpoint_plugins(plugins: Any) -> list[Any]:
    """``plugins`` plus :class:`~rfmpose.training.resume.AtomicCheckpointIO`, unless they hold
    a checkpoint I/O of their own (every checkpoint is then written in its own folder, and a
    killed save leaves nothing in the system temp folder)."""
    from lightning.fabric.plugins import CheckpointIO

    from rfmpose.training.resume import AtomicCheckpointIO

    plugins = [] if plugins is None else list(plugins) if isinstance(plugins, (list, tuple)) else [plugins]
    if not any(isinstance(p, CheckpointIO) for p in plugins):
        plugins.append(AtomicCheckpointIO())
    return plugins


def _trainer(cfg: Any, run_dir: Path, resuming: bool) -> tuple[Any, Any]:
    """The Lightning Trainer of the run and its best-checkpoint callback."""
    import lightning as L
    from lightning.pytorch.callbacks import LearningRateMonitor
    from lightning.pytorch.loggers import TensorBoardLogger

    from rfmpose.training.resume import ResumableTraining

    ckpt_dir = run_dir / "checkpoints"
    checkpoint = _atomic_checkpoint_class()(
        dirpath=str(ckpt_dir), filename="best-step{step}", monitor=MONITOR, mode="max",
        save_top_k=1, save_last=False, auto_insert_metric_name=False,
    )  # last.ckpt belongs to ResumableTraining
    loggers = [_csv_logger(run_dir, resuming),
               TensorBoardLogger(str(run_dir), name="tb", version="", default_hp_metric=False)]
    kwargs = trainer_kwargs(cfg.get("trainer"))
    kwargs.setdefault("default_root_dir", str(run_dir))
    periodic = ResumableTraining(ckpt_dir, int(cfg.stage.get("save_every_n_batches") or 0))
    trainer = L.Trainer(logger=loggers, callbacks=[checkpoint, periodic, LearningRateMonitor("step")],
                        plugins=_checkpoint_plugins(kwargs.pop("plugins", None)), **kwargs)
    return trainer, checkpoint


def run(cfg: Any) -> int:
    """Train the stage ``cfg.stage.name`` with the composed config; 0 on success."""
    stage = _stage(cfg)
    if not cfg.get("run_dir"):
        raise UserError("run_dir is not set (the CLI makes it; pass run_dir=DIR)")
    resume = cfg.stage.get("resume")
    import lightning as L

    run_dir = Path(str(cfg.run_dir))
    run_dir.mkdir(parents=True, exist_ok=True)
    L.seed_everything(int(cfg.seed), workers=True, verbose=False)
    datamodule, module = _build(cfg, stage)
    trainer, checkpoint = _trainer(cfg, run_dir, bool(resume))
    try:
        trainer.fit(module, datamodule=datamodule, ckpt_path=str(resume) if resume else None)
    except FloatingPointError as exc:
        # The PPO stage's numerical guards: stop before a poisoned checkpoint is written.
        raise UserError(f"stage={stage} stopped: {exc}") from None

    if not trainer.is_global_zero:
        return 0
    metrics = {k: float(v) for k, v in sorted(trainer.callback_metrics.items()) if k.startswith("val/")}
    last = run_dir / "checkpoints" / "last.ckpt"
    print(f"checkpoint: {last if last.exists() else '(none written)'}")
    if checkpoint.best_model_path:
        print(f"best ({MONITOR}): {checkpoint.best_model_path}")
    print(format_table(metrics))
    return 0
