"""The `bench` command. Each area adds its own subcommands through `register(subparsers)`."""

from __future__ import annotations

import argparse
import importlib
import sys

# Modules that contribute subcommands, each with `register(subparsers)`; a subcommand sets
# `func` (called with the parsed args, returns an exit code).
_COMMAND_MODULES = (
    "bench.data.commands",  # bench data check|index|synth
    "bench.perf",  # bench list, bench perf models
    "bench.harness",  # bench run, bench time, bench ui
    "bench.tables",  # bench table N
    "bench.predict",  # bench register, bench predict
    "bench.server",  # bench server (shared MLflow tracking server)
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bench", description="visforce-bench: visual force-estimation benchmark suite"
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module_name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name != module_name:
                raise
            continue
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt as err:
        # SIGTERM / SIGHUP arrive as `bench.harness.Terminated` (a KeyboardInterrupt).
        terminated = type(err).__name__ == "Terminated"
        print("terminated" if terminated else "interrupted", file=sys.stderr)
        return 143 if terminated else 130


if __name__ == "__main__":
    sys.exit(main())
