"""What the MLflow UI shows of a run: its name, its dataset input, its description, and its
experiment's description (`describe_new_run`, which `bench.lifecycle.harness` calls once for
each new run)."""

from __future__ import annotations

import json
import sys
import time

from bench.lifecycle.resolve import changed_settings, resume_command
from bench.recipe.config import IN_RUN_NAME, PROFILES, RunConfig
from bench.recipe.prepare import PreparedData

#: MLflow's limit on run names (characters).
_MAX_RUN_NAME = 250


def differences(config: RunConfig) -> dict:
    """What sets this run apart from its profile: the model arguments, then every setting
    that differs from the profile's value (or RunConfig's default), and a split other than
    `random`. Window and seed are left out (the run name shows them), and so are the
    settings that never change a name's meaning (threads, device, workers, data): the keys
    of `bench.recipe.config.IN_RUN_NAME`."""
    changed = {**config.model_args, **changed_settings(config, IN_RUN_NAME)}
    if config.split != "random":
        changed["split"] = config.split
    return changed


def run_name(config: RunConfig) -> str:
    """`model-profile-wWINDOW-sSEED` and then `-key=value` for each difference from the
    profile, so that runs of one table (e.g. the Table 5 ablations) are told apart in the
    MLflow UI. A name over MLflow's limit keeps its first whole parts and ends with how
    many were left out and a hash of all of them, so two long names still differ."""
    import hashlib

    def text(value) -> str:
        if isinstance(value, (list, tuple)):
            return ",".join(map(str, value))
        return str(value).replace(" ", "")

    head = f"{config.model}-{config.profile}-w{config.window}-s{config.seed}"
    parts = [f"{key}={text(value)}" for key, value in differences(config).items()]
    name = "-".join([head, *parts])
    if len(name) <= _MAX_RUN_NAME:
        return name
    digest = hashlib.sha256(name.encode()).hexdigest()[:8]
    room = _MAX_RUN_NAME - 20  # room for the suffix "-+NNNmore-<digest>"
    kept, count = head[:room], 0
    for part in parts:
        if len(kept) + 1 + len(part) > room:
            break
        kept, count = f"{kept}-{part}", count + 1
    return f"{kept}-+{len(parts) - count}more-{digest}"


def log_dataset_input(dataset, context: str, content_hash: str, attempts: int = 4) -> None:
    """`mlflow.log_input`, tolerant of a racing run: two runs logging the same new dataset
    at once make the store's dataset insert collide (a unique-key error); the retry finds
    the dataset the other run created and only links it. A description never fails a run:
    after the last attempt the error is kept in the tag `bench.dataset_input_error`."""
    import mlflow

    for attempt in range(attempts):
        try:
            mlflow.log_input(dataset, context=context, tags={"bench.data_hash": content_hash})
            return
        except Exception as err:  # MlflowException / RestException from the store
            if attempt == attempts - 1:
                mlflow.set_tag("bench.dataset_input_error", f"{type(err).__name__}: {err}"[:500])
                print(f"warning: the dataset input was not logged ({err})", file=sys.stderr)
                return
            time.sleep(0.3 * (attempt + 1))


def describe_new_run(config: RunConfig, data: PreparedData, exp_id: str, run_id: str) -> None:
    """What the MLflow UI shows about a new run: its dataset as a run input (the runs
    table's Dataset column and filter; digest = the start of the content hash, as MLflow
    limits digests to 36 characters), its description, and the experiment's description
    when it has none yet (the experiment was just created by `run`)."""
    import mlflow
    from mlflow.data.dataset_source_registry import get_dataset_source_from_json
    from mlflow.data.meta_dataset import MetaDataset

    from bench.recipe.profiles_text import PROFILE_DESCRIPTIONS

    source = get_dataset_source_from_json(json.dumps({"uri": str(data.path)}), "local")
    dataset = MetaDataset(source, name=data.name, digest=data.content_hash[:16])
    log_dataset_input(dataset, config.split, data.content_hash)
    profile = PROFILES[config.profile]
    description = PROFILE_DESCRIPTIONS[profile.name]
    changed = ", ".join(f"`{k}={v}`" for k, v in differences(config).items()) or "nothing"
    mlflow.set_tag("mlflow.note.content", "\n".join([
        f"**{config.model}** on the **{profile.name}** profile ({description}).",
        "",
        f"- dataset: `{data.name}` (`{data.path}`), content hash `{data.content_hash}`",
        f"- split: `{config.split}` (manifest sha256 `{data.split_hash}`)",
        f"- seed: {config.seed}, window: {config.window}",
        f"- differs from the profile: {changed}",
        f"- resume: `{resume_command(config, run_id)}`",
    ]))  # fmt: skip
    client = mlflow.MlflowClient()
    tags = client.get_experiment(exp_id).tags
    # Plain text: the experiments list shows it unrendered.
    tag_experiment_once(client, exp_id, tags, "mlflow.note.content", (
        f"visforce-bench runs, created for the {profile.name} profile "
        f"({description}). One run per configuration (model and its arguments, "
        "window, split, seed, settings), each with its test metrics, timings, "
        "loss_curve.png (Figure 3), trace.png (Figure 4) and best weights. Tables are "
        f"built from its FINISHED runs: bench table N --profile {profile.name}."
    ))  # fmt: skip
    # The UI's classic training view.
    tag_experiment_once(client, exp_id, tags, "mlflow.experimentKind",
                         "custom_model_development")  # fmt: skip


def tag_experiment_once(client, exp_id: str, tags: dict, key: str, value: str) -> None:
    """Set the experiment's tag `key` unless its `tags` (read once by the caller) have it.
    Runs that start at once in a new experiment all find it untagged; on a shared store
    (PostgreSQL) all but the first then fail with a duplicate key. A loser reads the
    experiment again, finds the winner's tag and leaves it; an error that leaves the tag
    unset is raised."""
    from mlflow.exceptions import MlflowException

    if key in tags:
        return
    try:
        client.set_experiment_tag(exp_id, key, value)
    except MlflowException:
        if key not in client.get_experiment(exp_id).tags:
            raise
