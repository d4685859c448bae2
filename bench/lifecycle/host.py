"""Facts of the machine a run is timed on: its cores, processor, load and device type.

A timing is filed under them (`bench.lifecycle.speed`), and the cost model names them
(`bench.tables.cost`). Nothing here imports torch at module level.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity), as `default_threads` counts."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def cpu_model() -> str:
    """The processor's model name (/proc/cpuinfo), else what `platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> float:
    """The 1-minute load average (0.0 where the system has none)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return 0.0


def resolve_device_type(device: str) -> str:
    """ "cpu" or "cuda": the device type that `device` ("auto", "cpu", "cuda", "cuda:1")
    resolves to on this machine."""
    from bench.runtime import resolve_device

    return resolve_device(device).type


__all__ = ["available_cores", "cpu_model", "load_average", "resolve_device_type"]
