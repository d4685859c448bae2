"""Signals and server processes: how a run and a server stop when they are told to.

A training run and a server started by `bench ui` or `bench server` stop the same way on
SIGTERM and SIGHUP (what `timeout`, schedulers and `kill` send): as on Ctrl-C, through
`Terminated`, a KeyboardInterrupt. A server runs in its own process group and is stopped,
the whole group, however the command that started it ends, so no server is left behind.

Nothing here imports torch or the recipe: `bench server` starts without loading them.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import threading
import time


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP (what `timeout`, schedulers and `kill` send), handled as Ctrl-C."""


@contextlib.contextmanager
def signals_as_interrupt():
    """Turn SIGTERM and SIGHUP into `Terminated` inside the `with` block, then put the
    previous handlers back. Python delivers signals to the main thread only, so in another
    thread nothing is installed."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise Terminated(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


#: What an MLflow server started here runs without unless its environment asks for it:
#: MLflow 3's job runner (huey consumer processes, each importing MLflow, for GenAI scorers
#: and judges, which no bench command submits) costs a server about 4 s of CPU and of
#: start-up. A value already in the environment (or in `env`) wins.
SERVER_DEFAULTS = {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}


def server_environment(env: dict[str, str] | None = None) -> dict[str, str]:
    """The environment a server starts with: `SERVER_DEFAULTS`, this process's environment
    over them, and `env` over that."""
    return {**SERVER_DEFAULTS, **os.environ, **(env or {})}


@contextlib.contextmanager
def server_process_group(command: list[str], env: dict[str, str] | None = None):
    """`command` started as a server in its own process group (with `server_environment(env)`),
    stopped (the whole group) however the `with` block ends. SIGTERM and SIGHUP arrive as
    `Terminated`; the handlers are installed before the server starts, so a signal during
    its start still stops it."""
    with signals_as_interrupt():
        server = None
        try:
            server = subprocess.Popen(command, env=server_environment(env),
                                      start_new_session=True)  # fmt: skip
            yield server
        finally:
            if server is not None:
                _stop_process_group(server)


def _stop_process_group(process, grace: float = 10.0) -> None:
    """SIGTERM to the whole group of `process` (the server and its workers), then SIGKILL."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(process.pid, sig)
        except ProcessLookupError:
            return
        try:
            process.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            continue
        try:  # the leader is gone; workers of its group may still be stopping
            os.killpg(process.pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.5)
