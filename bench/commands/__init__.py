"""The `bench` subcommands: each module parses its arguments and hands over to the layers
below (docs/architecture.md, "The layers"). `bench.cli` loads them and calls `register`.

`reports_usage_errors` is the one wrapper that turns a mistake in the arguments into one line
and exit status 2.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable

#: A model of a plug-in that is not loaded in this process: what to do about it.
PLUGIN_HINT = "load a model of your own with --model-file or its entry point"


def reports_usage_errors(*also: type[BaseException]) -> Callable:
    """Decorate a command (`func(args) -> int`): a `bench.serving.models.UsageError` (and
    any exception type in `also`) is printed as `error: MESSAGE` on stderr with exit status
    2; a KeyError (an unknown model) as its message and PLUGIN_HINT."""

    def decorate(command: Callable) -> Callable:
        @functools.wraps(command)
        def run(args) -> int:
            from bench.serving.models import UsageError

            try:
                return command(args)
            except (UsageError, *also) as err:
                print(f"error: {err}", file=sys.stderr)
            except KeyError as err:
                print(f"error: {err.args[0]} ({PLUGIN_HINT})", file=sys.stderr)
            return 2

        return run

    return decorate


__all__ = ["PLUGIN_HINT", "reports_usage_errors"]
