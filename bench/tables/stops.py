"""How each seed's training ended, as the tables show and store it: epochs trained and what
ended training (the stopping rule or the epoch budget), per FINISHED seed of a row."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from bench.tables.runbook import RowResult


def seed_stops(result: RowResult) -> list[tuple[int | None, str]]:
    """Per FINISHED seed, in seed order: epochs trained and what ended training (`rule`:
    the stopping rule, `budget`: the epoch budget), from the run's metric and tag."""
    stops = []
    for attempt in result.finished:
        epochs = attempt.run.data.metrics.get("epochs_trained")
        how = attempt.run.data.tags.get("bench.stopped_by", "budget")
        stops.append((None if epochs is None else int(epochs), how))
    return stops


def format_stops(stops: list[tuple[int | None, str]]) -> str:
    """The "Epochs per seed (how it stopped)" cell: `12 budget, 9 rule` (`?` for a run that
    logged no epoch count)."""
    return ", ".join(f"{'?' if e is None else e} {how}" for e, how in stops)


def stops_to_columns(stops: list[tuple[int | None, str]]) -> dict[str, str]:
    """The CSV's `epochs_per_seed` and `stopped_by_per_seed` columns (";"-joined, an empty
    epoch count for a run that logged none); `stops_from_columns` reads them back."""
    return {
        "epochs_per_seed": ";".join("" if e is None else str(e) for e, _ in stops),
        "stopped_by_per_seed": ";".join(how for _, how in stops),
    }


def stops_from_columns(
    epochs_per_seed: str, stopped_by_per_seed: str
) -> list[tuple[int | None, str]]:
    """The inverse of `stops_to_columns`: [(epochs, how), ...] in seed order."""
    epochs, how = epochs_per_seed.split(";"), stopped_by_per_seed.split(";")
    if len(epochs) != len(how):
        raise ValueError(f"epochs_per_seed {epochs_per_seed!r} and stopped_by_per_seed "
                         f"{stopped_by_per_seed!r} name different numbers of seeds")  # fmt: skip
    return [(int(e) if e else None, h) for e, h in zip(epochs, how, strict=True)]
