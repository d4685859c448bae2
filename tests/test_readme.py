"""Every `bench` command of README.md's ```bash blocks, run as a reader runs it (slow).

The commands are read from the README, so a new example is covered without a line changed
here. They run in the README's order, in one temporary folder holding one tracking store and
cache (so a run trained by one command is reused by the next), and each must exit 0. The
folder starts as a copy of the trained smoke store (`trained_store`, tests/stores.py), so a
table whose runs it holds is rendered, not trained again; what it does not hold is trained
by the command. Each command runs in this process through `bench.cli.main` (what the
installed `bench` script calls; the entry point's own exit statuses are tested in the
faults tier, tests/test_faults_runs.py and tests/test_faults_data.py), except the serving
commands, which run in a process of their own so that they can be stopped with a signal.
What a command needs is made first:

- the README's other code blocks whose first line names a file (`# my_model.py`);
- a video (`--video`) or a force log (`--forces`, with the `--time-column` and
  `--force-column` it names) that does not exist: a generated recording of a press;
- `RUN_ID`: the run that the last `bench run` before it trained;
- the committed table that `bench table N --check` reads: `bench table N` makes it first.

Profiles: a `bench run` or `bench table` line that names no profile gets `--profile smoke`,
where it would train the quick profile (hours here). The quick profile's committed tables
(`--profile quick`, `results/quick/...`) are the smoke profile's here, for the same reason.
Paths under /tmp/ are taken into the temporary folder. A command that serves (`bench ui`,
`bench server`) gets a free `--port` and one worker (`--workers 1`: MLflow's default of 4
costs a start each), must answer there, and is stopped with SIGTERM: it exits 0 and leaves
nothing serving.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
import signal
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pandas as pd
import pytest
from postgres import free_port  # tests/postgres.py

README = Path(__file__).resolve().parent.parent / "README.md"
#: A fenced code block: its language and its text.
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.MULTILINE | re.DOTALL)
#: Subcommands that train or read a profile's runs, and subcommands that serve until stopped.
PROFILED, SERVING = {"run", "table"}, {"ui", "server"}
SMOKE, QUICK = "smoke", "quick"
#: What `bench run` prints of the run it trained or reused.
RUN_LINE = re.compile(r"^run ([0-9a-f]{32}) FINISHED", re.MULTILINE)
SERVER_WAIT = 180  # seconds for a server to answer


def code_blocks(language: str) -> list[str]:
    return [text for lang, text in FENCE.findall(README.read_text()) if lang == language]


def readme_commands() -> list[list[str]]:
    """The `bench` command lines of the ```bash blocks, continuation lines joined and comments
    dropped, as argument lists."""
    commands = []
    for block in code_blocks("bash"):
        for line in block.replace("\\\n", " ").splitlines():
            argv = shlex.split(line, comments=True)
            if argv[:1] == ["bench"]:
                commands.append(argv)
    return commands


def readme_files() -> dict[str, str]:
    """The README's other code blocks that name their file on the first line (`# NAME`)."""
    files = {}
    for language in ("python", "toml"):
        for text in code_blocks(language):
            first = text.splitlines()[0]
            if re.fullmatch(r"# [\w.-]+\.\w+", first):
                files[first[2:]] = text
    return files


def subcommand(argv: list[str]) -> list[str]:
    """The words naming the command (`["table", "1"]`, `["runs", "export"]`), after `bench`
    and its global `--model-file PATH`."""
    words, rest = [], argv[1:]
    while rest and rest[0] == "--model-file":
        rest = rest[2:]
    for word in rest:
        if word.startswith("-"):
            break
        words.append(word)
    return words


def option(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


# --------------------------------------------------------------------------- a recording

FPS, FRAMES, SIZE, OFFSET = 30, 300, 64, 0.4  # video time = force time + OFFSET


def press_force(t: np.ndarray) -> np.ndarray:
    """Newtons at video time t: a press that advances outside two pauses, so the motion
    energy has a shape that only the right shift of the force log matches."""
    held = sum(np.clip(t - start, 0, end - start) for start, end in ((2.0, 3.0), (6.0, 6.5)))
    return 2 + 1.5 * np.sin(2 * np.pi * 0.4 * (t - held))


def write_video(path: Path) -> None:
    """FRAMES frames of a bright square whose side follows `press_force`."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (SIZE, SIZE))
    assert writer.isOpened(), path
    centre = np.arange(SIZE) + 0.5 - SIZE / 2
    for force in press_force(np.arange(FRAMES) / FPS):
        half = (12 + 8 * (force - 2)) / 2
        cover = np.clip(half - np.abs(centre) + 0.5, 0, 1)
        image = (40 + 200 * np.outer(cover, cover)).round().astype(np.uint8)
        writer.write(np.repeat(image[:, :, None], 3, axis=2))
    writer.release()


def write_force_log(path: Path, time_column: str, force_column: str) -> None:
    """The press at 1 kHz on the load cell's clock, covering the video and 6 s either side."""
    video_time = np.arange(-6.0, FRAMES / FPS + 6.0, 0.001)
    rows = (f"{t - OFFSET:.6f},{f:.6f}" for t, f in zip(video_time, press_force(video_time)))
    path.write_text(f"{time_column},{force_column}\n" + "\n".join(rows) + "\n")


# --------------------------------------------------------------------------- running them


@dataclass
class Reader:
    """The reader's folder and what their commands printed so far."""

    root: Path
    run_id: str | None = None  # the run the last `bench run` printed
    committed_table1: pd.DataFrame | None = None  # results/smoke/table1.csv when exported
    seconds: list[tuple[str, float]] = field(default_factory=list)

    def bench(self, argv: list[str], **popen) -> list[str]:
        """The process that runs `argv` (`bench ...`): the console script beside this
        interpreter, as a shell would find it."""
        script = Path(sys.executable).with_name("bench")
        start = [str(script)] if script.exists() else [sys.executable, "-m", "bench"]
        return [*start, *argv[1:]]

    def run(self, argv: list[str]) -> SimpleNamespace:
        """`argv` run in this process as the `bench` script runs it: `bench.cli.main` on its
        arguments, in the reader's folder; its exit status and what it printed."""
        from bench.cli import main

        started = time.monotonic()
        out, err = io.StringIO(), io.StringIO()
        assert Path.cwd().resolve() == self.root.resolve(), (
            "the reader's folder is the test's cwd (`store`)"
        )
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(argv[1:])
            except SystemExit as exit_:  # argparse's own exits
                code = exit_.code if isinstance(exit_.code, int) else 1
        done = SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())
        self.seconds.append((shlex.join(argv), time.monotonic() - started))
        assert done.returncode == 0, (
            f"{shlex.join(argv)} exited {done.returncode}\n"
            f"{done.stdout[-4000:]}\n{done.stderr[-4000:]}"
        )
        found = RUN_LINE.findall(done.stdout)
        if subcommand(argv)[:1] == ["run"] and found:
            self.run_id = found[-1]
        return done

    def serve(self, argv: list[str]) -> None:
        """Start a serving command, wait until its port answers, stop it with SIGTERM."""
        port = int(option(argv, "--port"))
        log = self.root / f"{subcommand(argv)[0]}-{port}.log"
        with log.open("w") as out:
            server = subprocess.Popen(self.bench(argv), cwd=self.root, env=_env(), stdout=out,
                                      stderr=subprocess.STDOUT)  # fmt: skip
        try:
            _wait_until_it_answers(server, port, log)
        finally:
            server.send_signal(signal.SIGTERM)
            code = server.wait(timeout=60)
        assert code == 0, f"{shlex.join(argv)} exited {code} on SIGTERM\n{log.read_text()[-3000:]}"
        assert not _answers(port), f"{shlex.join(argv)} left a server on port {port}"


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1"}


def _answers(port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=5) as reply:
            return reply.status == 200
    except OSError:
        return False


def _wait_until_it_answers(server: subprocess.Popen, port: int, log: Path) -> None:
    deadline = time.monotonic() + SERVER_WAIT
    while not _answers(port):
        if server.poll() is not None or time.monotonic() > deadline:
            raise AssertionError(f"nothing answered on port {port}:\n{log.read_text()[-3000:]}")
        time.sleep(0.5)


def as_run_here(argv: list[str], reader: Reader) -> list[str]:
    """`argv` with the substitutions of the module docstring, its inputs made."""
    root = str(reader.root)
    argv = [root + word if word.startswith("/tmp/") else word for word in argv]
    argv = [word.replace(f"results/{QUICK}/", f"results/{SMOKE}/") for word in argv]
    argv = [SMOKE if before == "--profile" and word == QUICK else word
            for before, word in zip(["", *argv], argv)]  # fmt: skip
    if "RUN_ID" in argv:
        assert reader.run_id, f"{shlex.join(argv)}: no `bench run` before it printed a run"
        argv = [reader.run_id if word == "RUN_ID" else word for word in argv]
    command = subcommand(argv)
    if command[:1] and command[0] in PROFILED and "--profile" not in argv:
        argv = [*argv, "--profile", SMOKE]
    if command[:1] and command[0] in SERVING and "--port" not in argv:
        argv = [*argv, "--port", str(free_port())]
    if command[:1] and command[0] in SERVING and "--workers" not in argv:
        argv = [*argv, "--workers", "1"]  # one request at a time; each worker costs a start
    _make_inputs(argv, reader)
    return argv


def _make_inputs(argv: list[str], reader: Reader) -> None:
    video, forces = option(argv, "--video"), option(argv, "--forces")
    if video and not (reader.root / video).exists():
        write_video(reader.root / video)
    if forces and not (reader.root / forces).exists():
        columns = option(argv, "--time-column") or "t", option(argv, "--force-column") or "fz"
        write_force_log(reader.root / forces, *columns)
    command = subcommand(argv)
    if command[:1] == ["table"] and "--check" in argv:
        profile = option(argv, "--profile")
        if not (reader.root / "results" / profile / f"table{command[1]}.csv").exists():
            reader.run(["bench", "table", command[1], "--profile", profile])


# --------------------------------------------------------------------------- what they wrote


def _table(reader: Reader, name: str) -> pd.DataFrame:
    path = reader.root / "results" / SMOKE / f"{name}.csv"
    return pd.read_csv(path, dtype={"key": str}).set_index("key")


def check_output(argv: list[str], done: subprocess.CompletedProcess, reader: Reader) -> None:
    """What some commands must have written, beyond exiting 0."""
    command = subcommand(argv)
    if command == ["table", "5"]:
        assert _table(reader, "table5")["status"].tolist() == ["finished"] * 6
    elif command == ["table", "1"] and "--split" in argv:  # the grouped split: 9 rows trained
        frame = _table(reader, "table1_grouped")
        assert frame["status"].tolist() == ["finished"] * 9
    elif command == ["table", "holdout"]:
        # The smoke data has one light, 550 lux: the 9 light rows are skipped with the reason
        # (no 350 or 750 lux; holding out 550 leaves nothing to train on), the 12 object rows
        # train.
        frame = _table(reader, "tableholdout")
        skipped = frame.index[frame["status"] == "skipped"]
        assert sorted(skipped) == sorted(k for k in frame.index if "-lux" in k)
        assert len(skipped) == 9 and len(frame) == 21
        assert (frame.drop(skipped)["status"] == "finished").all()
        data = "synthetic:smoke:seed0"
        assert frame.loc["resnet50-lux350", "error"] == (
            f"no condition with lux=350 in {data} (lux values present: 550)"
        )
        assert frame.loc["resnet50-lux550", "error"] == (
            f"holding out lux=550 leaves nothing to train on: every condition of {data} has it"
        )
    elif command == ["table", "1"] and "--check" in argv:
        assert "every row is current" in done.stdout
        assert all(f"  {key}: current" in done.stdout for key in "abcdefghi"), done.stdout
    elif command == ["table", "1"] and "--from" in argv:
        # Rendered from the export in a temporary store: the committed table's runs and numbers.
        again, committed = _table(reader, "table1"), reader.committed_table1
        columns = ["run_ids", "rmse", "mae", "mse", "r2"]
        assert again[columns].equals(committed[columns])
    elif command == ["runs", "export"]:
        index = pd.read_csv(reader.root / "results" / SMOKE / "runs" / "index.csv")
        assert len(index) > 0 and set(index["status"]) == {"FINISHED"}
        reader.committed_table1 = _table(reader, "table1")
    elif command == ["data", "import"]:
        out = reader.root / option(argv, "--out")
        (condition,) = [p for p in out.iterdir() if p.is_dir()]
        assert len(list(condition.glob("*.jpg"))) > 0
    elif command == ["predict"] and option(argv, "--out"):
        trace = pd.read_csv(reader.root / option(argv, "--out"))
        assert len(trace) > 0


@pytest.mark.slow
def test_every_bench_command_of_the_readme_runs_as_written(trained_store, registry_guard):
    store = trained_store
    reader = Reader(store)
    for name, text in readme_files().items():
        (store / name).write_text(text)
    for argv in readme_commands():
        argv = as_run_here(argv, reader)
        if subcommand(argv)[:1] and subcommand(argv)[0] in SERVING:
            reader.serve(argv)
        else:
            check_output(argv, reader.run(argv), reader)
    slowest = sorted(reader.seconds, key=lambda item: -item[1])[:5]
    print("slowest README commands:", *(f"{s:6.1f} s  {c}" for c, s in slowest), sep="\n")


def test_the_readme_commands_are_found_with_what_they_need():
    """The parse the slow test relies on: every command found, the files they name given."""
    commands = readme_commands()
    lines = [shlex.join(argv) for argv in commands]
    assert "bench ui" in lines and "bench list" in lines
    assert "bench data import --video run1.mp4 --forces loadcell.csv --time-column t " \
        "--force-column fz --object sponge --angle 10 --lux 550 --offset auto " \
        "--out my_dataset" in lines  # fmt: skip
    assert all(not any(word.startswith("#") for word in argv) for argv in commands)
    files = readme_files()
    assert {"my_model.py", "my_table.toml"} <= set(files)
    for argv in commands:
        for name in (option(argv, "--model-file"), option(argv, "--rows")):
            assert name is None or name in files, shlex.join(argv)
    # RUN_ID always follows a `bench run`, and a served command is known to serve.
    first_run = next(i for i, argv in enumerate(commands) if subcommand(argv)[:1] == ["run"])
    assert all(i > first_run for i, argv in enumerate(commands) if "RUN_ID" in argv)
    assert subcommand(["bench", "--model-file", "m.py", "table", "--rows", "t"]) == ["table"]
