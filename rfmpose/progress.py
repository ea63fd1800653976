"""Progress where the user waits: a tqdm bar on a terminal, periodic one-line reports elsewhere
(logs, pipes, notebooks' captured output), each with counts, elapsed time and time left."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import Any, TypeVar

T = TypeVar("T")

#: Seconds between the one-line reports when stderr is not a terminal.
REPORT_EVERY_S = 20.0


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s"


class LineProgress:
    """A tqdm-like counter that prints ``desc: n/total unit, elapsed, ~left`` every
    :data:`REPORT_EVERY_S` seconds and once at the end."""

    def __init__(self, total: int, desc: str, unit: str, stream: Any = None) -> None:
        self.total, self.desc, self.unit, self.n = int(total), desc, unit, 0
        self.stream = stream or sys.stderr
        self.start = self.last = time.monotonic()

    def line(self) -> str:
        """The current report."""
        elapsed = time.monotonic() - self.start
        left = elapsed / self.n * (self.total - self.n) if self.n else float("nan")
        rest = f", ~{_clock(left)} left" if self.n and self.n < self.total else ""
        units = self.unit + ("es" if self.unit.endswith(("s", "sh", "ch", "x")) else "s")
        return f"[rfmpose] {self.desc}: {self.n}/{self.total} {units}, {_clock(elapsed)} elapsed{rest}"

    def update(self, n: int = 1) -> None:
        """Count ``n`` more; report if the last report is old enough."""
        self.n += int(n)
        now = time.monotonic()
        if now - self.last >= REPORT_EVERY_S and self.n < self.total:
            self.last = now
            print(self.line(), file=self.stream, flush=True)

    def close(self) -> None:
        """The final report."""
        print(self.line(), file=self.stream, flush=True)


def progress(total: int, desc: str, unit: str, enabled: bool = True) -> Any:
    """A counter with ``update(n)`` and ``close()``: tqdm on a terminal, :class:`LineProgress`
    otherwise, or a silent one when not ``enabled``."""
    from tqdm import tqdm

    if enabled and not sys.stderr.isatty():
        return LineProgress(total, desc, unit)
    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, file=sys.stderr, leave=False)


def progress_bar(items: Iterable[T], desc: str, unit: str, enabled: bool = True,
                 total: int | None = None) -> Iterator[T]:
    """``items`` with a :func:`progress` counter over them."""
    items = list(items) if total is None else items
    bar = progress(len(items) if total is None else total, desc, unit, enabled)
    try:
        for item in items:
            yield item
            bar.update(1)
    finally:
        bar.close()
