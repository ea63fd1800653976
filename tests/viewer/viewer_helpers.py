"""Shared constants and helpers of the viewer tests."""

from __future__ import annotations

import re
import subprocess
import sys
import time

#: Candidates per object in the tiny runs.
K = 6
FAST = ["data.num_points=64", f"sampling.num_candidates={K}", "sampling.steps=2"]

URL = re.compile(r"rfmpose view: (http://\S+)")


def start_view(*args, timeout=60.0):
    """``rfmpose view ARGS`` in a child process (the real console script's code path); returns
    ``(process, url)`` once it printed its URL."""
    proc = subprocess.Popen([sys.executable, "-m", "rfmpose", "view", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            raise AssertionError(f"rfmpose view exited with {proc.returncode}: {proc.stderr.read()}")
        found = URL.search(line)
        if found:
            return proc, found.group(1)
    proc.kill()
    raise AssertionError("rfmpose view printed no URL")


def stop_view(proc):
    """Ctrl-C the child and wait for it."""
    import signal

    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=60)  # the server's threads stop within a second idle, far slower on busy cores
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
