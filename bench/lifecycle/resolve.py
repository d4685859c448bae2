"""A run's configuration from a command line: the profile's values, the model's tuned values
for that profile, then the command's.

`resolve_config` turns a model name, a profile and `--set key=value` pairs into a validated
`bench.recipe.config.RunConfig`, starting from `base_values`: the profile's values with the
model's tuned values on top (`bench.recipe.tuning`: the tuned file `bench study tuning`
writes), so that `--set` still wins. `changed_settings` compares a config with that same
base, the comparison behind a run's name and its resume command, so a tuned run's name and
resume command carry no `--set` of a tuned value (docs/architecture.md, "The run cache": a
model argument equal to its default is dropped, so it does not change the hash);
`resume_command` is the inverse of resolution, the command line that gives a config again.
"""

from __future__ import annotations

from pathlib import Path

from bench.data.reference import parse_reference, synthetic_reference
from bench.recipe.config import PROFILES, SETTABLE, RunConfig, profile_values, validate
from bench.recipe.tuning import tuned_values


def _split_sets(model: str, sets: dict, values: dict) -> dict:
    """Sort `--set` pairs into configuration keys (into `values`) and model arguments."""
    from bench.registry import model_arguments

    accepted = model_arguments(model)
    model_args = {}
    for key, value in sets.items():
        if key in SETTABLE:
            values[key] = value
        elif key in accepted:
            # A value equal to the model's default is no change: the same run, the same hash.
            if not same_value(value, accepted[key]):
                model_args[key] = value
        else:
            raise ValueError(
                f"unknown --set key {key!r}. Configuration keys: {', '.join(SETTABLE)}. "
                f"Arguments of {model}: {', '.join(accepted) or '(none)'}"
            )
    return model_args


def base_values(profile: str, model: str) -> dict:
    """The `RunConfig` values of a run of `model` at `profile` before its command line: the
    profile's (`profile_values`), then the model's tuned values for the profile, if any. A
    malformed tuned file raises `bench.recipe.tuning.TunedFileError` (a ValueError naming
    the file and the key)."""
    return {**profile_values(profile), **tuned_values(profile, model)}


def resolve_config(
    model: str,
    *,
    profile: str = "quick",
    data: str | None = None,
    window: int | None = None,
    split: str = "random",
    seed: int = 0,
    epochs: int | None = None,
    batch_size: int | None = None,
    sets: dict | None = None,
    device: str = "auto",
    num_workers: int = 0,
) -> RunConfig:
    """The full configuration of a run, validated before anything is trained.

    `sets` holds `--set key=value` pairs: keys of `RunConfig` (lr, train_fraction, augment,
    amp, ...) change the configuration; every other key is a model argument (alpha, beta,
    gamma, pathways, ...). The model is built once on the meta device so that an unknown key
    or an impossible setting fails here, with the model's own message. Precedence, lowest
    first: the profile, the model's tuned values for it (`base_values`), `window`, `epochs`
    and `batch_size`, then `sets`.
    """
    from bench.registry import create_model, get_entry

    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; known profiles: {', '.join(PROFILES)}")
    try:
        get_entry(model)
    except KeyError as err:
        raise ValueError(err.args[0]) from None
    values = base_values(profile, model)
    for key, value in (("window", window), ("epochs", epochs), ("batch_size", batch_size)):
        if value is not None:
            values[key] = value
    model_args = _split_sets(model, dict(sets or {}), values)
    data_value = (
        str(Path(data).expanduser().resolve())
        if data
        else synthetic_reference(PROFILES[profile].synth, values.get("data_seed", 0))
    )
    config = RunConfig(model=model, profile=profile, data=data_value, split=split, seed=seed,
                       model_args=model_args, device=device, num_workers=num_workers,
                       **values)  # fmt: skip
    validate(config)
    import torch

    try:
        with torch.device("meta"):
            create_model(model, **config.model_kwargs())
    except TypeError as err:
        raise ValueError(f"{model}: {err}") from None
    return config


def same_value(value, default) -> bool:
    """Whether `value` (from a command line) is `default`: numbers compare as numbers, a
    list as the tuple it stands for, and a bool only with a bool (True is not 1 here)."""
    if isinstance(default, bool) or isinstance(value, bool):
        return value is default
    if isinstance(default, (int, float)) and isinstance(value, (int, float)):
        return float(value) == float(default)
    if isinstance(default, tuple) and isinstance(value, (list, tuple)):
        return tuple(value) == default
    return value == default


def changed_settings(config: RunConfig, keys) -> dict:
    """The settings among `keys` (in their order) whose value in `config` differs from what
    its profile and its model's tuned values give (`base_values`): else RunConfig's default,
    with `threads` and `world_size` taken from this process where the profile sets none."""
    base = RunConfig(model=config.model, profile=config.profile, data=config.data,
                     split=config.split, seed=config.seed,
                     **base_values(config.profile, config.model))  # fmt: skip
    return {
        key: getattr(config, key)
        for key in keys
        if not same_value(getattr(config, key), getattr(base, key))
    }


#: Settings a resume command leaves out: `--window` and `--seed` are given as such, and the
#: device and the loader workers never change a run's hash.
_NOT_IN_RESUME = ("window", "seed", "device", "num_workers")


def resume_command(config: RunConfig, run_id: str) -> str:
    """The `bench run` command line that continues `run_id` (same configuration hash)."""
    import shlex

    words = ["bench", "run", "--model", config.model, "--profile", config.profile,
             "--window", str(config.window), "--split", config.split, "--seed", str(config.seed)]  # fmt: skip
    if parse_reference(config.data) is None:
        words += ["--data", config.data]
    keys = [key for key in SETTABLE if key not in _NOT_IN_RESUME]
    for key, value in changed_settings(config, keys).items():
        words += ["--set", f"{key}={value}"]
    words += [item for k, v in config.model_args.items() for item in ("--set", f"{k}={v}")]
    if config.world_size > 1:
        words += ["--nproc", str(config.world_size)]
    return shlex.join([*words, "--resume", run_id])
