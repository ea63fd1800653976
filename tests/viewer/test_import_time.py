"""The viewer is an optional extra: importing rfmpose, its command line, every task's help,
inference with candidates and the candidates file never import viser (nor the viewer's browser
code)."""

from __future__ import annotations

import subprocess
import sys

VIEWER_ONLY = ("viser", "websockets", "rfmpose.viewer.app", "rfmpose.viewer.browser")

#: Each step runs after the previous ones in one interpreter, then prints what it imported of
#: VIEWER_ONLY (one line per step).
STEPS = {
    "import rfmpose and rfmpose.cli": "import rfmpose, rfmpose.cli",
    "every task's --help": ("import contextlib, io; from rfmpose.cli import main, TASKS\n"
                            "with contextlib.redirect_stdout(io.StringIO()):\n"
                            "    [main([t, '--help']) for t in TASKS]"),
    "an estimate with candidates": (
        "import numpy as np; from rfmpose import PoseEstimator; import rfmpose.tasks.predict, rfmpose.viewer.candidates; "
        "est = PoseEstimator.from_checkpoint(settings={'num_candidates': 4, 'steps': 2}); "
        "est.estimate(np.random.default_rng(0).normal(size=(200, 3)).astype('float32') * 0.05 + [0, 0, 1], "
        "'mug', return_candidates=True)"),
}


def test_rfmpose_its_cli_and_inference_do_not_import_viser():
    report = f"import sys; print(' '.join(m for m in {VIEWER_ONLY!r} if m in sys.modules) or '-')"
    code = "\n".join(f"{step}\n{report}" for step in STEPS.values())
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    imported = out.stdout.split("\n")[-len(STEPS) - 1:-1]
    assert dict(zip(STEPS, imported)) == {step: "-" for step in STEPS}
