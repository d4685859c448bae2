"""Facts of the machine a run is timed on: its cores, processor, load and device type, and
the libraries a run's numbers depend on beyond its configuration.

A timing is filed under them (`bench.lifecycle.speed`), and the cost model names them
(`bench.tables.cost`); every run records `library_versions` as a tag, beside the CPU kernels
it computed with (`bench.recipe.kernels.in_force`; `bench.lifecycle.harness`). Nothing here
imports torch at module level.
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


#: The distributions whose versions a run records: what computes, reads and writes its numbers.
LIBRARIES = ("torch", "torchvision", "numpy", "opencv-python-headless", "mlflow")


def library_versions() -> str:
    """`python X; name version; ...` of `LIBRARIES` (a missing one as "absent")."""
    from importlib import metadata

    found = [f"python {platform.python_version()}"]
    for name in LIBRARIES:
        try:
            found.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            found.append(f"{name} absent")
    return "; ".join(found)


def resolve_device_type(device: str) -> str:
    """ "cpu" or "cuda": the device type that `device` ("auto", "cpu", "cuda", "cuda:1")
    resolves to on this machine."""
    from bench.recipe.runtime import resolve_device

    return resolve_device(device).type


__all__ = [
    "LIBRARIES", "available_cores", "cpu_model", "library_versions",
    "load_average", "resolve_device_type",
]  # fmt: skip
