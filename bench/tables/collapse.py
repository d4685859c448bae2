"""How a table shows a row whose runs collapsed (docs/architecture.md, "What a run knows of
its collapse"): a seed whose test predictions were constant (`bench.collapsed` = true) has
the R2 of a constant, not a measurement.

A row with any such seed reads `collapsed (k/n seeds)` in the Markdown instead of its R2
(the CSV keeps the R2, with the per-seed `collapsed` and the row's `collapsed_seeds`), the
header lists it with the evidence its runs logged at their best epoch, and it takes no place
in the order lines (`bench.tables.ranking.order_agreement`). A run logged before the verdict
existed has no tag: its seed is neither, and the header says how many there are.
"""

from __future__ import annotations

import math
from typing import Any

from bench.recipe.diagnostics import COLLAPSE_SPREAD
from bench.tables.runbook import Attempt, RowResult, RunBook

#: What `collapse_lines` reads of a collapsed seed's epochs (beside `grad_norm/<group>`).
EVIDENCE = ("val_pred_spread", "dead_units")


def collapse_columns(result: RowResult) -> dict[str, Any]:
    """The CSV's `collapsed` (per seed, ";"-joined: true, false, or empty where unknown or
    without a run) and `collapsed_seeds` (how many FINISHED seeds collapsed)."""
    shown = {True: "true", False: "false", None: ""}
    return {
        "collapsed": ";".join(shown[a.collapsed] for a in result.attempts),
        "collapsed_seeds": len(result.collapsed_seeds),
    }


def collapsed_cell(result: RowResult) -> str | None:
    """The Markdown cell of a collapsed row's R2 (`collapsed (3/3 seeds)`), None otherwise."""
    collapsed = len(result.collapsed_seeds)
    return f"collapsed ({collapsed}/{len(result.finished)} seeds)" if collapsed else None


def best_epoch_evidence(book: RunBook, attempt: Attempt) -> tuple[int | None, dict[str, float]]:
    """The best epoch of `attempt`'s run and what it logged then of `EVIDENCE` and
    `grad_norm/<group>` (from the metric histories; empty when the store cannot say)."""
    run = attempt.run
    best = run.data.metrics.get("best_epoch")
    if best is None or not math.isfinite(best):
        return None, {}
    keys = [*EVIDENCE, *sorted(k for k in run.data.metrics if k.startswith("grad_norm/"))]
    found = {}
    for key in keys:
        if key not in run.data.metrics:
            continue
        try:
            history = book.client.get_metric_history(run.info.run_id, key)
        except Exception:  # evidence is context: a store that cannot say leaves it out
            continue
        at = [m.value for m in history if m.step == int(best)]
        if at:
            found[key] = at[-1]
    return int(best), found


def _number(value: float) -> str:
    return format(value, ".3g")


def _seed_evidence(book: RunBook, attempt: Attempt) -> str:
    """`seed 0: test_pred_spread 0, at its best epoch (2) val_pred_spread 0, dead_units
    0.873, group gradient norms 1e-09 (frame_network) to 2e-07 (regressor)`."""
    spread = attempt.run.data.metrics.get("test_pred_spread", math.nan)
    text = f"seed {attempt.seed}: test_pred_spread {_number(spread)}"
    best, found = best_epoch_evidence(book, attempt)
    if best is None or not found:
        return text + ", no per-epoch evidence in the store"
    parts = [f"{key} {_number(found[key])}" for key in EVIDENCE if key in found]
    norms = {k.split("/", 1)[1]: v for k, v in found.items() if k.startswith("grad_norm/")}
    if norms:
        low, high = min(norms, key=norms.get), max(norms, key=norms.get)
        parts.append(f"group gradient norms {_number(norms[low])} ({low}) to "
                     f"{_number(norms[high])} ({high})")  # fmt: skip
    return text + f", at its best epoch (epoch {best + 1}): " + ", ".join(parts)


def collapse_lines(results: list[RowResult], book: RunBook) -> list[str]:
    """The header's notes: each collapsed row with its seeds' evidence, and the rows whose
    verdict is unknown for some seed (runs logged before it existed)."""
    rule = (f"test_pred_spread, std(predictions) / std(targets) on the test fold, below "
            f"{COLLAPSE_SPREAD:g}")  # fmt: skip
    lines = []
    for result in results:
        collapsed = [a for a in result.finished if a.collapsed]
        if not collapsed:
            continue
        evidence = "; ".join(_seed_evidence(book, a) for a in collapsed)
        row = result.row
        name = row.label if row.label.startswith(f"({row.key})") else f"({row.key}) {row.label}"
        lines.append(f"- Collapsed: {name}, "
                     f"{len(collapsed)} of {len(result.finished)} seeds ({rule}); its R2 is a "
                     f"constant's, not a result, and it takes no place in the order. "
                     f"{evidence}")  # fmt: skip
    unknown = [r.row.key for r in results if any(a.collapsed is None for a in r.finished)]
    if unknown:
        lines.append(f"- Collapse verdict unknown for rows {', '.join(unknown)}: some of their "
                     "runs were logged before runs recorded it (`bench.collapsed`)")  # fmt: skip
    return lines
