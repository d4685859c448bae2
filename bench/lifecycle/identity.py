"""A run's identity: the three hashes the run cache files a configuration under.

A configuration's run is found by its configuration hash, which covers the configuration,
the dataset's content hash and the code version of its model (docs/architecture.md, "The run
cache"). `run_identity` computes the three once, for the harness before it trains, for the
tables when they check a committed row without training, and for `find_run`, the run
cache's lookup. Tests replace `prepare_data`, `code_version` or `find_run` here.
"""

from __future__ import annotations

from dataclasses import dataclass

from bench.lifecycle.fingerprint import code_version
from bench.recipe.config import RunConfig, config_hash
from bench.recipe.prepare import PreparedData, prepare_data
from bench.store.tracking import experiment_name, find_finished_run


@dataclass(frozen=True)
class RunIdentity:
    """What a run is filed under: its configuration hash, and the data content hash and
    code version that went into it."""

    config_hash: str
    data_hash: str
    code: str


def data_key(config: RunConfig) -> tuple:
    """What `prepare_data` of `config` depends on: configurations with the same key read the
    same prepared data (the seed and the training settings never change it), so a caller
    that identifies many runs prepares it once per key."""
    return (config.data, config.allow_gaps, config.target_stride, config.split,
            config.train_fraction)  # fmt: skip


def run_identity(config: RunConfig, data: PreparedData | None = None) -> RunIdentity:
    """The identity of `config`'s run, on `data` (prepared here, quietly, when not given)."""
    if data is None:
        data = prepare_data(config, progress=False)
    code = code_version(config.model)
    chash = config_hash(config, data_hash=data.content_hash, code=code)
    return RunIdentity(chash, data.content_hash, code)


def find_run(config: RunConfig, *, experiment: str | None = None):
    """The FINISHED run of `config` in `experiment` (default the profile's), or None: the
    run cache's lookup, never training."""
    import mlflow

    chash = run_identity(config).config_hash
    found = mlflow.get_experiment_by_name(experiment or experiment_name(config.profile))
    return None if found is None else find_finished_run(found.experiment_id, chash)


__all__ = ["RunIdentity", "find_run", "run_identity"]
