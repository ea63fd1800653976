"""Shared constants and helpers of the viewer tests."""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import threading
import time

#: Candidates per object in the tiny runs.
K = 6
FAST = ["data.num_points=64", f"sampling.num_candidates={K}", "sampling.steps=2"]

URL = re.compile(r"rfmpose view: (http://\S+)")


def start_view(*args, timeout=60.0):
    """``rfmpose view ARGS`` in a child process (the real console script's code path); returns
    ``(process, url)`` once it printed its URL. Its stderr goes to a file and the rest of its
    stdout is read by a thread (:func:`view_output`), so that a chatty child never blocks on a
    full pipe."""
    import signal

    err = tempfile.TemporaryFile("w+")
    # Ctrl-C as in a terminal: a test run started in the background (`cmd &`) ignores SIGINT, and
    # a child would inherit that and never stop on stop_view's SIGINT.
    proc = subprocess.Popen([sys.executable, "-m", "rfmpose", "view", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=err, text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            err.seek(0)
            raise AssertionError(f"rfmpose view exited with {proc.returncode}: {err.read()}")
        found = URL.search(line)
        if found:
            proc.rest = []
            proc.drain = threading.Thread(target=lambda: proc.rest.extend(proc.stdout), daemon=True)
            proc.drain.start()
            return proc, found.group(1)
    proc.kill()
    raise AssertionError("rfmpose view printed no URL")


def stop_view(proc):
    """Ctrl-C the child and wait for it."""
    import signal

    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def view_output(proc) -> str:
    """What a stopped :func:`start_view` child printed on stdout after its URL."""
    proc.drain.join(timeout=10)
    return "".join(proc.rest)
