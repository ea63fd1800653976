"""The GPU recipe: install, benchmark every backend on the GPU, and a short full-size training.

Usage (on a machine with one CUDA GPU; prints everything, writes under ``$OUT`` or ``--out``)::

    python tools/gpu_recipe.py              # at most --budget-s (480) seconds of steps
    python tools/gpu_recipe.py --dry-run    # print and check the plan without running it (any CPU)

Assumptions, since the GPU machine has no internet and receives only the working tree:

* Python ≥ 3.10 with a CUDA build of torch and rfmpose's dependencies (lightning, hydra-core,
  omegaconf, numpy, scipy, roma, pillow, open3d for rendering the world) already installed, or
  their wheels in a local folder pip finds (``PIP_FIND_LINKS``); nothing is downloaded.
  ``onnxruntime`` is optional (the onnx rows run on that machine's CPU, if it is there).
* rfmpose itself is installed from the tree with ``pip install --no-index --no-deps
  --no-build-isolation -e .``; if that fails the steps run with ``PYTHONPATH`` set to the tree.

Steps (each with its own time limit; a step that would pass the budget is skipped and said so):

1. ``environment``: Python, torch, CUDA, the GPU (``nvidia-smi``), which dependencies import;
2. ``install``: rfmpose from the tree, offline;
3. ``bench_gpu``: ``tools/bench_speed.py --device cuda`` with the torch, fused and compiled
   backends in fp32, 1 object per call and 256 per call;
4. ``bench_gpu_half``: the same with the torch and fused backends in fp32, bf16 and fp16 (the
   networks in half precision, the sampler's state in fp32; the bench prints how far each one's
   poses are from the fp32 torch backend's);
5. ``train``: ``rfmpose fit stage=fm trainer=gpu`` of the full-size default model (PointNet++
   encoder, 1024 points) on a small synthetic world it renders first, for a fixed step count;
6. ``eval``: ``rfmpose eval`` of that checkpoint on the GPU, fused backend;
7. ``bench_cpu``: the same machine's CPU with the onnx backend, for comparison (``--quick``).
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Python modules the steps need (import name), the GPU steps' and the world renderer's.
DEPENDENCIES = ("torch", "lightning", "hydra", "omegaconf", "numpy", "scipy", "roma", "PIL", "open3d")

#: The small world of the training step: 40 train scenes × 4 views, 6 test scenes, a 40-frame sequence.
WORLD = ("data.world.train_scenes=40", "data.world.test_scenes=6", "data.world.seq_count=1",
         "data.world.seq_frames=40")


@dataclass
class Step:
    """One step of the recipe: a command, its time limit, and whether the rest needs it."""

    name: str
    command: list[str]
    limit_s: int
    required: bool = False
    env: dict[str, str] = field(default_factory=dict)


def plan(out: Path, train_steps: int) -> list[Step]:
    """The recipe's steps, writing under ``out``."""
    py = sys.executable
    data, runs = out / "data", out / "runs"
    fit_dir, eval_dir = runs / "fit", runs / "eval"
    env = {"RFMPOSE_DATA": str(data)}
    train = [py, "-m", "rfmpose", "fit", "stage=fm", "trainer=gpu", "encoder=pointnet2", "data.num_points=1024",
             f"data.root={data}/synth/recipe", *WORLD, f"trainer.max_steps={train_steps}", "trainer.max_epochs=-1",
             "trainer.check_val_every_n_epoch=null", f"trainer.val_check_interval={train_steps}",
             "trainer.limit_val_batches=4", "data.batch_size=64", "data.num_workers=4", f"run_dir={fit_dir}"]
    bench = [py, str(ROOT / "tools" / "bench_speed.py"), "--device", "cuda", "--batch", "256", "--repeats", "10",
             "--seq", "none"]
    evaluate = [py, "-m", "rfmpose", "eval", f"ckpt={fit_dir}/checkpoints/last.ckpt", "eval.device=cuda",
                "backend=fused", "encoder=pointnet2", "data.num_points=1024", f"data.root={data}/synth/recipe",
                *WORLD, f"run_dir={eval_dir}"]
    return [
        Step("environment", [py, str(ROOT / "tools" / "gpu_recipe.py"), "--report-environment"], 60),
        Step("install", [py, "-m", "pip", "install", "--no-index", "--no-deps", "--no-build-isolation", "-q",
                         "-e", str(ROOT)], 120),
        Step("bench_gpu", bench + ["--backends", "torch,fused,compiled", "--precisions", "fp32",
                                   "--output", str(out / "bench_gpu.md")], 180),
        Step("bench_gpu_half", bench + ["--backends", "torch,fused", "--precisions", "fp32,bf16,fp16",
                                        "--output", str(out / "bench_gpu_half.md")], 120),
        Step("train", train, 240, env=env),
        Step("eval", evaluate, 90, env=env),
        Step("bench_cpu", [py, str(ROOT / "tools" / "bench_speed.py"), "--device", "cpu", "--backends",
                           "torch,fused,onnx", "--quick", "--seq", "none", "--output", str(out / "bench_cpu.md")], 90),
    ]


def report_environment() -> int:
    """Print Python, torch, CUDA, the GPU and which dependencies import; returns 0."""
    import importlib

    print(f"python {sys.version.split()[0]} at {sys.executable}")
    for name in DEPENDENCIES + ("onnxruntime",):
        try:
            module = importlib.import_module(name)
            print(f"  {name}: {getattr(module, '__version__', 'ok')}")
        except Exception as exc:  # any import failure is what this step reports
            print(f"  {name}: MISSING ({type(exc).__name__}: {exc})")
    try:
        import torch

        print(f"torch CUDA build {torch.version.cuda}; CUDA available: {torch.cuda.is_available()}")
        if torch.cuda.is_available():
            print(f"GPU: {torch.cuda.get_device_name(0)}; bf16 supported: {torch.cuda.is_bf16_supported()}")
    except ImportError:
        pass
    try:
        print(subprocess.run(["nvidia-smi"], capture_output=True, text=True, timeout=30).stdout)
    except (OSError, subprocess.TimeoutExpired):
        print("nvidia-smi: not available")
    return 0


def check_plan(steps: list[Step]) -> list[str]:
    """Problems of the plan found without running it: the benchmark's arguments parse and the
    Hydra overrides of ``fit`` and ``eval`` compose."""
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "tools"))
    import bench_speed

    from rfmpose.cli import compose_config

    problems = []
    for step in steps:
        try:
            if step.name.startswith("bench"):
                bench_speed.parse_args(step.command[2:])
            elif step.name in ("train", "eval"):
                cfg = compose_config(step.name.replace("train", "fit"), step.command[4:], check=step.command[4:])
                if step.name == "train" and cfg.trainer.accelerator != "gpu":
                    problems.append("train: trainer=gpu does not select the GPU")
        except (Exception, SystemExit) as exc:  # a parse error exits; a bad override raises
            problems.append(f"{step.name}: {type(exc).__name__}: {exc}")
    return problems


def run_step(step: Step, deadline: float, log_dir: Path) -> tuple[str, float]:
    """Run one step, streaming its output; returns ``(status, seconds)``."""
    left = deadline - time.monotonic()
    if left < min(step.limit_s, 30):
        return f"skipped ({left:.0f} s of the budget left)", 0.0
    env = {**os.environ, **step.env}
    if step.name != "install":
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    print(f"\n=== {step.name}: {shlex.join(step.command)}", flush=True)
    start = time.monotonic()
    with open(log_dir / f"{step.name}.log", "w", encoding="utf-8") as log:
        proc = subprocess.Popen(step.command, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        # the output is read as it comes, so the time limit is a timer that ends the step
        killed = threading.Event()
        timer = threading.Timer(min(step.limit_s, left), lambda: (killed.set(), proc.kill()))
        timer.start()
        try:
            for line in proc.stdout:
                print(line, end="", flush=True)
                log.write(line)
            code = proc.wait()
        finally:
            timer.cancel()
    seconds = time.monotonic() - start
    if killed.is_set():
        return f"timed out after {seconds:.0f} s", seconds
    return ("ok" if code == 0 else f"failed (exit {code})"), seconds


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dry-run", action="store_true", help="print and check the plan, run nothing")
    ap.add_argument("--out", help="output folder (default: $OUT, else ./gpu_recipe_out)")
    ap.add_argument("--budget-s", type=int, default=480, help="total time budget in seconds (default 480)")
    ap.add_argument("--train-steps", type=int, default=600, help="training steps (default 600)")
    ap.add_argument("--report-environment", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.report_environment:
        return report_environment()
    out = Path(args.out or os.environ.get("OUT") or "gpu_recipe_out").resolve()
    steps = plan(out, args.train_steps)
    print(f"GPU recipe: {len(steps)} steps, budget {args.budget_s} s, output {out}")
    for step in steps:
        extra = " ".join(f"{k}={v}" for k, v in step.env.items())
        print(f"  {step.name} (limit {step.limit_s} s): {extra + ' ' if extra else ''}{shlex.join(step.command)}")
    if args.dry_run:
        problems = check_plan(steps)
        for problem in problems:
            print(f"plan problem: {problem}")
        print("dry run: plan checked, nothing run" if not problems else "dry run: the plan has problems")
        return 1 if problems else 0
    out.mkdir(parents=True, exist_ok=True)
    deadline = time.monotonic() + args.budget_s
    results = [(step.name, *run_step(step, deadline, out)) for step in steps]
    print("\n=== summary")
    for name, status, seconds in results:
        print(f"  {name:<12} {status:<40} {seconds:6.0f} s")
    for name in ("bench_gpu.md", "bench_gpu_half.md", "bench_cpu.md"):
        if (out / name).is_file():
            print(f"\n--- {name}\n{(out / name).read_text(encoding='utf-8')}")
    return 0 if all(status in ("ok",) or name == "install" for name, status, _ in results) else 1


if __name__ == "__main__":
    sys.exit(main())
