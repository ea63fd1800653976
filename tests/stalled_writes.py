"""Kill a process in the middle of writing a file.

:func:`install` (in the child) makes every file opened for writing under some folders stall
for good once it has been given ``STALL_AFTER`` bytes or characters, after flushing them and
printing ``stalled``: a slow disk, frozen half-way. Lightning's staging file in the system temp
folder and rfmpose's own files (named or anonymous) are all opened through Python's ``open``.
:func:`kill_when_stalled` (in the parent) runs such a child and SIGKILLs it there.
"""

from __future__ import annotations

import builtins
import io
import os
import signal
import subprocess
import sys
import threading
import time

STALL_AFTER = 1 << 20
HERE = os.path.dirname(os.path.abspath(__file__))


class _Stalling:
    """A file that passes writes through until ``STALL_AFTER``, then flushes and sleeps."""

    def __init__(self, f) -> None:
        self._f, self._written = f, 0

    def write(self, data):
        chunk = data if isinstance(data, str) else memoryview(data).cast("B")
        room = STALL_AFTER - self._written
        if len(chunk) < room:
            self._written += len(chunk)
            return self._f.write(data)
        self._f.write(chunk[:room])
        self._f.flush()
        print("stalled", flush=True)
        time.sleep(3600)
        raise AssertionError("not killed")

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return self._f.__exit__(*exc)


def _path_of(file) -> str:
    if isinstance(file, int):
        return os.readlink(f"/proc/self/fd/{file}")  # "/dir/#123 (deleted)" for an O_TMPFILE file
    return os.path.realpath(os.fsdecode(file))


def install(*folders: str) -> None:
    """Make writes to files under ``folders`` stall (see the module docstring)."""
    roots = [os.path.realpath(f) + os.sep for f in folders]
    real_open = io.open

    def stalling_open(file, mode="r", *args, **kwargs):
        f = real_open(file, mode, *args, **kwargs)
        if any(c in mode for c in "wax") and any(_path_of(file).startswith(r) for r in roots):
            return _Stalling(f)
        return f

    builtins.open = io.open = stalling_open


def child(code: str) -> str:
    """``code`` prefixed with the import of this module (for ``python -c``)."""
    return f"import sys; sys.path.insert(0, {HERE!r}); import stalled_writes\n{code}"


def kill_when_stalled(code: str, env: dict | None = None, timeout: float = 300) -> None:
    """Run ``python -c child(code)``, SIGKILL it once a write stalls, and wait for it.

    Raises:
        AssertionError: The child ended (or timed out) without stalling.
    """
    proc = subprocess.Popen([sys.executable, "-c", child(code)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    timer = threading.Timer(timeout, proc.kill)
    timer.start()
    stalled = False
    try:
        for line in proc.stdout:
            if line.strip() == "stalled":
                stalled = True
                proc.send_signal(signal.SIGKILL)
                break
        _, err = proc.communicate()
    finally:
        timer.cancel()
    assert stalled and proc.returncode == -signal.SIGKILL, (proc.returncode, err[-3000:])
