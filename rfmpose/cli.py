"""The ``rfmpose`` command line.

``rfmpose <task> [options] [key=value ...]``: the task picks what to run, the ``key=value``
arguments are Hydra overrides of the config tree in ``configs/`` (``stage=ppo``,
``encoder=pointnet2``, ``trainer.max_epochs=3``, ...). This module imports nothing heavy at
the top, so that ``rfmpose --help`` answers at once; each task imports what it needs.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from dataclasses import dataclass
from typing import Any, Sequence

from rfmpose.rundir import RUN_DIR_ENV, config_text, make_run_dir, save_config  # noqa: F401  (light; re-exported)

OVERRIDES_HELP = (
    "Hydra overrides, e.g. stage=ppo encoder=pointnet2 trainer=gpu trainer.max_epochs=5 "
    "data.root=/data/nocs. Groups: stage, data, encoder, pose, integrator, ranker, aggregator, "
    "trainer, debug, experiment. Add --cfg to print the composed config and exit."
)


@dataclass(frozen=True)
class Task:
    """A subcommand: its one-line summary, longer help and the module whose ``run`` it calls."""

    summary: str
    description: str
    module: str
    hydra: bool = True


TASKS: dict[str, Task] = {
    "fit": Task(
        "train a model (stage=fm: the flow; stage=scorer: its candidate scorer; stage=ppo: PPO)",
        "Train with Lightning. `rfmpose fit stage=fm` pretrains the flow on the default "
        "synthetic world; `rfmpose fit stage=scorer init_from=RUN/checkpoints/last.ckpt` fits a "
        "candidate scorer to its candidates (the bundled model is a flow and a scorer); "
        "`rfmpose fit stage=ppo init_from=RUN/checkpoints/last.ckpt` refines the flow with PPO "
        "(not in the bundled model: docs/results.md). `init_from=bundled` starts from the bundled "
        "model. Checkpoints, logs and the config go into the run folder.",
        "rfmpose.tasks.fit",
    ),
    "eval": Task(
        "evaluate a checkpoint on a test split with the NOCS metrics",
        "Run `ckpt=PATH` (or ckpt=bundled, or ckpt=baseline:centroid) on the test split of `data=...` and "
        "write metrics.json and predictions.jsonl into the run folder.",
        "rfmpose.tasks.eval",
    ),
    "calibrate": Task(
        "fit a checkpoint's per-estimate confidence (the probability of a 5°5cm success)",
        "Run `ckpt=PATH` (default: the bundled model) over the test split of `data.root=WORLD`, a world of "
        "other shapes than the ones you test on, fit the map from its candidates' spread to the chance "
        "that an estimate is within 5° and 5 cm, and write RUN/calibrated.ckpt (every estimate of it has a "
        "confidence), calibration.json and confidence.png.",
        "rfmpose.tasks.calibrate",
    ),
    "track": Task(
        "track object poses through a sequence of frames",
        "Follow every instance of a REAL275-layout scene folder, a synthetic sequence or a recording "
        "of your own (depth, mask and meta files; label files only for scoring), seeding each frame "
        "with the previous estimate. --seq PATH is the sequence, --intrinsics the camera; the "
        "bundled model unless ckpt= names another.",
        "rfmpose.tasks.track",
    ),
    "predict": Task(
        "estimate poses of point clouds from a file",
        "Estimate the pose of objects in an .npz/.npy/.ply file (or a depth image + mask) and "
        "write them as JSON.",
        "rfmpose.tasks.predict",
    ),
    "view": Task(
        "look at estimates, candidates and tracks in the browser (rfmpose view RUN)",
        "A local web viewer (viser) of a run folder of `rfmpose eval` (with "
        "eval.save_candidates=true), `rfmpose track`, or the JSON of `rfmpose predict "
        "--candidates`; or, with --ckpt and an input (--input, or --depth/--mask/--intrinsics), "
        "of an estimate it runs itself. Prints the URL; --screenshot OUT.png renders one view "
        "headless (Chromium) and exits. Needs the viewer extra: pip install 'rfmpose[viewer]'.",
        "rfmpose.viewer.command",
        hydra=False,
    ),
    "data": Task(
        "make or inspect data sets (data synth: generate the synthetic world; data info)",
        "`rfmpose data synth [data.root=DIR data.world.train_scenes=N ...]` renders the "
        "synthetic NOCS world; `rfmpose data info [data=nocs data.root=DIR]` counts instances "
        "per split and category.",
        "rfmpose.tasks.data",
    ),
    "plugins": Task(
        "list registered components (--check imports every plugin)",
        "List every registered component: kind, name, aliases and origin (built-in or the "
        "plugin's distribution and version). --check imports each plugin and reports failures.",
        "rfmpose.tasks.plugins",
        hydra=False,
    ),
    "export": Task(
        "export a checkpoint's networks for deployment (ONNX or TorchScript graphs + JSON)",
        "Write the encoder, the velocity field and the scorer or critic of CKPT (default: the bundled "
        "model, which has a scorer) as "
        "graphs with dynamic batch and candidate axes, and the JSON of the settings that run them "
        "(docs/deployment.md). The graphs are checked against the torch model before anything is written.",
        "rfmpose.tasks.export",
        hydra=False,
    ),
}

DATA_ACTIONS = ("synth", "info")


def _version() -> str:
    from rfmpose.version import __version__

    return __version__


def _top_parser() -> argparse.ArgumentParser:
    lines = [f"  {name:<9}{task.summary}" for name, task in TASKS.items()]
    parser = argparse.ArgumentParser(
        prog="rfmpose",
        description="Category-level 6D object pose estimation and tracking with RFM-Pose.",
        epilog="tasks:\n" + "\n".join(lines) + "\n\nRun `rfmpose TASK --help` for a task's options.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"rfmpose {_version()}")
    parser.add_argument("task", nargs="?", choices=list(TASKS), metavar="TASK", help="the task to run")
    return parser


def _task_parser(name: str) -> argparse.ArgumentParser:
    task = TASKS[name]
    parser = argparse.ArgumentParser(prog=f"rfmpose {name}", description=task.description)
    if name == "data":
        parser.add_argument("action", choices=DATA_ACTIONS, help="synth: generate; info: count")
    if name == "track":
        parser.add_argument("--seq", help="sequence folder (REAL275 test scene, synthetic, or your own recording "
                                          "of depth, mask and meta files without labels)")
        parser.add_argument("--intrinsics", help="camera intrinsics fx,fy,cx,cy or a .json/.txt file (default: the "
                                                 "folder's intrinsics.json/.txt, else REAL275's)")
    if name == "view":
        _view_arguments(parser)
        return parser
    if name == "export":
        from rfmpose.tasks.export import add_arguments

        add_arguments(parser)
        return parser
    if name == "plugins":
        parser.add_argument("--check", action="store_true", help="import every plugin")
        parser.add_argument("--kind", help="only this component kind")
        return parser
    if name == "predict":
        parser.add_argument("--ckpt", help="checkpoint (default: the bundled model)")
        parser.add_argument("--input", help=".npz with points (M,N,3) and category (M,), or .npy/.ply")
        parser.add_argument("--category", help="category of a single .npy/.ply cloud")
        parser.add_argument("--depth", help="depth image (uint16 mm PNG)")
        parser.add_argument("--mask", help="instance mask PNG")
        parser.add_argument("--intrinsics", help="fx,fy,cx,cy or a .txt/.json file")
        parser.add_argument("--output", help="output JSON file")
        parser.add_argument("--instance", help="instance id in --mask when it holds several instances")
        parser.add_argument("--device", help="torch device of the model (default: cpu)")
        parser.add_argument("--candidates", action="store_true",
                            help="also write OUT.candidates.npz (the K candidates, for rfmpose view)")
        parser.add_argument("--format", choices=("json", "bop"),
                            help="json (default; OUT.json) or bop: the BOP19 results CSV (OUT.csv; t in mm)")
        parser.add_argument("--bop-scene", type=int, help="bop: the scene_id column (default 0)")
        parser.add_argument("--bop-image", type=int, help="bop: the im_id column (default 0)")
        parser.add_argument("--bop-obj-ids", help="bop: obj_id per category, e.g. mug=12,bowl=3 (default: the "
                                                  "NOCS class ids, bottle 1 ... mug 6)")
    parser.add_argument("--cfg", action="store_true", help="print the composed config and exit")
    parser.add_argument("--verbose", action="store_true", help="full stack traces on errors")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help=OVERRIDES_HELP)
    return parser


def _view_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``rfmpose view``."""
    parser.add_argument("path", nargs="?", metavar="PATH",
                        help="run folder of eval/track, or the .json of predict --candidates")
    estimate = parser.add_argument_group("estimate (instead of PATH)")
    estimate.add_argument("--ckpt", help="checkpoint to estimate with (default: the bundled model)")
    for flag, text in (("--input", ".npz/.npy/.ply clouds, as rfmpose predict"),
                       ("--category", "category of the clouds"), ("--depth", "depth image (uint16 mm PNG)"),
                       ("--mask", "instance mask PNG"), ("--intrinsics", "fx,fy,cx,cy or a .txt/.json file"),
                       ("--instance", "instance id in --mask"),
                       ("--ranker", "ranker of the estimate (default: auto), e.g. box_fit")):
        estimate.add_argument(flag, help=text)
    parser.add_argument("--host", default="127.0.0.1", help="address to serve on (default: 127.0.0.1)")
    parser.add_argument("--port", type=int,
                        help="port (default: 8080, with --screenshot any free one; 0: any free port)")
    parser.add_argument("--screenshot", metavar="OUT.png", help="render one view headless to this PNG and exit")
    parser.add_argument("--size", default="1600x1000", metavar="WxH", help="screenshot size (default: 1600x1000)")
    parser.add_argument("--object", type=int, metavar="N",
                        help="object to show first: its line in predictions.jsonl / index in predict's output")
    parser.add_argument("--frame", type=int, metavar="N", help="frame to show first")
    parser.add_argument("--look", choices=("frame", "object"), default="frame",
                        help="camera: the whole frame (default) or close to the selected object")
    parser.add_argument("--points", type=int, metavar="N",
                        help="most depth points sent to the browser (default: 60000; fewer for a slow one)")
    parser.add_argument("--max-rot-err", type=float, default=10.0, help="failure threshold, degrees (default: 10)")
    parser.add_argument("--max-trans-err", type=float, default=5.0, help="failure threshold, cm (default: 5)")
    parser.add_argument("--verbose", action="store_true", help="full stack traces on errors")


def config_dir() -> str:
    """Absolute path of the config tree, from the installed package or the source checkout."""
    try:
        from importlib.resources import files

        path = files("rfmpose.configs")
        if (path / "config.yaml").is_file():
            return str(path)
    except ModuleNotFoundError:
        pass
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return os.path.join(here, "configs")


#: Plugin config packages that failed to import, and why (warned about once per process).
_BROKEN_CONFIG_PACKAGES: dict[str, str] = {}


def plugin_search_path() -> list[str]:
    """Hydra search-path entries (``pkg://...``) of plugins' ``rfmpose.configs`` entry points.

    Hydra imports each package to read it; one that fails to import is left out with a one-line
    warning, so that a broken plugin loses its own configs and every other config still composes.
    """
    import importlib
    from importlib import metadata

    from rfmpose.registry import CONFIG_ENTRY_POINT_GROUP

    paths = []
    for ep in metadata.entry_points(group=CONFIG_ENTRY_POINT_GROUP):
        if ep.value not in _BROKEN_CONFIG_PACKAGES:
            try:
                importlib.import_module(ep.value)
            except ModuleNotFoundError:
                pass  # Hydra skips a missing package by itself
            except (Exception, SystemExit) as exc:  # third-party code failing at import
                reason = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                dist = getattr(ep, "dist", None)
                origin = f"{dist.name} {dist.version}" if dist is not None else "a plugin"
                _BROKEN_CONFIG_PACKAGES[ep.value] = reason
                print(f"rfmpose: warning: config package {ep.value!r} of {origin} failed to import "
                      f"({type(exc).__name__}: {reason}); its configs are skipped", file=sys.stderr)
        if ep.value not in _BROKEN_CONFIG_PACKAGES:
            paths.append(f"pkg://{ep.value}")
    return paths


def compose_config(task: str, overrides: Sequence[str] = (), check: Sequence[str] = ()):
    """Compose the config of ``task`` with Hydra overrides, plugins' config packages included.

    Args:
        task: Task name, stored as ``cfg.task``.
        overrides: Hydra overrides.
        check: Overrides (among ``overrides``) whose value types are checked against the
            defaults (:func:`check_override_types`): the ones a user typed.

    Returns:
        (DictConfig): The composed config (not yet resolved).

    Raises:
        UserError: A checked override of the wrong type.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from rfmpose.training.settings import register_configs

    register_configs()
    if check:  # first: Hydra's own refusal of a typed section's value names no type
        check_appended_keys(task, overrides, check)
        check_override_types(task, overrides, check)
    extra = list(overrides)
    search = plugin_search_path()
    if search:
        extra.append("hydra.searchpath=[" + ",".join(search) + "]")
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3", job_name=task):
        return compose(config_name="config", overrides=[f"task={task}", *extra])


#: Sections whose keys are all known (no component's free options below them): a key appended
#: to one with ``+`` is a typo, since the known keys are there already. So is a new top-level key.
CLOSED_SECTIONS = ("sampling", "sampling.refine", "eval", "track", "calibrate", "predict", "data", "data.world",
                   "data.augment")
#: Keys of ``predict`` that its flags add (``++predict.KEY``), beyond those of configs/config.yaml.
PREDICT_FLAG_KEYS = ("instance", "device", "format", "bop_scene", "bop_image", "bop_obj_ids", "candidates")
#: Sections that are a registered component (``name`` and options), by kind: an appended key
#: must be one of the component's options (a parameter of its constructor).
COMPONENT_SECTIONS = {"encoder": "encoder", "pose": "pose", "integrator": "integrator", "ranker": "ranker",
                      "aggregator": "aggregator", "cloud_filter": "cloud_filter", "data.mask_noise": "mask_noise",
                      "data.train_mask_noise": "mask_noise"}


def _is_group(name: str) -> bool:
    """Whether ``name`` is a config group (``+debug=fast`` adds a group option, not a key)."""
    from importlib.resources import files

    if name == "hydra" or os.path.isdir(os.path.join(config_dir(), name)):
        return True
    for entry in plugin_search_path():
        try:
            if (files(entry[len("pkg://"):]) / name).is_dir():
                return True
        except Exception:  # a plugin package that cannot be read: not this key's group
            continue
    return False


def _component_options(section: str, node: Any) -> set[str] | None:
    """The options of the component at ``section`` (None: it takes any, or is unknown)."""
    import inspect

    from rfmpose.registry import RegistryError, get

    try:
        params = inspect.signature(get(COMPONENT_SECTIONS[section], str(node.get("name")))).parameters.values()
    except (RegistryError, TypeError, ValueError):  # an unknown name is reported when it is built
        return None
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return None
    return {p.name for p in params if p.kind is not inspect.Parameter.POSITIONAL_ONLY}


def check_appended_keys(task: str, overrides: Sequence[str], check: Sequence[str]) -> None:
    """Refuse ``+KEY=VALUE`` (or ``++``) that adds a key nothing reads, where Hydra would add the
    misspelt key (``+eval.maxbatches=2``, ``+seeed=3``) silently: a new top-level key (not a
    group), a key of a :data:`CLOSED_SECTIONS` section (``predict``: also its flags' keys) that
    the config composed without it lacks, or a key of a :data:`COMPONENT_SECTIONS` component
    that is not one of its options.

    Raises:
        UserError: Naming the override and the section's known keys.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import OverrideType
    from omegaconf import DictConfig, OmegaConf

    from rfmpose.errors import UserError

    def checked(key: str) -> bool:
        section, _, name = key.rpartition(".")
        return section in CLOSED_SECTIONS or section in COMPONENT_SECTIONS or (not section and not _is_group(name))

    parsed = OverridesParser.create().parse_overrides(list(check))
    appended = {text: o.key_or_group for text, o in zip(check, parsed)
                if o.type in (OverrideType.ADD, OverrideType.FORCE_ADD) and not o.package and checked(o.key_or_group)}
    if not appended:
        return
    base = compose_config(task, [o for o in overrides if o not in appended])
    for text, key in appended.items():
        section, _, name = key.rpartition(".")
        node = OmegaConf.select(base, section) if section else base
        known = {str(k) for k in node.keys()} if isinstance(node, DictConfig) else set()
        known |= set(PREDICT_FLAG_KEYS) if section == "predict" else set()
        if section in COMPONENT_SECTIONS and isinstance(node, DictConfig):
            options = _component_options(section, node)
            if options is None:
                continue
            known |= options
        if name not in known:
            raise UserError(f"{text}: {section or 'the config'} has no key {name!r}; its keys: {', '.join(sorted(known))}")


#: Config keys whose values are handed to Lightning, which accepts several types for many of
#: them (``devices=auto``, ``precision=16-mixed``, ...): not type-checked here.
_UNCHECKED_PREFIXES = ("trainer.", "hydra.")


def check_override_types(task: str, overrides: Sequence[str], check: Sequence[str]) -> None:
    """Refuse a ``key=value`` override whose value has the wrong type for the key's default.

    Hydra keeps whatever type the command line parses to, so ``optim.lr=abc`` would otherwise
    reach the optimiser as a string and fail deep inside training. Checked: a number default
    given a string, a bool or a list; a ``true``/``false`` default given anything but a bool or
    0/1; an integer default given a fraction (``data.batch_size=2.5``). Keys with a null or
    string default, ``trainer.*`` and interpolations are not checked.

    Args:
        task: The task (as in :func:`compose_config`).
        overrides: Every override of the composition.
        check: Those of ``overrides`` to check (the user's own).

    Raises:
        UserError: Naming the key, the value given and the type of the default.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import OverrideType
    from omegaconf import OmegaConf

    from rfmpose.errors import UserError

    suspects = {}
    for text, override in zip(check, OverridesParser.create().parse_overrides(list(check))):
        key = override.key_or_group
        group = "." not in key and os.path.isdir(os.path.join(config_dir(), key))  # stage=ppo, ...
        if (group or override.type not in (OverrideType.CHANGE, OverrideType.FORCE_ADD) or override.package
                or override.is_sweep_override() or key.startswith(_UNCHECKED_PREFIXES)):
            continue
        value = override.value()
        if isinstance(value, str) and "${" in value:
            continue
        if isinstance(value, (str, bool, list, dict)) or (isinstance(value, float) and not value.is_integer()):
            suspects[text] = (override.key_or_group, value)
    if not suspects:
        return
    base_overrides = [o for o in overrides if o not in suspects]
    try:
        base = OmegaConf.to_container(compose_config(task, base_overrides), resolve=False)
    except Exception:  # the composition needs one of the suspects: Hydra has judged it already
        return
    for text, (key, value) in suspects.items():
        default: object = base
        for part in key.split("."):
            default = default.get(part) if isinstance(default, dict) else None
        if isinstance(default, bool):
            if not isinstance(value, bool) and value not in (0, 1):
                raise UserError(f"{text}: {key} is true or false (default {str(default).lower()}); "
                                f"got {type(value).__name__} {value!r}")
        elif isinstance(default, (int, float)):
            if isinstance(default, int) and isinstance(value, float):
                raise UserError(f"{text}: {key} is an integer (default {default}); got {value!r}")
            if isinstance(value, (str, bool, list, dict)):
                kind = "an integer" if isinstance(default, int) else "a number"
                raise UserError(f"{text}: {key} is {kind} (default {default}); got {type(value).__name__} "
                                f"{value!r}")


def _hydra_errors() -> tuple[type[BaseException], ...]:
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    return (HydraException, OmegaConfBaseException)


def _run_with_threads(module: Any, cfg: Any) -> int:
    """``module.run(cfg)`` with ``torch_threads`` intra-op threads (when set), restored afterwards
    so that in-process runs (tests, notebooks) do not leak the setting."""
    if cfg.get("torch_threads") is None:
        return int(module.run(cfg) or 0)
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(int(cfg.torch_threads))
    try:
        return int(module.run(cfg) or 0)
    finally:
        torch.set_num_threads(before)


def _one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line, keeping Hydra's list of available options."""
    lines = [line.strip() for line in (str(exc).strip() or type(exc).__name__).splitlines()]
    first = lines[0]
    if "Available options in" in str(exc):
        start = next(i for i, line in enumerate(lines) if line.startswith("Available options in"))
        options = []
        for line in lines[start + 1 :]:
            if not line or line.startswith("Config search path"):
                break
            options.append(line)
        return f"{first}; available: {', '.join(options)}"
    if len(lines) > 1 and lines[1].startswith("To append"):
        return f"{first} {lines[1]}"
    return first


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``rfmpose`` command line; returns the exit code.

    Args:
        argv: Arguments without the program name (``sys.argv[1:]`` by default).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        _top_parser().print_help()
        return 0
    if args[0] == "--version":
        print(f"rfmpose {_version()}")
        return 0
    name = args[0]
    if name not in TASKS:
        close = [t for t in TASKS if t.startswith(name[:2])]
        hint = f" (did you mean {close[0]}?)" if close else ""
        print(f"rfmpose: error: unknown task {name!r}{hint}; tasks: {', '.join(TASKS)}", file=sys.stderr)
        return 2
    parser = _task_parser(name)
    try:
        opts = parser.parse_args(args[1:])
    except SystemExit as exc:  # --help or a usage error, already printed by argparse
        return int(exc.code or 0)
    verbose = bool(getattr(opts, "verbose", False)) or os.environ.get("HYDRA_FULL_ERROR") == "1"
    try:
        return _run(name, opts)
    except KeyboardInterrupt:
        print("rfmpose: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if verbose or not _is_user_facing(exc):
            raise
        print(f"rfmpose {name}: error: {_one_line(exc)}", file=sys.stderr)
        return 2


def _is_user_facing(exc: BaseException) -> bool:
    from rfmpose.errors import UserError
    from rfmpose.registry import RegistryError

    return isinstance(exc, (UserError, RegistryError, *_hydra_errors()))


def _run(name: str, opts: argparse.Namespace) -> int:
    import importlib

    task = TASKS[name]
    module = importlib.import_module(task.module)
    if not task.hydra:
        return int(module.main(opts))
    overrides = list(opts.overrides)
    if name == "track" and opts.seq:
        overrides.append(f"track.seq={_quote(opts.seq)}")
    if name == "track" and getattr(opts, "intrinsics", None):
        overrides.append(f"track.intrinsics={_quote(opts.intrinsics)}")
    if name == "data":
        overrides.append(f"+data_action={opts.action}")
    if name == "predict":
        overrides += [
            f"predict.{key}={_quote(value)}"
            for key in ("ckpt", "input", "category", "depth", "mask", "intrinsics", "output")
            if (value := getattr(opts, key)) is not None
        ]
        # Keys outside configs/config.yaml's predict section: ++ adds or overrides them.
        overrides += [
            f"++predict.{key}={_quote(value)}"
            for key in ("instance", "device", "format", "bop_scene", "bop_image", "bop_obj_ids")
            if (value := getattr(opts, key, None)) is not None
        ]
        if opts.candidates:
            overrides.append("++predict.candidates=true")
    cfg = compose_config(name, overrides, check=opts.overrides)
    if opts.cfg:
        from omegaconf import OmegaConf

        print(OmegaConf.to_yaml(cfg))
        return 0
    if cfg.get("torch_threads") is not None:
        from rfmpose.config import int_setting
        from rfmpose.errors import UserError

        cfg.torch_threads = int_setting("torch_threads", cfg.torch_threads)
        if cfg.torch_threads > (os.cpu_count() or 1):
            raise UserError(f"torch_threads={cfg.torch_threads}; expected at most {os.cpu_count() or 1}, "
                            "the CPUs of this machine")
    if hasattr(module, "check"):
        module.check(cfg)  # refusals before the run folder gets anything
    if name not in ("fit", "eval", "track", "calibrate"):
        return _run_with_threads(module, cfg)
    from rfmpose.rundir import prepare_run_dir, remove_if_unused

    run_dir, made = prepare_run_dir(cfg)
    try:
        if name == "fit":
            save_config(cfg)  # at the start: a long run that writes as it goes
        return _run_with_threads(module, cfg)  # the others write config.yaml with their outputs, in one transaction
    except BaseException:
        remove_if_unused(run_dir, made)  # a folder this run made and wrote nothing into
        raise


def _quote(value: str) -> str:
    """Quote a path for a Hydra override so that it arrives as it was: ``=``, spaces, commas,
    quotes and backslashes survive, and ``${...}`` stays literal (a path from the command line is
    never interpolated). In Hydra's quoted strings a backslash escapes only a quote or the
    backslashes before one; OmegaConf reads ``\\${`` as a literal ``${``."""
    text = re.sub(r"(\\*)\$\{", lambda m: m.group(1) * 2 + "\\${", str(value))
    text = re.sub(r"(\\+)(?='|$)", lambda m: m.group(1) * 2, text)
    return "'" + text.replace("'", "\\'") + "'"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
