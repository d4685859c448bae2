"""`bench runs diff BEFORE AFTER`: the same configurations in two exports, run by run.

After a change of the code, the runs trained before it (an export at an older commit, e.g.
`git archive <commit> results/quick/runs | tar -x -C /tmp/before`) and the runs trained after
it (`bench runs export --out ...`) are paired by what was asked of them: a run of AFTER goes
with the run of BEFORE in the same experiment whose params are equal (a setting that every
run of one side records and no run of the other, added or removed by the change, is left out
of the comparison). The configuration hash cannot pair them: it holds the code
fingerprint, which the change moved.

For each pair it prints the metrics asked (`test_r2` by default) before and after, their
difference, and whether they are the same float (the value as logged, to the last digit),
with the epochs trained and how each run stopped; a second check says whether the whole
validation-loss history is the same, i.e. the two trainings went the same way epoch by
epoch. Runs without a partner are listed. Both folders are read by
`bench.store.runs_io.read_export`, so a malformed export is refused naming its file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from bench.store.runs_io import ExportedRun, read_export

#: The history compared for "the same training": one value per epoch.
HISTORY = "val_loss"


@dataclass(frozen=True)
class Pair:
    """A run of BEFORE and the run of AFTER with the same experiment and params."""

    before: ExportedRun
    after: ExportedRun


def _key(run: ExportedRun, left_out: frozenset[str]) -> tuple:
    params = run.meta["params"]
    return (run.meta["experiment"],
            tuple(sorted((n, v) for n, v in params.items() if n not in left_out)))  # fmt: skip


def _one_sided(before: list[ExportedRun], after: list[ExportedRun]) -> frozenset[str]:
    """The params that every run of one side records and no run of the other: a setting
    added (or removed) by the change, which the older (newer) runs cannot have. A param that
    only some runs record (a model argument) is not one of them."""
    if not before or not after:
        return frozenset()
    sides = [[frozenset(run.meta["params"]) for run in runs] for runs in (before, after)]
    every = [frozenset.intersection(*names) for names in sides]
    some = [frozenset.union(*names) for names in sides]
    return (every[0] - some[1]) | (every[1] - some[0])


def pair_runs(
    before: list[ExportedRun], after: list[ExportedRun]
) -> tuple[list[Pair], list[ExportedRun], list[ExportedRun]]:
    """(pairs in AFTER's order, BEFORE's runs without a partner, AFTER's without one).

    Two runs pair when their experiments match and their params are the same, leaving out
    the params that every run of one side records and none of the other (`_one_sided`); any
    other param (a model argument such as `model_args.beta`) must match, absent included. Raises
    ValueError when one side holds two runs of one configuration: which of them to compare
    would be a guess.
    """
    left_out = _one_sided(before, after)
    sides = {}
    for side, runs in (("BEFORE", before), ("AFTER", after)):
        keyed: dict[tuple, ExportedRun] = {}
        for run in runs:
            key = _key(run, left_out)
            if key in keyed:
                raise ValueError(
                    f"{side}: runs {keyed[key].run_id} and {run.run_id} have the same "
                    f"experiment and params ({run.meta['run_name']}): export one of them"
                )
            keyed[key] = run
        sides[side] = keyed
    old, new = sides["BEFORE"], sides["AFTER"]
    pairs = [Pair(old[key], run) for key, run in new.items() if key in old]
    alone_before = [run for key, run in old.items() if key not in new]
    alone_after = [run for key, run in new.items() if key not in old]
    return pairs, alone_before, alone_after


def last_value(run: ExportedRun, key: str) -> float | None:
    """The metric's value at its last step (its latest record there), or None."""
    values = [(step, stamp, value) for name, value, step, stamp in run.metrics if name == key]
    return max(values)[2] if values else None


def history(run: ExportedRun, key: str = HISTORY) -> list[float]:
    """The metric's values in step order (the last record of each step)."""
    by_step: dict[int, tuple[int, float]] = {}
    for name, value, step, stamp in run.metrics:
        if name == key and (step not in by_step or stamp >= by_step[step][0]):
            by_step[step] = (stamp, value)
    return [by_step[step][1] for step in sorted(by_step)]


def same(first: float | None, second: float | None) -> bool:
    """The same float, NaN included (a run that logged NaN twice did the same thing)."""
    if first is None or second is None:
        return first is second
    return first == second or (math.isnan(first) and math.isnan(second))


def _epochs(run: ExportedRun) -> str:
    epochs = last_value(run, "epochs_trained")
    stopped = run.meta["tags"].get("bench.stopped_by", "?")
    return "?" if epochs is None else f"{epochs:.0f} {stopped}"


def _figure(value: float | None) -> str:
    return "—" if value is None else repr(value)


def diff_lines(before: Path, after: Path, metrics: tuple[str, ...] = ("test_r2",)) -> list[str]:
    """The Markdown report of `bench runs diff` (a summary line, a table, the unpaired)."""
    pairs, alone_before, alone_after = pair_runs(read_export(before), read_export(after))
    header = ["run (AFTER's name)", "epochs before", "epochs after"]
    for metric in metrics:
        header += [f"{metric} before", f"{metric} after", "difference", "same"]
    header.append(f"same {HISTORY} history")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    identical = 0
    for pair in sorted(pairs, key=lambda p: p.after.meta["run_name"]):
        cells = [pair.after.meta["run_name"], _epochs(pair.before), _epochs(pair.after)]
        all_same = True
        for metric in metrics:
            old, new = last_value(pair.before, metric), last_value(pair.after, metric)
            equal = same(old, new)
            all_same &= equal
            gap = "—" if old is None or new is None else f"{new - old:+.3g}"
            cells += [_figure(old), _figure(new), gap, "yes" if equal else "no"]
        trained_alike = history(pair.before) == history(pair.after)
        cells.append("yes" if trained_alike else "no")
        identical += all_same
        lines.append("| " + " | ".join(cells) + " |")
    summary = (f"{len(pairs)} run(s) paired; {identical} give the same {', '.join(metrics)} "
               f"to the last digit, {len(pairs) - identical} differ")  # fmt: skip
    out = [summary, "", *lines]
    for side, alone in (("BEFORE", alone_before), ("AFTER", alone_after)):
        if alone:
            names = ", ".join(sorted(run.meta["run_name"] for run in alone))
            out += ["", f"Only in {side} ({len(alone)}): {names}"]
    return out


def command(args) -> int:
    """`bench runs diff BEFORE AFTER [--metric KEY ...]`: 0, or 2 naming a malformed export."""
    import sys

    metrics = tuple(args.metric or ("test_r2",))
    try:
        print("\n".join(diff_lines(Path(args.before), Path(args.after), metrics)))
    except ValueError as err:
        print(f"bench runs diff: error: {err}", file=sys.stderr)
        return 2
    return 0
