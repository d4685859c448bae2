"""The CPU kernels a run computes with: a setting of its configuration (`cpu_isa`), put in
force before torch loads (docs/architecture.md, "Reproducing a run").

ATen chooses one of its kernel sets by the CPU's vector width (DEFAULT, AVX2, AVX512) and
oneDNN its own (AVX2 up to AMX). A wider kernel sums in another order, so one seeded run
trained on an AVX-512 host ends elsewhere than on an AVX2 host: the quick resnet50 at seed 0
reached test R2 0.8346 with AVX-512 kernels and 0.8207 with AVX2 ones, more than its row's
spread over three seeds. Each library reads its limit from the environment once, when its
first kernel runs: `ATEN_CPU_CAPABILITY` and `ONEDNN_MAX_CPU_ISA`.

`cpu_isa` is therefore part of a run's configuration and of its hash:

- `avx2`: the common floor of x86-64 machines, which the committed profiles (smoke, quick)
  pin, so that their numbers come back on any of them;
- `avx512`: both libraries held to AVX-512 (a host without it refuses);
- `native`: whatever the host has; hashed with the host's capability (`hash_value`), so a
  native run is never taken for a pinned one, nor for a native run of another kind of CPU.

An ARM (aarch64) CPU has no AVX2: there is no floor it shares with x86-64, and a pinned
profile refuses there in one line; `--set cpu_isa=native` trains with its own kernels (ATen's
NEON or SVE set), as other runs than the committed ones.

`put_in_force` sets (or removes) the two variables for a setting. `bench` does it for every
command before anything imports torch (`bench.cli`), and every process the suite starts
inherits them: table jobs (their environment is exported again in their setup), torchrun
ranks, the tests' subprocesses. `verify` is asked before a run trains: the kernels this
process computes with must be those of its setting, else the run is refused in one line.
The GPU's own kernels are outside this setting: cuDNN picks algorithms by its own rules
(`torch.backends.cudnn.deterministic` is a separate switch, not set here).

Nothing here imports torch at module level.
"""

from __future__ import annotations

import functools
import os
import platform
import sys
from collections.abc import MutableMapping
from pathlib import Path

#: The accepted values of `cpu_isa`.
CPU_ISAS = ("avx2", "avx512", "native")
#: What the profiles whose results are committed pin: the x86-64 floor.
FLOOR = "avx2"
#: The variables the two libraries read their limits from.
VARIABLES = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA")
#: Each pinned setting's values of `VARIABLES` (`native`: both unset, the libraries' own
#: choice).
_PINNED = {
    "avx2": {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"},
    "avx512": {"ATEN_CPU_CAPABILITY": "avx512", "ONEDNN_MAX_CPU_ISA": "AVX512_CORE"},
}
#: ATen's name of each pinned set (`torch.backends.cpu.get_cpu_capability()`).
_ATEN = {"avx2": "AVX2", "avx512": "AVX512"}
#: The CPU flags (/proc/cpuinfo) ATen needs for each set (its `compute_cpu_capability`).
_NEEDS = {
    "AVX512": frozenset({"avx512f", "avx512bw", "avx512vl", "avx512dq", "fma"}),
    "AVX2": frozenset({"avx2", "fma"}),
}


class KernelError(ValueError):
    """A run's `cpu_isa` cannot hold in this process or on this CPU; the message is one line."""


@functools.lru_cache(maxsize=4)
def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str]:
    """The CPU's feature flags (x86 `flags`, ARM `Features`); empty where none are listed.
    Read once per process: every hash of a native run and every check asks for them."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip().lower() in ("flags", "features"):
            return frozenset(value.split())
    return frozenset()


def is_x86_64(machine: str | None = None) -> bool:
    return (machine or platform.machine()).lower() in ("x86_64", "amd64")


def host_capability(flags: frozenset[str] | None = None, machine: str | None = None) -> str:
    """The kernel set ATen chooses on this CPU when nothing holds it: AVX512, AVX2 or DEFAULT
    (on ARM, DEFAULT is its NEON set)."""
    flags = cpu_flags() if flags is None else flags
    if not is_x86_64(machine):
        return "DEFAULT"
    for capability in ("AVX512", "AVX2"):
        if _NEEDS[capability] <= flags:
            return capability
    return "DEFAULT"


def check_value(isa) -> None:
    if isa not in CPU_ISAS:
        raise KernelError(f"cpu_isa must be one of {', '.join(CPU_ISAS)}, got {isa!r}")


def environment(isa: str) -> dict[str, str | None]:
    """The values of `VARIABLES` that put `isa` in force (None: unset)."""
    check_value(isa)
    pinned = _PINNED.get(isa, {})
    return {name: pinned.get(name) for name in VARIABLES}


def hash_value(isa: str, capability: str | None = None, machine: str | None = None) -> str:
    """What the configuration hash holds for `isa`: the setting, and for `native` the
    host's kernel set too (`native:x86_64:AVX512`), since that is what computes it."""
    check_value(isa)
    if isa != "native":
        return isa
    capability = host_capability() if capability is None else capability
    return f"native:{(machine or platform.machine()).lower()}:{capability}"


def expected(isa: str, capability: str | None = None) -> str:
    """The kernels a run of `isa` records on this host (`in_force`'s form)."""
    check_value(isa)
    if isa == "native":
        capability = host_capability() if capability is None else capability
        return f"aten {capability}; onednn default"
    return f"aten {_ATEN[isa]}; onednn {_PINNED[isa]['ONEDNN_MAX_CPU_ISA']}"


def below_floor(isa: str, flags: frozenset[str] | None = None, machine: str | None = None):
    """Why this CPU cannot compute with `isa`'s kernels (one line), or None."""
    check_value(isa)
    if isa == "native":
        return None
    machine = machine or platform.machine()
    if not is_x86_64(machine):
        return (f"cpu_isa={isa} pins x86-64 kernels, and this CPU is {machine}: its runs "
                "cannot give the committed numbers; --set cpu_isa=native trains with its own "
                "kernels (other runs)")  # fmt: skip
    have = host_capability(flags, machine)
    if have == "DEFAULT" or (have == "AVX2" and isa == "avx512"):
        return (f"cpu_isa={isa}: this CPU has no {_ATEN[isa]} (ATen's best here: {have}); "
                "--set cpu_isa=native trains with its own kernels (other runs)")  # fmt: skip
    return None


def put_in_force(isa: str, environ: MutableMapping[str, str] | None = None) -> str | None:
    """Set (or remove) `VARIABLES` so that the torch this process loads computes with `isa`'s
    kernels; returns one line naming the values of the environment it overrode, or None.
    Raises KernelError (one line) for a CPU below `isa`."""
    environ = os.environ if environ is None else environ
    problem = below_floor(isa)
    if problem is not None:
        raise KernelError(problem)
    overridden = []
    for name, value in environment(isa).items():
        if environ.get(name) == value:
            continue
        if name in environ:
            overridden.append(f"{name}={environ[name]}")
        if value is None:
            del environ[name]
        else:
            environ[name] = value
    if not overridden:
        return None
    return (
        f"note: cpu_isa={isa} holds the kernels to {expected(isa)}; the environment's "
        f"{', '.join(overridden)} is overridden"
    )


def in_force() -> str:
    """The kernels this process computes with: ATen's capability (as torch reports it) and
    oneDNN's limit (`ONEDNN_MAX_CPU_ISA`; default: the best the CPU has)."""
    import torch

    onednn = os.environ.get("ONEDNN_MAX_CPU_ISA") or "default"
    return f"aten {torch.backends.cpu.get_cpu_capability()}; onednn {onednn}"


def verify(isa: str) -> None:
    """Refuse, in one line, a run of `isa` in a process whose kernels are others: torch
    loaded before the setting was put in force, or a CPU below it."""
    problem = below_floor(isa)
    if problem is not None:
        raise KernelError(problem)
    want, have = expected(isa), in_force()
    if have != want:
        pinned = " ".join(f"{k}={v}" for k, v in environment(isa).items() if v is not None)
        how = f"with {pinned} in its environment" if pinned else f"without {' or '.join(VARIABLES)}"
        raise KernelError(f"cpu_isa={isa} needs {want}, but this process computes with {have} "
                          f"(torch was loaded before the setting was put in force): start it "
                          f"through `bench`, or {how}")  # fmt: skip


def torch_loaded() -> bool:
    return "torch" in sys.modules


__all__ = [
    "CPU_ISAS", "FLOOR", "KernelError", "VARIABLES", "below_floor", "check_value", "cpu_flags",
    "environment", "expected", "hash_value", "host_capability", "in_force", "put_in_force",
    "torch_loaded", "verify",
]  # fmt: skip
