"""The faults tier's record and report: each fault's outcome and the store's counts around
it, written as the tier runs (`Recorder`, tests/conftest.py `fault_record`), and rendered as
`results/reliability.md` (`render`) by `nox -s faults`:

    python tests/faultreport.py RECORD REPORT

The record is JSON lines: the stamp (the code's commit when the tier started, the tracked
files that differed from it, the cores and the load average), one line per fault in the
order the faults ran, and a closing line (the wall time, the code's state at the end).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

from faultkit import BASELINE, MODEL_ARTIFACTS, REPO, RUN_ARTIFACTS, Result  # tests/faultkit.py

REPORT = REPO / "results" / "reliability.md"
#: The file the tier records its faults in, when set.
RECORD_ENV = "VISFORCE_FAULTS_RECORD"


def code_state() -> tuple[str, list[str]]:
    """(HEAD commit of the checkout under test, tracked files that differ from it), the
    report left out: it is what the tier rewrites."""

    def git(*argv: str) -> str:
        return subprocess.run(["git", *argv], cwd=REPO, capture_output=True, text=True,
                              check=True).stdout  # fmt: skip

    commit = git("rev-parse", "HEAD").strip()
    changed = [
        line[3:] for line in git("status", "--porcelain", "--untracked-files=no").splitlines()
    ]
    skip = str(REPORT.relative_to(REPO))
    return commit, [path for path in changed if path != skip]


class Recorder:
    """Each fault's outcome written to `path` as a JSON line as it ends, after a first line
    with the code's commit, and a last one (`close`) with the wall time and whether the code
    changed meanwhile. Without a path it writes nothing."""

    def __init__(self, path: str | None) -> None:
        self.path = Path(path) if path else None
        self.start = time.perf_counter()
        if self.path is not None:
            commit, dirty = code_state()
            self._write({"commit": commit, "dirty": dirty, "cores": os.cpu_count(),
                         "load": round(os.getloadavg()[0], 2)}, mode="w")  # fmt: skip

    def _write(self, line: dict, mode: str = "a") -> None:
        if self.path is not None:
            with self.path.open(mode, encoding="utf-8") as out:
                out.write(json.dumps(line) + "\n")

    def add(self, result: Result) -> None:
        trial = asdict(result.trial)
        self._write({"fault": result.name, **trial, "before": result.before.describe(),
                     "after": result.after.describe(), "lost": result.lost,
                     "seconds": round(result.seconds, 1)})  # fmt: skip

    def close(self) -> None:
        if self.path is not None:
            commit, dirty = code_state()
            self._write({"wall": round(time.perf_counter() - self.start, 1),
                         "ended": {"commit": commit, "dirty": dirty}})  # fmt: skip


def read_record(path: Path) -> tuple[dict, list[dict], dict | None]:
    """(the stamp, the faults in the order they ran, the closing line or None) of a record;
    ValueError naming the file and line of what is not one."""
    lines = []
    for number, text in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        try:
            lines.append(json.loads(text))
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: line {number} is not JSON ({err.msg})") from None
    if not lines or "commit" not in lines[0]:
        raise ValueError(f"{path}: line 1 is not the stamp of a faults tier's record")
    faults = [line for line in lines[1:] if "fault" in line]
    end = lines[-1] if len(lines) > 1 and "wall" in lines[-1] else None
    return lines[0], faults, end


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _handled(fault: dict) -> bool:
    return fault["ok"] and not fault["lost"]


def _section(index: int, fault: dict) -> list[str]:
    verdict = "handled" if _handled(fault) else "NOT handled"
    lost = "; ".join(fault["lost"]) if fault["lost"] else "nothing"
    return [
        f"### {index}. `{fault['fault']}`: {verdict}",
        "",
        f"- Done: {fault['did']}",
        f"- Expected: {fault['expected']}",
        f"- Observed: {fault['observed']} (expected outcome observed: "
        f"{'yes' if fault['ok'] else 'no'})",
        f"- Store before the fault: {fault['before']}",
        f"- Store after: {fault['after']}",
        f"- Lost (the comparison): {lost}",
        f"- Time: {fault['seconds']:.0f} s",
        "",
    ]


def _preamble(stamp: dict, end: dict | None) -> str:
    dirty = stamp["dirty"]
    state = f"`{stamp['commit']}`" + (f" **with uncommitted changes** ({', '.join(dirty)})"
                                      if dirty else "")  # fmt: skip
    changed = end is not None and end["ended"] != {"commit": stamp["commit"], "dirty": dirty}
    return (
        f"`nox -s faults` (tests/test_faults_*.py) on code commit {state}, stamped when the "
        f"tier started{'; the tree changed while it ran' if changed else ''}. Real `bench` "
        "processes (smoke profile, one thread each), each fault on a store of its own: a "
        f"copy of a store holding one FINISHED baseline run (`bench run {' '.join(BASELINE)}`"
        "), or a new store where the fault is about one. The store is counted just before "
        "the fault and after it: runs by state, metric values logged, artifact files (the "
        "force model's included), and every FINISHED run checked for its artifacts ("
        + ", ".join(RUN_ARTIFACTS)
        + ", the split manifest, a READY force model with "
        + " and ".join(MODEL_ARTIFACTS)
        + "). Lost is what the second count lacks against the first: a run, a state (other "
        "than a live run ending or an ended run resumed), a metric value, an artifact, a "
        "FINISHED run's value or file, a FINISHED run's required artifact, or the store "
        "opening. Handled: the expected outcome was observed and nothing was lost."
    )


def render(stamp: dict, faults: list[dict], end: dict | None) -> str:
    """The report of one run of the tier, as Markdown."""
    handled = sum(_handled(f) for f in faults)
    wall = (f"Wall time of the tier: {end['wall'] / 60:.1f} min ({end['wall']:.0f} s, the "
            f"baseline run included) on a {stamp['cores']}-core CPU, load average "
            f"{stamp['load']} when it started." if end else
            "The tier did not end: no wall time.")  # fmt: skip
    lines = [
        "# Reliability: faults tried from outside, and what each left",
        "",
        _preamble(stamp, end),
        "",
        f"**{handled} of {len(faults)} faults handled.** {wall}",
        "",
        "Not covered here: unreadable files (PermissionError) cannot be produced as root, who "
        "reads everything; the test suite covers them by making the read fail.",
        "",
        "| # | Fault | Handled | Store before | Store after | Lost |",
        "|---|---|---|---|---|---|",
    ]
    for i, f in enumerate(faults, 1):
        cells = [str(i), f"`{f['fault']}`", "handled" if _handled(f) else "**NOT handled**",
                 f["before"], f["after"], f"{len(f['lost'])} item(s)" if f["lost"]
                 else "nothing"]  # fmt: skip
        lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    lines += ["", "## The faults", ""]
    for i, f in enumerate(faults, 1):
        lines += _section(i, f)
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str]) -> int:
    """`python tests/faultreport.py RECORD REPORT`: the record rendered into REPORT. Exits 0
    when it holds at least one fault and every fault was handled, 1 otherwise."""
    if len(argv) != 2:
        print("usage: python tests/faultreport.py RECORD REPORT", file=sys.stderr)
        return 2
    record, report = Path(argv[0]), Path(argv[1])
    if not record.is_file():
        print(f"error: {record}: no such record (did the faults tier run?)", file=sys.stderr)
        return 2
    try:
        stamp, faults, end = read_record(record)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text(render(stamp, faults, end), encoding="utf-8")
    handled = sum(_handled(f) for f in faults)
    print(f"wrote {report}: {handled} of {len(faults)} faults handled")
    return 0 if faults and handled == len(faults) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
