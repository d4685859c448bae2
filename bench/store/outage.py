"""A run that outlives its tracking store going away for a while.

A tracking server that stops answering (stopped, restarted, its network gone) must not cost a
run its epochs. `EpochLog` writes each epoch's metrics to the run at its step; what the store
does not take is kept, in order and with the time it was measured, and written before the next
epoch's, so an outage of a few epochs loses nothing. `flush` at the end of training writes what
is still kept, or raises `StoreUnreachable`: the run then ends in a known state (RUNNING in a
store that cannot be told otherwise, its checkpoint kept; `bench runs --stale` marks it KILLED
once the store answers, and `--resume` finishes it). On `--resume`, `EpochLog.add_missing` puts
back the epochs the checkpoint holds and the store lacks.

Only an unreachable store is waited out (`is_unreachable`): a store that answers and refuses a
request (bad credentials, a bad value) raises at once, as before.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterable

#: Words of the errors MLflow's REST client raises when the server does not answer (after
#: its own retries: MLFLOW_HTTP_REQUEST_MAX_RETRIES, _BACKOFF_FACTOR, _TIMEOUT).
_UNREACHABLE_WORDS = ("Max retries exceeded", "Connection refused", "Connection aborted",
                      "Connection reset", "Read timed out", "Failed to establish a new connection",
                      "RemoteDisconnected")  # fmt: skip
#: Error codes of a server that answered: it is there, and its refusal is final.
_ANSWERED = {"UNAUTHENTICATED", "PERMISSION_DENIED", "INVALID_PARAMETER_VALUE",
             "RESOURCE_DOES_NOT_EXIST", "RESOURCE_ALREADY_EXISTS", "BAD_REQUEST"}  # fmt: skip


class StoreUnreachable(RuntimeError):
    """The tracking store did not answer: what could not be written, and where it is kept."""


def store_uri() -> str:
    return os.environ.get("MLFLOW_TRACKING_URI") or "the tracking store"


def is_unreachable(err: BaseException) -> bool:
    """Whether `err` says the tracking store did not answer (refused or dropped connection,
    a timeout, retries exhausted), as opposed to a store that answered with a refusal."""
    if isinstance(err, StoreUnreachable):
        return True
    try:
        import requests

        if isinstance(err, (requests.exceptions.ConnectionError, requests.exceptions.Timeout)):
            return True
    except ImportError:  # pragma: no cover - requests comes with mlflow
        pass
    if getattr(err, "error_code", None) in _ANSWERED:
        return False
    text = str(err)
    return type(err).__name__ in ("MlflowException", "RestException") and any(
        word in text for word in _UNREACHABLE_WORDS
    )


def first_line(err: BaseException, limit: int = 300) -> str:
    text = str(err).strip().splitlines()
    line = text[0] if text else type(err).__name__
    return line if len(line) <= limit else line[: limit - 3] + "..."


class EpochLog:
    """Each epoch's metrics, written to `run_id` at the epoch's step (`log`); what the store
    did not take is kept (`pending`) and written, oldest first, before anything newer.

    `client` is an `MlflowClient` (made on first use); `say` prints a warning, once per
    outage, that the metrics are kept."""

    def __init__(self, run_id: str, client=None, say: Callable[[str], None] | None = None):
        self.run_id, self._client = run_id, client
        self.say = say or (lambda text: print(text, file=sys.stderr, flush=True))
        self.pending: list[tuple[int, dict[str, float], int]] = []  # step, metrics, time (ms)
        self._down = False

    @property
    def client(self):
        if self._client is None:
            from mlflow.tracking import MlflowClient

            self._client = MlflowClient()
        return self._client

    def log(self, step: int, metrics: dict[str, float]) -> bool:
        """Keep `metrics` of `step` and write everything kept; whether the store took it."""
        self.pending.append((int(step), dict(metrics), int(time.time() * 1000)))
        return self.write()

    def write(self) -> bool:
        """Write what is kept, oldest first; False (and everything still kept) when the
        store does not answer. Any other error of the store is raised."""
        from mlflow.entities import Metric

        while self.pending:
            step, metrics, stamp = self.pending[0]
            batch = [Metric(key, float(value), stamp, step) for key, value in metrics.items()]
            try:
                self.client.log_batch(self.run_id, metrics=batch)
            except Exception as err:
                if not is_unreachable(err):
                    raise
                if not self._down:
                    self.say(f"warning: {store_uri()} did not answer ({first_line(err)}); "
                             f"epoch {step + 1}'s metrics are kept and written when it "
                             "answers again")  # fmt: skip
                self._down = True
                return False
            self.pending.pop(0)
            if self._down:
                self.say(f"{store_uri()} answers again: the kept epochs are written")
                self._down = False
        return True

    def flush(self) -> None:
        """Write what is kept, or raise `StoreUnreachable` naming the epochs still kept."""
        if not self.write():
            steps = ", ".join(str(step + 1) for step, _, _ in self.pending)
            raise StoreUnreachable(f"{store_uri()} did not answer: the metrics of epoch(s) "
                                   f"{steps} of run {self.run_id} could not be written")  # fmt: skip

    def add_missing(self, history: Iterable[dict], key: str = "val_loss") -> int:
        """Keep, to be written, every epoch record of `history` (a checkpoint's `{"epoch":
        step, metric: value, ...}`) whose step the run's `key` history lacks; how many."""
        logged = {m.step for m in self.client.get_metric_history(self.run_id, key)}
        queued = {step for step, _, _ in self.pending}
        added = 0
        for record in history:
            step = int(record["epoch"])
            if step in logged or step in queued:
                continue
            metrics = {k: float(v) for k, v in record.items() if k != "epoch"}
            self.pending.append((step, metrics, int(time.time() * 1000)))
            added += 1
        self.pending.sort(key=lambda item: item[0])
        return added


def end_run_or_keep(status: str, tags: dict[str, str] | None = None) -> bool:
    """`mlflow.end_run(status)` after setting `tags` on the active run; False, with the run
    left as the store last had it (RUNNING), when the store does not answer."""
    import mlflow

    active = mlflow.active_run()
    try:
        if tags:
            mlflow.set_tags(tags)
        mlflow.end_run(status)
        return True
    except Exception as err:
        if not is_unreachable(err):
            raise
        if mlflow.active_run() is not None:
            from mlflow.tracking import fluent

            fluent._active_run_stack.get().pop()  # the run is over here, whatever the store says
        _stop_system_metrics(active.info.run_id if active else None)
        return False


def _stop_system_metrics(run_id: str | None) -> None:
    """Stop the system-metrics thread of `run_id`, which MLflow stops in a successful
    `end_run`, without its last flush: that would wait out the retries of a store that is
    down, and a sample of CPU load is no result of the run."""
    try:
        from mlflow.tracking.fluent import run_id_to_system_metrics_monitor
    except ImportError:  # pragma: no cover - a later MLflow
        return
    monitor = run_id_to_system_metrics_monitor.pop(run_id, None) if run_id else None
    stop = getattr(monitor, "_shutdown_event", None)
    if stop is not None:
        stop.set()


__all__ = ["EpochLog", "StoreUnreachable", "end_run_or_keep", "first_line", "is_unreachable",
           "store_uri"]  # fmt: skip
