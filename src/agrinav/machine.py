"""The machine a benchmark or run was measured on, for provenance in reports and docs."""

from __future__ import annotations

import os
import platform


def machine_description() -> str:
    """CPU model, core count, OS and Python version, e.g. ``AMD EPYC, 2 CPUs, Linux, Python 3.11.7``."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} CPUs, {platform.system()}, Python {platform.python_version()}"
