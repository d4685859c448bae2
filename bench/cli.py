"""The `bench` command. Each area adds its own subcommands through `register(subparsers)`.

`--model-file PATH` (repeatable) loads a file whose import registers models, for every
subcommand and anywhere on the command line (`bench --model-file m.py run --model mine`,
`bench run --model-file m.py --model mine`): `main` takes it out of the arguments before
argparse sees them, so no subcommand has to declare it. The files of the environment
variable `VISFORCE_MODEL_FILES` are loaded the same way, and the files given on the command
line are added to it, so that subprocesses find the same models.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

# Modules that contribute subcommands, each with `register(subparsers)`; a subcommand sets
# `func` (called with the parsed args, returns an exit code).
_COMMAND_MODULES = (
    "bench.commands.data",  # bench data check|index|synth|import
    "bench.commands.perf",  # bench list, bench perf models|train, bench time
    "bench.commands.run",  # bench run, bench runs [export|import], bench ui
    "bench.commands.table",  # bench table N
    "bench.commands.report",  # bench report (the results page)
    "bench.commands.study",  # bench study precision|fidelity|budget
    "bench.commands.predict",  # bench register, bench predict
    "bench.commands.export",  # bench export (ONNX / torch.export files of a run's model)
    "bench.commands.server",  # bench server (shared MLflow tracking server)
)


MODEL_FILE_OPTION = "--model-file"


def build_parser() -> argparse.ArgumentParser:
    # No abbreviations on the top level: `--model-f` must not pass for `--model-file`, which
    # `main` takes out of the arguments (it is declared here for `bench --help` only).
    parser = argparse.ArgumentParser(
        prog="bench",
        description="visforce-bench: visual force-estimation benchmark suite",
        allow_abbrev=False,
    )
    parser.add_argument(
        MODEL_FILE_OPTION,
        action="append",
        default=[],
        metavar="PATH",
        help="load models from a Python file (repeatable; also after the subcommand, and "
        "from the os.pathsep-separated list in $VISFORCE_MODEL_FILES)",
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


def split_model_files(argv: list[str]) -> tuple[list[str], list[str]]:
    """The `--model-file PATH` / `--model-file=PATH` values in `argv`, and `argv` without
    them. Everything after a bare `--` is left alone. Raises ValueError for an option
    without a path."""
    files: list[str] = []
    rest: list[str] = []
    tokens = iter(argv)
    for token in tokens:
        if token == "--":
            rest += [token, *tokens]
            break
        if token == MODEL_FILE_OPTION:
            path = next(tokens, None)
        elif token.startswith(MODEL_FILE_OPTION + "="):
            path = token.partition("=")[2]
        else:
            rest.append(token)
            continue
        if not path:
            raise ValueError(f"{MODEL_FILE_OPTION} needs a path to a Python file")
        files.append(path)
    return files, rest


def load_model_files(files: list[str]) -> None:
    """Load the files of `VISFORCE_MODEL_FILES`, then `files`; then put all of them, as
    absolute paths, in `VISFORCE_MODEL_FILES`, so subprocesses of this command load them
    too. Raises ModelFileError (naming the file) for a file that is missing or fails to
    import."""
    from bench import registry

    from_env = registry.model_files_from_env()
    for path in from_env:
        try:
            registry.load_model_file(path)
        except registry.ModelFileError as err:
            reason = f"{err.reason} (named in ${registry.MODEL_FILES_ENV})"
            raise registry.ModelFileError(path, reason) from err
    for path in files:
        registry.load_model_file(path)
    if files:  # every file loaded so far, the variable's own included, as absolute paths
        loaded = registry.loaded_model_files()
        os.environ[registry.MODEL_FILES_ENV] = os.pathsep.join(loaded)


def put_kernels_in_force(args: argparse.Namespace) -> str | None:
    """Put the CPU kernels of the command's runs in force before anything loads torch
    (`bench.recipe.kernels`): its `--set cpu_isa=...`, else its profile's. A command without a
    profile trains nothing and is left alone, and so is a process whose torch is already
    loaded (a run there is checked by `bench.recipe.kernels.verify` before it trains). Returns the
    one-line note of an overridden environment, or None; raises KernelError (one line) for a
    CPU below the setting."""
    from bench.recipe import kernels
    from bench.recipe.config import PROFILES, parse_sets

    profile = getattr(args, "profile", None)
    if profile not in PROFILES or kernels.torch_loaded():
        return None
    sets = getattr(args, "set", None)
    isa = parse_sets(sets if isinstance(sets, list) else None).get(
        "cpu_isa", PROFILES[profile].cpu_isa
    )
    return kernels.put_in_force(isa)


def main(argv: list[str] | None = None) -> int:
    """Run `bench ARGS...`; returns the exit status. The arguments are parsed before any
    model file is loaded: `--help` and a refused argument need no model, and loading one
    (or the registry) imports torch, which `bench --help` does without."""
    try:
        files, argv = split_model_files(list(sys.argv[1:] if argv is None else argv))
    except ValueError as err:
        print(f"bench: {err}", file=sys.stderr)
        return 2
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # --help (0), or a refused argument (2): argparse said why
        return exit_.code if isinstance(exit_.code, int) else 2
    try:
        note = put_kernels_in_force(args)
    except ValueError as err:  # bench.recipe.kernels.KernelError: a CPU below the run's kernels
        print(f"bench: {err}", file=sys.stderr)
        return 2
    if note:
        print(note, file=sys.stderr)
    try:
        load_model_files(files)
    except (ValueError, ImportError) as err:  # ImportError: bench.registry.ModelFileError
        print(f"bench: {err}", file=sys.stderr)
        return 2
    args.argv = argv  # the command as given (`bench run --nproc N` starts it again)
    try:
        return int(args.func(args) or 0)
    except Exception as err:  # a tracking server that refuses or is gone says so in one line
        from bench.store.auth import refusal
        from bench.store.outage import first_line, is_unreachable

        line = refusal(err)
        if line is not None:
            print(f"bench: {line}", file=sys.stderr)
            return 2
        if is_unreachable(err):
            print(f"bench: {first_line(err)}", file=sys.stderr)
            return 1
        raise
    except KeyboardInterrupt as err:
        # SIGTERM / SIGHUP arrive as `bench.lifecycle.processes.Terminated` (a KeyboardInterrupt).
        terminated = type(err).__name__ == "Terminated"
        print("terminated" if terminated else "interrupted", file=sys.stderr)
        return 143 if terminated else 130


def entry() -> None:
    """The `bench` command (and `python -m bench`): `main`, then its exit status.

    A command stopped by Ctrl-C, SIGTERM or SIGHUP has recorded everything by the time
    `main` returns (the run ended KILLED, its checkpoint and resume command written, any
    server stopped), so it leaves at once, streams flushed, without interpreter teardown:
    a library thread (torch, arrow) torn down mid-flight at exit could otherwise turn an
    orderly 143 or 130 into an abort.
    """
    code = main()
    if code in (130, 143):
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    entry()
