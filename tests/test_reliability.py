"""A run left RUNNING by a process that is gone is marked KILLED by the next run of its
configuration (slow). How runs end under signals, races, bad values, a full disk or a
server that stops, tried with real processes and counted before and after, is the faults
tier (tests/test_faults_runs.py, tests/test_faults_data.py, `nox -s faults`)."""

from __future__ import annotations

import socket

import pytest
from mlflow.tracking import MlflowClient

from bench.lifecycle import harness, identity

#: The model of runs that are not stopped part way: what ends them is tested, not their
#: network, and resnet50 trains a smoke step in a third of tdl_simplified's time
#: (docs/testing.md, "Which model a test trains").
CHEAP = "resnet50"


@pytest.mark.slow
def test_a_dead_running_run_is_marked_by_the_next_run(store):
    config = harness.resolve_config(CHEAP, profile="smoke")
    chash = identity.run_identity(config).config_hash
    client = MlflowClient()
    exp_id = harness.experiment_id("visforce-smoke")
    ghost = client.create_run(exp_id, tags={"bench.config_hash": chash, "bench.pid": "999999",
                                            "bench.host": socket.gethostname()})  # fmt: skip
    harness.run(config, progress=False)
    assert client.get_run(ghost.info.run_id).info.status == "KILLED"
