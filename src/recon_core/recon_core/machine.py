"""What machine a measurement was made on, for model cards and benchmark records: the README
quotes numbers from more than one CPU, and a time means nothing without its machine."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def cpu_model(cpuinfo_path: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name from /proc/cpuinfo ("unknown" where there is none: platform's
    processor() is empty on Linux)."""
    try:
        for line in cpuinfo_path.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def describe_machine() -> str:
    """One line: CPU model, cores and architecture, e.g. "AMD EPYC 9B14, 2 cores (x86_64)"."""
    return f"{cpu_model()}, {os.cpu_count()} cores ({platform.machine()})"
