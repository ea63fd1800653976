"""Run folders of ``rfmpose fit``, ``eval``, ``track`` and ``calibrate``: where they are, what
may be in one before a run, and what a run that fails leaves of it.

The CLI makes the folder (:func:`make_run_dir`): ``run_dir=R``, or a new
``<output_root>/<task>/<timestamp>``. A task of :data:`RUN_FILES` writes into a folder that is
new, empty, or an earlier run of the same task (whose files the new run's replace together);
a folder holding anything else (another task's results, files of yours) is refused with one
line naming it and what it holds, before any work, and so is an output of the task that
:func:`rfmpose.fileio.check_writable` refuses (a link, a device, a read-only file). A folder
made by a run that then fails before writing into it is removed again (:func:`remove_if_unused`).
Hidden entries (the ``.NAME.*.tmp`` staging files of :mod:`rfmpose.fileio`) are not counted.
This module imports nothing heavy: ``rfmpose --help`` imports the CLI.
"""

from __future__ import annotations

import os
from datetime import datetime

from rfmpose.errors import UserError

#: Environment variable holding the run folder, so DDP children re-launched from ``sys.argv``
#: write into the parent's folder instead of making a new one.
RUN_DIR_ENV = "RFMPOSE_RUN_DIR"

#: The outputs each task writes into its run folder (the names of its modules:
#: rfmpose.tasks.eval, rfmpose.tracking.callback, rfmpose.tasks.calibrate); the first is there
#: after every finished run, and marks a folder as an earlier run of that task.
RUN_FILES: dict[str, tuple[str, ...]] = {
    "eval": ("metrics.json", "predictions.jsonl", "config.yaml", "candidates.npz", "map_curves.png",
             "confidence.png", "nocs_results"),
    "track": ("summary.json", "track.jsonl", "config.yaml"),
    "calibrate": ("calibration.json", "calibrated.ckpt", "confidence.png", "config.yaml"),
}
#: Outputs that are folders (not checked as files).
_FOLDERS = ("nocs_results",)


def _listing(names: list[str], most: int = 6) -> str:
    return ", ".join(names) if len(names) <= most else f"{', '.join(names[:most])}, ... ({len(names)} entries)"


def check_run_dir(task: str, run_dir: str) -> None:
    """Refuse ``run_dir`` for ``task`` unless it is new, empty or an earlier run of ``task``, and
    refuse any of the task's outputs there that :func:`~rfmpose.fileio.check_writable` refuses.

    Raises:
        UserError: One line naming the folder and what it holds (or the output and what it is).
    """
    from rfmpose.fileio import check_writable

    own = RUN_FILES.get(task)
    if own is None or not os.path.isdir(run_dir):
        return
    names = sorted(n for n in os.listdir(run_dir) if not n.startswith("."))
    where = f"{task} writes into a new or empty folder or an earlier {task} run's (replacing its results); " \
            "choose another run_dir"
    if names:
        others = {name: other for other, files in RUN_FILES.items() if other != task
                  for name in files if name not in own}
        foreign = [n for n in names if n in others]
        if foreign:
            raise UserError(f"run_dir={run_dir} holds the results of an earlier {others[foreign[0]]} run "
                            f"({_listing(foreign)}); {where}")
        if own[0] not in names:
            raise UserError(f"run_dir={run_dir} is not empty and not an earlier {task} run (no {own[0]}; it holds "
                            f"{_listing(names)}); {where}")
    for name in own:
        if name not in _FOLDERS:
            check_writable(os.path.join(run_dir, name))


def _first_missing(path: str) -> str | None:
    """The topmost folder of ``path`` that does not exist yet (None: ``path`` exists)."""
    missing = None
    while not os.path.lexists(path):
        missing, parent = path, os.path.dirname(path)
        if parent == path:
            break
        path = parent
    return missing


def prepare_run_dir(cfg) -> tuple[str, str | None]:
    """Check and make the run folder of ``cfg`` (reusing the parent's under DDP) and store it in
    cfg; returns it and the topmost folder this call made (None: it existed).

    Raises:
        UserError: ``run_dir`` (or a folder above it) is a file, the folder cannot be made, or
            :func:`check_run_dir` refuses it.
    """
    run_dir = cfg.get("run_dir")
    if not run_dir and os.environ.get("LOCAL_RANK", "0") != "0":
        # A DDP child that Lightning re-launched from sys.argv: the parent's folder.
        run_dir = os.environ.get(RUN_DIR_ENV)
    if not run_dir:
        stamp = datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
        base = os.path.join(str(cfg.output_root), str(cfg.task), stamp)
        run_dir, n = base, 1
        while os.path.exists(run_dir):
            run_dir, n = f"{base}_{n}", n + 1
    run_dir = os.path.abspath(str(run_dir))
    made = _first_missing(run_dir)
    existing = run_dir if made is None else os.path.dirname(made)
    if not os.path.isdir(existing):
        what = "a file" if os.path.isfile(existing) else "not a folder"
        if existing == run_dir:
            raise UserError(f"run_dir={run_dir} is {what}; expected a folder (new or of an earlier run)")
        raise UserError(f"run_dir={run_dir}: {existing} is {what}, so no folder can be made in it; expected "
                        "a folder (new or of an earlier run)")
    check_run_dir(str(cfg.get("task")), run_dir)
    try:
        os.makedirs(run_dir, exist_ok=True)
    except OSError as exc:
        raise UserError(f"run_dir={run_dir}: cannot make the folder ({exc.strerror or exc})") from None
    os.environ[RUN_DIR_ENV] = run_dir
    cfg.run_dir = run_dir
    return run_dir, made


def make_run_dir(cfg) -> str:
    """Create the run folder of ``cfg`` (:func:`prepare_run_dir`) and return it."""
    return prepare_run_dir(cfg)[0]


def remove_if_unused(run_dir: str, made: str | None) -> None:
    """Remove the folders a run made (``run_dir`` up to ``made``) that are still empty: a run
    that failed before writing anything leaves no folder behind."""
    path = run_dir
    while made is not None:
        try:
            os.rmdir(path)  # only an empty folder
        except OSError:
            return
        if path == made:
            return
        path = os.path.dirname(path)


def config_text(cfg) -> str:
    """The composed config as the YAML of ``<run_dir>/config.yaml``."""
    from omegaconf import OmegaConf

    try:
        return OmegaConf.to_yaml(cfg, resolve=True)
    except Exception:  # an interpolation that only resolves later (e.g. a missing env var)
        return OmegaConf.to_yaml(cfg)


def save_config(cfg) -> str:
    """Write the composed config to ``<run_dir>/config.yaml`` (atomically); returns its path."""
    from rfmpose.fileio import write_text

    path = os.path.join(str(cfg.run_dir), "config.yaml")
    write_text(path, config_text(cfg))
    return path
