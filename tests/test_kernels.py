"""The CPU kernels of a run (`cpu_isa`, bench.recipe.kernels): part of its configuration, put in
force before torch loads, and refused in one line where they cannot hold."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace

import pytest

from bench.recipe import kernels
from bench.recipe.config import PROFILES, config_hash
from bench.recipe.kernels import KernelError

AVX2_FLAGS = frozenset({"sse4_2", "avx", "avx2", "fma"})
AVX512_FLAGS = AVX2_FLAGS | {"avx512f", "avx512bw", "avx512vl", "avx512dq"}


def test_the_committed_profiles_pin_the_x86_floor_and_paper_takes_the_hosts():
    assert (PROFILES["smoke"].cpu_isa, PROFILES["quick"].cpu_isa) == ("avx2", "avx2")
    assert PROFILES["paper"].cpu_isa == "native"


def test_atens_kernel_set_follows_the_cpus_flags():
    assert kernels.host_capability(AVX512_FLAGS, "x86_64") == "AVX512"
    assert kernels.host_capability(AVX512_FLAGS - {"avx512vl"}, "x86_64") == "AVX2"
    assert kernels.host_capability(AVX2_FLAGS - {"fma"}, "x86_64") == "DEFAULT"
    assert kernels.host_capability(frozenset({"asimd", "sve"}), "aarch64") == "DEFAULT"


def test_each_setting_is_two_variables():
    assert kernels.environment("avx2") == {"ATEN_CPU_CAPABILITY": "avx2",
                                           "ONEDNN_MAX_CPU_ISA": "AVX2"}  # fmt: skip
    assert kernels.environment("avx512") == {"ATEN_CPU_CAPABILITY": "avx512",
                                             "ONEDNN_MAX_CPU_ISA": "AVX512_CORE"}  # fmt: skip
    assert kernels.environment("native") == {"ATEN_CPU_CAPABILITY": None,
                                             "ONEDNN_MAX_CPU_ISA": None}  # fmt: skip
    with pytest.raises(KernelError, match="cpu_isa must be one of avx2, avx512, native, got 'sse'"):
        kernels.environment("sse")


def test_the_setting_wins_over_the_environment_and_says_so(monkeypatch):
    monkeypatch.setattr(kernels, "below_floor", lambda isa: None)
    env = {"ATEN_CPU_CAPABILITY": "avx512", "PATH": "/bin"}
    note = kernels.put_in_force("avx2", env)
    assert env == {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "PATH": "/bin"}
    assert note == ("note: cpu_isa=avx2 holds the kernels to aten AVX2; onednn AVX2; the "
                    "environment's ATEN_CPU_CAPABILITY=avx512 is overridden")  # fmt: skip
    assert kernels.put_in_force("avx2", env) is None  # already in force: nothing to say
    assert "onednn default" in kernels.put_in_force("native", env)
    assert env == {"PATH": "/bin"}


def test_a_cpu_below_the_setting_is_refused_in_one_line():
    old = kernels.below_floor("avx2", AVX2_FLAGS - {"avx2"}, "x86_64")
    assert old == ("cpu_isa=avx2: this CPU has no AVX2 (ATen's best here: DEFAULT); --set "
                   "cpu_isa=native trains with its own kernels (other runs)")  # fmt: skip
    assert "has no AVX512 (ATen's best here: AVX2)" in kernels.below_floor(
        "avx512", AVX2_FLAGS, "x86_64")  # fmt: skip
    arm = kernels.below_floor("avx2", frozenset({"asimd"}), "aarch64")
    assert arm.startswith("cpu_isa=avx2 pins x86-64 kernels, and this CPU is aarch64")
    assert "\n" not in arm and kernels.below_floor("native", frozenset(), "aarch64") is None
    assert kernels.below_floor("avx2", AVX512_FLAGS, "x86_64") is None


def test_the_hash_holds_the_setting_and_a_native_run_the_hosts_kernels(monkeypatch):
    from bench.lifecycle.harness import resolve_config

    config = resolve_config("resnet50", profile="smoke")
    assert config.cpu_isa == "avx2"
    pinned = config_hash(config, data_hash="d", code="c")
    native = replace(config, cpu_isa="native")
    hashes = {}
    for capability in ("AVX2", "AVX512"):
        monkeypatch.setattr(kernels, "host_capability", lambda *a, c=capability, **k: c)
        assert config_hash(config, data_hash="d", code="c") == pinned  # pinned: any host
        hashes[capability] = config_hash(native, data_hash="d", code="c")
    assert len({pinned, *hashes.values()}) == 3
    assert kernels.hash_value("native", "AVX512", "x86_64") == "native:x86_64:AVX512"


def _python(code: str, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**os.environ, **env}, timeout=300)  # fmt: skip


@pytest.mark.slow  # a process that loads torch: about 8 s
@pytest.mark.skipif(kernels.host_capability() == "DEFAULT", reason="a CPU without AVX2")
def test_bench_puts_the_setting_in_force_before_torch_loads():
    code = ("from bench.cli import build_parser, put_kernels_in_force\n"
            "args = build_parser().parse_args(['run', '--model', 'resnet50', '--profile', "
            "'smoke'])\n"
            "print(put_kernels_in_force(args))\n"
            "from bench.recipe import kernels; kernels.verify('avx2'); print(kernels.in_force())")  # fmt: skip
    done = _python(code, ATEN_CPU_CAPABILITY="default", ONEDNN_MAX_CPU_ISA="SSE41")
    assert done.returncode == 0, done.stderr
    note, in_force = done.stdout.strip().splitlines()
    assert note == ("note: cpu_isa=avx2 holds the kernels to aten AVX2; onednn AVX2; the "
                    "environment's ATEN_CPU_CAPABILITY=default, ONEDNN_MAX_CPU_ISA=SSE41 is "
                    "overridden")  # fmt: skip
    assert in_force == "aten AVX2; onednn AVX2"


@pytest.mark.slow  # a `bench run` process that prepares the data first: about 20 s
@pytest.mark.skipif(kernels.host_capability() == "DEFAULT", reason="a CPU without AVX2")
def test_a_run_in_a_process_whose_torch_has_other_kernels_is_refused_before_it_trains(store):
    # torch loaded first, under other kernels: `bench` cannot change them any more, and the
    # run is refused in one line before anything is trained or recorded.
    code = ("import torch, sys\nfrom bench.cli import main\n"
            "sys.exit(main(['run', '--model', 'resnet50', '--profile', 'smoke']))")  # fmt: skip
    done = _python(code, ATEN_CPU_CAPABILITY="default")
    assert done.returncode == 2, done.stderr
    (line,) = [x for x in done.stderr.splitlines() if x.startswith("error:")]
    assert line.startswith("error: cpu_isa=avx2 needs aten AVX2; onednn AVX2, but this process "
                           "computes with aten DEFAULT; onednn AVX2 (torch was loaded before")  # fmt: skip
    from mlflow.tracking import MlflowClient

    client = MlflowClient()
    ids = [e.experiment_id for e in client.search_experiments()]
    assert (client.search_runs(ids) if ids else []) == []


def test_table_jobs_get_the_kernels_in_their_environment_and_setup(tmp_path):
    from bench.tables.parallel import ParallelOptions, job_environment, make_executor

    env = job_environment(1, "avx2")
    assert (env["ATEN_CPU_CAPABILITY"], env["ONEDNN_MAX_CPU_ISA"]) == ("avx2", "AVX2")
    native = job_environment(1, "native")
    assert "ATEN_CPU_CAPABILITY" not in native and "ONEDNN_MAX_CPU_ISA" not in native
    executor = make_executor(ParallelOptions(jobs=1), tmp_path, native, 1)
    setup = executor.parameters["setup"]
    assert {"unset ATEN_CPU_CAPABILITY", "unset ONEDNN_MAX_CPU_ISA"} <= set(setup)
    executor = make_executor(ParallelOptions(jobs=1), tmp_path, env, 1)
    assert "export ATEN_CPU_CAPABILITY=avx2" in executor.parameters["setup"]


def test_check_tells_a_row_trained_with_other_kernels():
    from bench.tables.regeneration import other_kernels

    assert other_kernels("aten AVX2; onednn AVX2", "avx2") is None
    assert other_kernels("", "avx2") is None  # a table from before the column: by hash alone
    assert other_kernels("aten AVX512; onednn default", "avx2") == (
        "trained with other CPU kernels (aten AVX512; onednn default; cpu_isa=avx2 computes "
        "with aten AVX2; onednn AVX2)")  # fmt: skip


@pytest.mark.slow  # a job process that loads torch: about 7 s
@pytest.mark.skipif(kernels.host_capability() == "DEFAULT", reason="a CPU without AVX2")
def test_a_submitit_job_computes_with_the_tables_kernels_whatever_its_parent_has(
    tmp_path, monkeypatch
):
    from bench.tables.parallel import ParallelOptions, job_environment, make_executor

    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "default")  # the parent's environment says else
    executor = make_executor(ParallelOptions(jobs=1), tmp_path, job_environment(1, "avx2"), 1)
    job = executor.submit(kernels.in_force)
    assert job.result() == "aten AVX2; onednn AVX2"
