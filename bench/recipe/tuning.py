"""One tuning procedure for every model, declared as data, and the values it chose.

The procedure (`PROCEDURE`, docs/architecture.md "Tuning") says which settings are tuned and
their candidates, which seeds each candidate is trained with, the score and the rule that
chooses, and the paper's values of the tuned settings:

- every candidate of a model is trained at the procedure's budget for the profile (quick:
  12 epochs, declared here, so that a later choice of the profile's own budget from its
  budget curve leaves the sweep as it is; a profile it does not name: its own epochs), with
  the profile's patience and min_delta: the candidates differ in the tuned settings alone;
- the score of a run is its validation R2 at its best epoch, the epoch whose weights the run
  keeps (the lowest validation MSE): the `val_r2` the harness logs at step `best_epoch`;
- the choice is the candidate with the highest mean score over the declared seeds; a tie
  (means within `TIE`) goes to the candidate nearest the paper's values, then to the first
  declared. A candidate that collapsed on the validation fold (a run whose predictions at
  its best epoch are constant: `val_pred_spread` below `COLLAPSE_SPREAD`) is never chosen
  while another learns, whatever its score (a constant's R2 near 0 can beat a learning
  run's negative one); where every candidate collapsed, the one nearest the paper's values
  is kept, and the reason says so. The test fold never enters it.

The choice becomes the model's default for that profile: `bench study tuning` writes it to
the tuned file (`tuned.toml` beside this module, or the file `VISFORCE_TUNED` names),
profile -> model -> {setting: value} with the run ids it came from, and
`bench.lifecycle.resolve` applies a model's tuned values on top of its profile's and below
`--set`. Being `RunConfig` values, they enter the configuration hash as any setting does.

Nothing here imports torch; this module is outside the code fingerprint (no module of the
recipe imports it), so editing it stales no run.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.recipe.config import PROFILE_NAMES, PROFILES, SETTINGS

#: The environment variable naming another tuned file than the committed one.
TUNED_ENV = "VISFORCE_TUNED"
#: The committed tuned file, read by default.
TUNED_FILE = Path(__file__).resolve().with_name("tuned.toml")
#: The settings a procedure may tune and a tuned file may hold: how a model is trained. Not
#: the budget every candidate shares (epochs, patience, min_delta), nor the seed, the data
#: and scale a table compares models on (window, image size, width, target stride, training
#: fraction, dataset seed), nor where and with which kernels a run computes.
TUNABLE = ("lr", "weight_decay", "dropout", "batch_size", "augment", "rotation_deg", "shift",
           "schedule")  # fmt: skip
#: Two mean scores closer than this are a tie.
TIE = 1e-12
#: What a tuned file's model entry holds besides its settings.
METADATA = ("runs", "score")

#: A candidate: the tuned settings' values, as (setting, value) pairs in declared order.
Candidate = tuple[tuple[str, Any], ...]


@dataclass(frozen=True)
class Procedure:
    """The tuning procedure, as data.

    `settings`: each tuned setting and its candidate values (the candidates are their grid);
    `seeds`: the seeds each candidate is trained with; `paper`: the paper's value of each
    tuned setting (the tie-break's anchor and `bench table --setting paper`'s rows);
    `tables`: the tables whose rows' models are tuned by default (Tables 1 and 2: every
    model the paper compares, so that no row of either runs at a value it was not tuned to);
    `score`: the metric logged per epoch that scores a run, read at its best epoch;
    `epochs`: the epochs every candidate trains for, per profile (a profile not named: its
    own budget)."""

    settings: Mapping[str, tuple[Any, ...]]
    seeds: tuple[int, ...]
    paper: Mapping[str, Any]
    tables: tuple[str, ...] = ("1", "2")
    score: str = "val_r2"
    epochs: Mapping[str, int] = field(default_factory=dict)

    def budget(self, profile: str) -> int:
        """The epochs every candidate of `profile` trains for."""
        return self.epochs.get(profile, PROFILES[profile].epochs)

    def candidates(self) -> list[Candidate]:
        """Every combination of the settings' candidates, the first setting varying slowest."""
        names = list(self.settings)
        return [tuple(zip(names, values))
                for values in itertools.product(*(self.settings[n] for n in names))]  # fmt: skip


PROCEDURE = Procedure(
    settings={"lr": (1e-4, 3e-4, 1e-3)},
    seeds=(0,),
    paper={"lr": 1e-3},  # Sec. 4.1: Adam at 1e-3 for every model
    # quick's budget when the sweep was first run; the profile's budget may be chosen
    # again from the certified reference's budget curve without moving this one.
    epochs={"quick": 12},
)


def check_procedure(procedure: Procedure) -> None:
    """Refuse a procedure that cannot be run: a setting that is not tunable, a candidate its
    setting's constraint refuses, no candidate, a paper value missing, no seed. Raises
    ValueError naming the setting."""
    if not procedure.seeds or any(isinstance(s, bool) or not isinstance(s, int) or s < 0
                                  for s in procedure.seeds):  # fmt: skip
        raise ValueError(f"tuning procedure: seeds must be integers >= 0, got {procedure.seeds}")
    for name, epochs in procedure.epochs.items():
        whole = isinstance(epochs, int) and not isinstance(epochs, bool)
        if name not in PROFILE_NAMES or not whole or epochs < 1:
            raise ValueError(f"tuning procedure: epochs must map profiles "
                             f"({', '.join(PROFILE_NAMES)}) to integers >= 1, got "
                             f"{name}: {epochs!r}")  # fmt: skip
    for name, values in procedure.settings.items():
        if name not in TUNABLE:
            raise ValueError(f"tuning procedure: {name} is not tunable; tunable: "
                             f"{', '.join(TUNABLE)}")  # fmt: skip
        if not values:
            raise ValueError(f"tuning procedure: {name} has no candidate")
        for value in (*values, procedure.paper.get(name)):
            SETTINGS[name].constraint.check(f"tuning procedure: {name}", value)


check_procedure(PROCEDURE)


# --------------------------------------------------------------------------- the choice


def mean_score(scores: Sequence[float]) -> float:
    """The mean of a candidate's scores over the seeds; NaN if one is not finite (a run
    without a score is never chosen)."""
    if not scores or not all(math.isfinite(s) for s in scores):
        return float("nan")
    return math.fsum(scores) / len(scores)


def distance(candidate: Candidate, paper: Mapping[str, Any]) -> float:
    """How far `candidate` lies from the paper's values: per setting, |log10(value / paper)|
    for two positive numbers (1e-4 and 1e-3 are 1 apart, 3e-4 and 1e-3 0.52), else 0 where
    equal and 1 where not; summed over the settings."""
    total = 0.0
    for name, value in candidate:
        ref = paper.get(name)
        numbers = all(isinstance(v, int | float) and not isinstance(v, bool) for v in (value, ref))
        if numbers and value > 0 and ref > 0:
            total += abs(math.log10(value / ref))
        else:
            total += 0.0 if value == ref else 1.0
    return total


@dataclass(frozen=True)
class Choice:
    """What the rule chose of one model's candidates, and why."""

    candidate: Candidate
    mean: float
    means: dict[Candidate, float] = field(repr=False)
    tied: tuple[Candidate, ...] = ()  # the candidates tied at the best mean (more than one)
    collapsed: tuple[Candidate, ...] = ()  # the candidates that collapsed (never chosen)

    @property
    def values(self) -> dict[str, Any]:
        return dict(self.candidate)

    @property
    def all_collapsed(self) -> bool:
        return bool(self.collapsed) and set(self.collapsed) == set(self.means)

    def reason(self, paper: Mapping[str, Any]) -> str:
        if self.all_collapsed:
            return (f"every candidate collapsed (constant validation predictions): the one "
                    f"nearest the paper's {describe(tuple(paper.items()))} kept")  # fmt: skip
        if self.collapsed:
            names = ", ".join(describe(c) for c in self.collapsed)
            head = "highest mean validation score" if len(self.tied) < 2 else "a tie"
            return f"{head} among the candidates that learn ({names} collapsed)"
        if len(self.tied) < 2:
            return "highest mean validation score"
        names = ", ".join(describe(c) for c in self.tied)
        return f"tie of {names}: nearest the paper's {describe(tuple(paper.items()))}"


def choose(scores: Mapping[Candidate, Sequence[float]], paper: Mapping[str, Any],
           collapsed: Collection[Candidate] = ()) -> Choice:  # fmt: skip
    """The rule: the candidate with the highest mean score over the seeds; a tie (means
    within `TIE`) goes to the candidate nearest `paper` (`distance`), then to the first in
    the order of `scores`. `collapsed`: the candidates with a run whose validation
    predictions collapsed, chosen only where every candidate is among them (then the one
    nearest `paper`, whatever the scores). Validation evidence only: nothing else is given
    to it. ValueError when no candidate that learns has a finite mean."""
    means = {c: mean_score(s) for c, s in scores.items()}
    order = list(means)
    collapsed = set(collapsed)
    down = tuple(c for c in order if c in collapsed)

    def nearest(pool: list[Candidate]) -> Candidate:
        return min(pool, key=lambda c: (distance(c, paper), order.index(c)))

    if down and len(down) == len(order):
        chosen = nearest(order)
        return Choice(chosen, means[chosen], means, (), down)
    finite = [means[c] for c in order if c not in down and math.isfinite(means[c])]
    if not finite:
        raise ValueError("no candidate has a finite validation score to choose by")
    best = max(finite)
    tied = [c for c in order
            if c not in down and math.isfinite(means[c]) and best - means[c] <= TIE]  # fmt: skip
    chosen = nearest(tied)
    return Choice(chosen, means[chosen], means, tuple(tied) if len(tied) > 1 else (), down)


def describe(candidate: Candidate) -> str:
    """`lr=0.0001` (several settings: `lr=0.0001 weight_decay=0.01`)."""
    return " ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in candidate)


# --------------------------------------------------------------------------- the tuned file


class TunedFileError(ValueError):
    """A tuned file that cannot be read as profile -> model -> {setting: value}."""


@dataclass(frozen=True)
class TunedEntry:
    """One model's tuned values at one profile, and where they came from: the runs of the
    chosen candidate and its mean validation score."""

    values: dict[str, Any]
    runs: tuple[str, ...] = ()
    score: float | None = None


def tuned_path() -> Path:
    """The tuned file in force: the one `VISFORCE_TUNED` names, else the committed one."""
    named = os.environ.get(TUNED_ENV, "").strip()
    return Path(named).expanduser() if named else TUNED_FILE


def load_tuned(path: Path | str | None = None) -> dict[str, dict[str, TunedEntry]]:
    """The tuned file (`tuned_path()` by default) as {profile: {model: TunedEntry}}.

    A file that does not exist holds no tuned value (an installation without the committed
    one, or a new file for `bench study tuning` to write). TunedFileError names the file and
    the key."""
    path = tuned_path() if path is None else Path(path)
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return {}
    except (OSError, UnicodeDecodeError) as err:
        raise TunedFileError(f"{path}: cannot read the tuned file: {err}") from None
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise TunedFileError(f"{path}: not valid TOML: {err}") from None
    found: dict[str, dict[str, TunedEntry]] = {}
    for profile, models in document.items():
        if profile not in PROFILE_NAMES:
            raise TunedFileError(f"{path}: [{profile}]: unknown profile; known: "
                                 f"{', '.join(PROFILE_NAMES)}")  # fmt: skip
        if not isinstance(models, dict):
            raise TunedFileError(f"{path}: {profile}: expected a table of models, got "
                                 f"{models!r}")  # fmt: skip
        found[profile] = {model: _entry(path, f"{profile}.{model}", entry)
                          for model, entry in models.items()}  # fmt: skip
    return found


def _entry(path: Path, where: str, entry: object) -> TunedEntry:
    """One model's table of a tuned file, checked: each key a tunable setting whose value its
    constraint accepts, or `runs` (run ids) or `score` (a number)."""
    if not isinstance(entry, dict):
        raise TunedFileError(f"{path}: [{where}]: expected a table of settings, got {entry!r}")
    values: dict[str, Any] = {}
    for key, value in entry.items():
        if key in METADATA:
            continue
        if key not in TUNABLE:
            raise TunedFileError(f"{path}: {where}.{key}: not a tunable setting; tunable: "
                                 f"{', '.join(TUNABLE)}; besides them: {', '.join(METADATA)}")  # fmt: skip
        try:
            SETTINGS[key].constraint.check(f"{path}: {where}.{key}", value)
        except ValueError as err:
            raise TunedFileError(str(err)) from None
        values[key] = value
    runs = entry.get("runs", [])
    if not isinstance(runs, list) or not all(isinstance(r, str) and r for r in runs):
        raise TunedFileError(f"{path}: {where}.runs: expected a list of run ids, got {runs!r}")
    score = entry.get("score")
    if score is not None and (isinstance(score, bool) or not isinstance(score, int | float)):
        raise TunedFileError(f"{path}: {where}.score: expected a number, got {score!r}")
    return TunedEntry(values, tuple(runs), None if score is None else float(score))


def tuned_values(profile: str, model: str, path: Path | str | None = None) -> dict[str, Any]:
    """The tuned settings of `model` at `profile` ({} where none was chosen)."""
    entry = load_tuned(path).get(profile, {}).get(model)
    return {} if entry is None else dict(entry.values)


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")

HEADER = """\
# Each model's tuned settings per profile: what `bench study tuning --profile P` chose
# (bench/recipe/tuning.py, PROCEDURE; the table and its runs in results/P/tuning.md).
# bench.lifecycle.resolve applies them on top of the profile's values and below --set.
# [profile.model]: setting = value, runs = the chosen candidate's run ids, score = its
# mean validation R2. Rewritten by `bench study tuning` for the profile it ran.
"""


def _toml_value(where: str, value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value) if isinstance(value, int) or math.isfinite(value) else str(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple) and all(isinstance(v, str) for v in value):
        return "[" + ", ".join(json.dumps(v) for v in value) + "]"
    raise TunedFileError(f"{where}: a tuned value must be a number, a bool or a string, got "
                         f"{value!r}")  # fmt: skip


def render_tuned(tuned: Mapping[str, Mapping[str, TunedEntry]]) -> str:
    """The text of a tuned file holding `tuned`, profiles in their order, models sorted."""
    lines = [HEADER]
    for profile in [p for p in PROFILE_NAMES if tuned.get(p)]:
        for model in sorted(tuned[profile]):
            entry = tuned[profile][model]
            key = model if _BARE_KEY.fullmatch(model) else json.dumps(model)
            lines.append(f"[{profile}.{key}]")
            for name, value in entry.values.items():
                lines.append(f"{name} = {_toml_value(f'{profile}.{model}.{name}', value)}")
            if entry.score is not None:
                lines.append(f"score = {_toml_value(f'{profile}.{model}.score', entry.score)}")
            lines.append(f"runs = {_toml_value(f'{profile}.{model}.runs', list(entry.runs))}")
            lines.append("")
    return "\n".join(lines)


def write_tuned(profile: str, entries: Mapping[str, TunedEntry],
                path: Path | str | None = None) -> Path:  # fmt: skip
    """Put `entries` ({model: TunedEntry}) into the tuned file for `profile`: those models'
    entries replaced, every other profile's and model's kept. The file is read first (a
    malformed one is refused, not overwritten) and replaced whole. Returns its path."""
    path = tuned_path() if path is None else Path(path)
    tuned = load_tuned(path)
    tuned.setdefault(profile, {}).update(entries)
    text = render_tuned(tuned)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temporary.write_text(text, encoding="utf-8")
    os.replace(temporary, path)
    load_tuned(path)  # what was written reads back
    return path
