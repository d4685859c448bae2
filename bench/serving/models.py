"""A trained run's force model, found and loaded: the rules every serving command shares.

- `UsageError`: a command-line argument that cannot be honoured; its message names the
  argument, and the commands exit 2 with it (`bench.commands.reports_usage_errors`).
- `known_run` / `finished_run`: the run an argument names, or a UsageError that says why it
  cannot serve (no such run; not FINISHED, with its state and `bench.error`).
- `logged_model_uri`: the run's logged `force_model` (`bench.force_model`);
  `load_model`: a pyfunc force model with the clip size its signature takes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class UsageError(Exception):
    """A command-line argument that cannot be honoured; the message names the argument."""


# --------------------------------------------------------------------------- the run and its model


def known_run(run_id: str, *, argument: str = "RUN_ID"):
    """The MLflow run `run_id`, or a UsageError naming `argument` and the store searched."""
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient

    from bench.store.tracking import open_store

    store = open_store()
    try:
        return MlflowClient().get_run(run_id)
    except MlflowException as err:
        raise UsageError(f"{argument} {run_id!r}: no such MLflow run in {store}") from err


def finished_run(run_id: str, *, argument: str = "RUN_ID", purpose: str = "is served"):
    """The FINISHED run `run_id`, or a UsageError naming `argument`: an unknown run, or a run
    that did not finish (its state and `bench.error`; only a FINISHED run `purpose`)."""
    run = known_run(run_id, argument=argument)
    if run.info.status != "FINISHED":
        raise UsageError(f"{argument}: {_unfinished(run)}: only a FINISHED run {purpose}")
    return run


def logged_model_uri(
    run_id: str, *, argument: str = "RUN_ID", purpose: str = "to predict with"
) -> str:
    """`models:/<model id>` of the force model that run `run_id` logged, or a UsageError
    naming `argument`: an unknown run, a run that did not finish (its state and
    `bench.error`), or a FINISHED run from before force models were logged."""
    from mlflow.tracking import MlflowClient

    from bench.force_model import MODEL_NAME

    run = finished_run(run_id, argument=argument, purpose=f"has a model {purpose}")
    client = MlflowClient()
    outputs = run.outputs.model_outputs if run.outputs else []
    for output in outputs or []:
        model = client.get_logged_model(output.model_id)
        if model.name == MODEL_NAME:
            return f"models:/{model.model_id}"
    raise UsageError(
        f"{argument} {run_id!r}: the run has no logged {MODEL_NAME!r} model (a run logged "
        "before bench.force_model existed has only model/state_dict.pt); train it again "
        "with `bench run ... --force`"
    )


def _unfinished(run) -> str:
    """`run X is FAILED (bench.error: ...)`: the state of a run that did not finish and,
    when it has one, the first line of its error (a traceback's last line is kept short)."""
    error = run.data.tags.get("bench.error", "").strip()
    shown = error.splitlines()[0] if error else ""
    if len(shown) > 200:
        shown = shown[:197] + "..."
    why = f" (bench.error: {shown})" if shown else ""
    return f"run {run.info.run_id} is {run.info.status}{why}"


@dataclass
class LoadedModel:
    """A pyfunc force model and the clip size its signature takes."""

    pyfunc: object
    uri: str
    window: int
    image_size: int

    def predict(self, clips: np.ndarray) -> np.ndarray:
        return np.asarray(self.pyfunc.predict(clips), dtype=np.float64).reshape(-1)


def load_model(uri: str, device: str, *, argument: str) -> LoadedModel:
    """Load a pyfunc force model; window and resolution come from its input signature
    (uint8 `(-1, 3, T, S, S)`). A URI that does not load is a UsageError naming `argument`."""
    import mlflow
    from mlflow.exceptions import MlflowException

    from bench.store.tracking import open_store

    open_store()
    try:
        model = mlflow.pyfunc.load_model(uri, model_config={"device": device})
    except (MlflowException, OSError) as err:
        raise UsageError(f"{argument} {uri}: cannot be loaded ({err})") from err
    schema = model.metadata.get_input_schema()
    shape = tuple(schema.inputs[0].shape) if schema is not None and schema.inputs else ()
    if len(shape) != 5 or shape[1] != 3 or shape[3] != shape[4]:
        raise UsageError(
            f"{argument} {uri}: not a force model (expected an input signature of uint8 "
            f"clips (-1, 3, T, S, S), got {shape or 'none'})"
        )
    return LoadedModel(model, uri, window=int(shape[2]), image_size=int(shape[3]))


__all__ = [
    "LoadedModel",
    "UsageError",
    "finished_run",
    "known_run",
    "load_model",
    "logged_model_uri",
]
