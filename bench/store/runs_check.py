"""What a tracking store accepts of an exported run, checked before an import writes anything.

`bench runs import` reads a folder someone else wrote. Everything in it is checked first
(`bench.store.runs_io.read_export`), so that an import is all or nothing:

- the folder holds plain files and folders only: a symbolic link anywhere is refused, and
  nothing it points to is read (an export linking to /etc/passwd would otherwise publish it
  through a shared server);
- keys and values within MLflow's own limits (`mlflow.utils.validation`: key length, a
  parameter's and a tag's value length, the characters of a name), refused rather than cut
  as MLflow would cut a long parameter without a word; no NUL in any key or value;
- times that a 64-bit millisecond field holds, and an end after the start;
- a metric that is not finite (NaN, a lag without a peak, a loss that diverged) is taken
  as it is and named (`non_finite`): the tables show it as missing, with its run;
- no tag that names another run (`mlflow.parentRunId`): that run is not in this store.

Each refusal is a ValueError naming the file (and the line, the key).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

#: The largest time a run or a metric may carry (milliseconds, a signed 64-bit field).
MAX_TIME_MS = 2**63 - 1
#: Tags an import refuses, and why.
REFUSED_TAGS = {"mlflow.parentRunId": "names a parent run, which this store does not hold"}


def refuse_links(folder: Path) -> None:
    """Refuse a symbolic link anywhere under `folder` (itself included only below the top:
    the folder a user names is theirs to name), naming the first one found."""
    for root, dirs, files in os.walk(folder, followlinks=False):
        for name in sorted(dirs + files):
            entry = Path(root) / name
            if entry.is_symlink():
                raise ValueError(f"{entry}: a symbolic link; an export holds plain files and "
                                 "folders only, and nothing a link points to is read")  # fmt: skip


def _limits():
    from mlflow.utils import validation

    return validation


def _name_problem(kind: str, key: str) -> str | None:
    """Why MLflow would refuse `key` as the name of a `kind` (metric, param, tag), or None."""
    from mlflow.exceptions import MlflowException

    limits = _limits()
    if "\x00" in key:
        return f"{kind} name {key[:60]!r}... holds a NUL character"
    if len(key) > limits.MAX_ENTITY_KEY_LENGTH:
        return (
            f"{kind} name of {len(key)} characters (MLflow's limit: {limits.MAX_ENTITY_KEY_LENGTH})"
        )
    check = {"metric": limits._validate_metric_name, "param": limits._validate_param_name,
             "tag": limits._validate_tag_name}[kind]  # fmt: skip
    try:
        check(key)
    except MlflowException as err:
        return f"{kind} name {key!r}: {err.message}"
    return None


def metric_problem(key: str, value: float, step: int, timestamp: int) -> str | None:
    """Why the store would refuse, or a table could not read, one metric value; or None."""
    named = _name_problem("metric", key)
    if named:
        return named
    if not 0 <= timestamp <= MAX_TIME_MS:
        return f"metric {key!r}: timestamp {timestamp} outside 0..{MAX_TIME_MS}"
    if abs(step) > MAX_TIME_MS:
        return f"metric {key!r}: step {step} outside a 64-bit integer"
    return None


def non_finite(metrics) -> dict[str, int]:
    """{metric key: how many of its values are NaN or infinite} of (key, value, ...) rows."""
    found: dict[str, int] = {}
    for key, value, *_ in metrics:
        if not math.isfinite(value):
            found[key] = found.get(key, 0) + 1
    return found


def run_problems(meta: dict) -> list[str]:
    """Why the store would refuse the run `meta` (a run.json), or [] when it takes it."""
    limits = _limits()
    problems = []
    start, end = meta["start_time"], meta["end_time"]
    for name, value in (("start_time", start), ("end_time", end)):
        if value is not None and not 0 <= value <= MAX_TIME_MS:
            problems.append(f"{name} {value} outside 0..{MAX_TIME_MS} ms")
    if end is not None and 0 <= start <= MAX_TIME_MS and end < start:
        problems.append(f"end_time {end} is before start_time {start}")
    for kind, items, limit in (("param", meta["params"], limits.MAX_PARAM_VAL_LENGTH),
                               ("tag", meta["tags"], limits.MAX_TAG_VAL_LENGTH)):  # fmt: skip
        for key, value in items.items():
            named = _name_problem(kind, key)
            if named:
                problems.append(named)
            elif "\x00" in value:
                problems.append(f"{kind} {key!r}: its value holds a NUL character")
            elif len(value) > limit:
                problems.append(f"{kind} {key!r}: a value of {len(value)} characters (MLflow's "
                                f"limit: {limit}; it would be cut without a word)")  # fmt: skip
            elif kind == "tag" and key in REFUSED_TAGS:
                problems.append(f"tag {key!r} {REFUSED_TAGS[key]}")
    return problems


__all__ = ["MAX_TIME_MS", "REFUSED_TAGS", "metric_problem", "non_finite", "refuse_links",
           "run_problems"]  # fmt: skip
