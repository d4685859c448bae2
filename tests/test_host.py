"""What a run records of the machine beyond its configuration (`bench.lifecycle.host`)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from importlib import metadata

import pytest
import torch

from bench.lifecycle import host
from bench.recipe import kernels


def test_cpu_kernels_names_atens_capability_and_onednns_limit(monkeypatch):
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    aten = torch.backends.cpu.get_cpu_capability()
    assert kernels.in_force() == f"aten {aten}; onednn default"
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    assert kernels.in_force() == f"aten {aten}; onednn AVX2"


@pytest.mark.slow  # 7.4 s (.ci/run at 8f58495): processes started with other kernels
@pytest.mark.skipif(torch.backends.cpu.get_cpu_capability() not in ("AVX2", "AVX512"),
                    reason="needs an x86-64 CPU with AVX2")  # fmt: skip
def test_cpu_kernels_follows_the_capability_aten_was_held_to():
    code = "from bench.recipe.kernels import in_force; print(in_force())"
    env = {**os.environ, "ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, check=True)  # fmt: skip
    assert done.stdout.strip() == "aten AVX2; onednn AVX2"


def test_library_versions_name_python_and_each_library_or_its_absence(monkeypatch):
    assert "opencv-python-headless" in host.LIBRARIES  # it encodes the synthetic frames
    monkeypatch.setattr(host, "LIBRARIES", ("torch", "numpy", "no-such-distribution-here"))
    assert host.library_versions() == (
        f"python {platform.python_version()}; torch {metadata.version('torch')}; "
        f"numpy {metadata.version('numpy')}; no-such-distribution-here absent"
    )
