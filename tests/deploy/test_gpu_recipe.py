"""The GPU recipe's dry run: the plan prints and every command parses and composes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_dry_run_checks_the_plan(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "tools" / "gpu_recipe.py"), "--dry-run", "--out", str(tmp_path)],
                         capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    for step in ("environment", "install", "bench_gpu", "bench_gpu_half", "train", "eval", "bench_cpu"):
        assert f"  {step} (limit" in out.stdout
    assert "--device cuda" in out.stdout and "trainer=gpu" in out.stdout and "fp32,bf16,fp16" in out.stdout
    assert "dry run: plan checked, nothing run" in out.stdout
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_a_bad_plan_fails_the_dry_run(tmp_path, monkeypatch, capsys):
    sys.path.insert(0, str(ROOT / "tools"))
    import gpu_recipe

    real_plan = gpu_recipe.plan

    def broken(out, steps):
        plan = real_plan(out, steps)
        next(step for step in plan if step.name == "train").command.append("trainer.max_stepz=3")  # a typo
        return plan

    monkeypatch.setattr(gpu_recipe, "plan", broken)
    assert gpu_recipe.main(["--dry-run", "--out", str(tmp_path)]) == 1
    assert "plan problem: train:" in capsys.readouterr().out


def test_steps_run_stream_and_are_summarised(tmp_path, monkeypatch, capsys):
    sys.path.insert(0, str(ROOT / "tools"))
    import gpu_recipe

    steps = [gpu_recipe.Step("hello", [sys.executable, "-c", "print('hello from a step')"], 60),
             gpu_recipe.Step("broken", [sys.executable, "-c", "raise SystemExit(3)"], 60),
             gpu_recipe.Step("slow", [sys.executable, "-c", "import time; time.sleep(30)"], 2)]
    monkeypatch.setattr(gpu_recipe, "plan", lambda out, train_steps: steps)
    assert gpu_recipe.main(["--out", str(tmp_path), "--budget-s", "120"]) == 1
    out = capsys.readouterr().out
    assert "hello from a step" in out and (tmp_path / "hello.log").read_text() == "hello from a step\n"
    summary = out.split("=== summary", 1)[1]
    assert "hello" in summary and "ok" in summary
    assert "failed (exit 3)" in summary and "timed out" in summary
    monkeypatch.setattr(gpu_recipe, "plan", lambda out, train_steps: steps[:1])
    assert gpu_recipe.main(["--out", str(tmp_path), "--budget-s", "10"]) == 1  # no budget left for it
    assert "skipped" in capsys.readouterr().out
