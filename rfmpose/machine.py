"""What machine a measurement ran on, for the benchmark scripts' output."""

from __future__ import annotations

import os
import platform


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo (or the platform's best guess)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def describe(device: str = "cpu") -> str:
    """One line: CPU model, cores, torch version and threads, and the device."""
    import torch

    text = (f"{cpu_model()}; {os.cpu_count()} logical cores; torch {torch.__version__}; "
            f"threads {torch.get_num_threads()}; device {device}")
    if device.startswith("cuda") and torch.cuda.is_available():
        text += f" ({torch.cuda.get_device_name(device)})"
    return text
