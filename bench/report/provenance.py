"""The page's header: where its numbers come from (profile, data, commits, CPU, dates) and
whether each committed table is still current (`bench table N --check`, row by row)."""

from __future__ import annotations

import datetime as dt
import re
from collections.abc import Callable
from pathlib import Path

from bench.report.runs import ReportTable

#: `checker(number, split, seeds) -> {row key: "current" | "stale (...)"}`.
Checker = Callable[[str, str, int | None], dict[str, str]]


def check_table(results: Path, profile: str) -> Checker:
    """The tables' own check (`bench.tables.regeneration.check`, which trains nothing), read back per
    row; a table that cannot be checked gets one entry under "*", saying why. The paper's
    tables on the random split are checked in one call (`all`), which resolves the data once
    for all of them."""
    from bench.tables.declarations import PAPER_TABLES

    done: dict[tuple, dict[str, dict[str, str]]] = {}

    def checker(number: str, split: str, seeds: int | None) -> dict[str, str]:
        together = number in PAPER_TABLES and split == "random" and seeds is None
        which = "all" if together else number
        key = (which, split, seeds)
        if key not in done:
            done[key] = _run_check(which, results, profile, split, seeds)
        files = done[key]
        if "*" in files:
            return files["*"]
        stem = next((s for s in files if re.fullmatch(rf"table{number}(_.*)?", s)), None)
        return files.get(stem, {"*": "not checked (no such file)"})

    return checker


def _run_check(which: str, results: Path, profile: str, split: str,
               seeds: int | None) -> dict[str, dict[str, str]]:  # fmt: skip
    """{file stem: {row key: text}} of one `check` call; {"*": {"*": why}} if it failed."""
    from bench.tables.regeneration import check

    lines: list[str] = []
    try:
        check(which, profile=profile, seeds=seeds, split=split, out_dir=results,
              say=lines.append)  # fmt: skip
    except Exception as err:  # the page still shows the table, marked unchecked
        return {"*": {"*": f"not checked ({type(err).__name__}: {err})"}}
    found: dict[str, dict[str, str]] = {}
    current: dict[str, str] = {}
    for line in lines:
        row = re.fullmatch(r"  (?P<key>[^:]+): (?P<text>.*)", line)
        if row and current is not None:
            current[row["key"]] = row["text"]
        elif line.endswith(".csv:"):
            current = found.setdefault(Path(line[:-1]).stem, {})
        else:  # `path: missing ...` or `path: unreadable ...`
            name = Path(line.split(":", 1)[0]).stem
            found[name] = {"*": line}
    return found


def apply_checks(tables: list[ReportTable], checker: Checker | None) -> None:
    """Each row's `check` text from `checker` (left as "not checked" without one)."""
    if checker is None:
        return
    for report in tables:
        found = checker(report.number, report.split, _seeds(report))
        for row in report.rows:
            row.check = found.get(row.key) or found.get("*", "not checked")


def _seeds(report: ReportTable) -> int | None:
    match = re.search(r"_seeds([0-9]+)", report.stem)
    return int(match[1]) if match else None


def check_summary(report: ReportTable) -> str:
    """`9 current` / `7 current, 2 stale` / `not checked`."""
    states = [row.check.split(" ", 1)[0] for row in report.rows]
    counts = {s: states.count(s) for s in ("current", "stale")}
    if not any(counts.values()):
        return "not checked"
    return ", ".join(f"{n} {s}" for s, n in counts.items() if n)


def _date(ms: int | None) -> str:
    if ms is None:
        return "?"
    return dt.datetime.fromtimestamp(ms / 1000, dt.timezone.utc).strftime("%Y-%m-%d %H:%M")


def facts(tables: list[ReportTable], profile: str, commit: str, cpu: str) -> list[tuple[str, str]]:
    """(name, value) lines of the header, from the runs' tags and this build."""
    runs = [s.stored for t in tables for r in t.rows for s in r.seeds if s.stored is not None]

    def tags(name: str) -> str:
        values = sorted({run.tags.get(name, "") for run in runs} - {""})
        return ", ".join(values) if values else "unknown"

    data = sorted({f"{r.tags.get('bench.data_name', '?')} (hash "
                   f"{r.tags.get('bench.data_hash', '?')[:12]})" for r in runs})  # fmt: skip
    starts = [run.start_time for run in runs if run.start_time is not None]
    now = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return [
        ("Profile", f"{profile} (a reduced profile's numbers are not the paper's scale)"
         if profile != "paper" else profile),
        ("Data", ", ".join(data) or "unknown"),
        ("Code commit of the runs", tags("bench.git_commit")),
        ("Code fingerprint of the runs", tags("bench.code_version")),
        ("Page built at commit", commit),
        ("CPU of the runs' timings", f"{tags('bench.timing_cpu')}; device {tags('bench.device')}"
         f"; threads per run {tags('bench.threads')}"),
        ("CPU that built the page", cpu),
        ("Runs trained", f"{_date(min(starts, default=None))} to "
         f"{_date(max(starts, default=None))} UTC; {len({r.run_id for r in runs})} runs"),
        ("Page built", now),
    ]  # fmt: skip
