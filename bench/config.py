"""Profiles and the resolved configuration of one run.

A profile fixes the scale of a run (docs/architecture.md, "Profiles"); a `RunConfig` is everything that
decides a run's result, resolved from the profile, the command line and `--set key=value`
pairs. Its hash (`config_hash`) is what the run cache keys on: it covers every field that
changes the result and leaves out the ones that do not (device, data-loader workers).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field, fields
from fractions import Fraction
from typing import Any

#: Largest window in use: targets are the frames with this many frames behind them, so window
#: 16 and window 32 runs see the same train/val/test targets (docs/architecture.md, "Splits").
MAX_WINDOW = 32


@dataclass(frozen=True)
class Profile:
    """The scale of a run: data, resolution, width, schedule."""

    name: str
    synth: str  # synthetic dataset profile used when no --data is given
    image_size: int
    width: float
    window: int
    epochs: int
    batch_size: int
    lr: float
    target_stride: int  # lambda of paper Eq. 3: every lambda-th valid target frame
    timing_repeats: int
    description: str
    amp: str = "off"  # autocast precision of training, evaluation and timing
    channels_last: bool = False
    # The stopping rule: stop when validation loss has not improved by more than `min_delta`
    # for `patience` epochs (0: train the whole budget); `epochs` is the budget.
    patience: int = 0
    min_delta: float = 0.0
    schedule: str = "none"  # learning rate over the budget: none | cosine | onecycle
    seeds: int = 1  # training seeds a table reports (mean +- std over seeds 0..seeds-1)
    threads: int | None = None  # CPU threads of a run; None: `default_threads()`


PROFILES: dict[str, Profile] = {
    "smoke": Profile(
        name="smoke",
        synth="smoke",
        image_size=32,
        width=0.125,
        window=32,
        epochs=2,
        batch_size=8,
        lr=1e-3,
        target_stride=2,
        timing_repeats=3,
        description="seconds per model; for tests and CI",
        # One thread: as fast as two at this size, and unaffected by a busy neighbour
        # (benchmarks/contention.py: 0.95x of its time alone, against 3.3x for two threads).
        threads=1,
    ),
    "quick": Profile(
        name="quick",
        synth="quick",
        image_size=48,
        width=0.25,
        window=32,
        epochs=20,  # the budget; the stopping rule usually ends training first
        batch_size=32,
        lr=1e-3,
        target_stride=8,
        timing_repeats=10,
        description="Table 1 at reduced scale on a CPU: three seeds, each to the stopping "
        "rule or a 20-epoch budget",
        # bf16 autocast with channels_last: 2-3x faster training on a CPU with AMX (the heavy
        # per-frame baselines most); recorded with every run like any other setting.
        amp="bf16",
        channels_last=True,
        patience=3,
        min_delta=1e-4,
        seeds=3,
    ),
    "paper": Profile(
        name="paper",
        synth="paper",
        image_size=112,
        width=1.0,
        window=32,
        epochs=200,
        batch_size=32,
        lr=1e-3,
        target_stride=1,
        timing_repeats=30,
        description="the paper's Sec. 4.1 settings (112x112, full width, Adam 1e-3, batch 32, 200 epochs)",
    ),
}

AMP_MODES = ("off", "bf16", "fp16")
SCHEDULES = ("none", "cosine", "onecycle")
SPLIT_PROTOCOLS = ("random", "grouped", "condition:KEY=VALUE")


@dataclass(frozen=True)
class RunConfig:
    """Everything that decides one run. Built by `resolve_config`, never by hand."""

    model: str
    profile: str
    data: str  # a dataset folder, or "synthetic:<profile>:seed<N>"
    window: int
    split: str
    seed: int
    epochs: int
    batch_size: int
    lr: float
    image_size: int
    width: float
    target_stride: int
    weight_decay: float = 0.0
    dropout: float | None = None  # None: the model's own default
    train_fraction: float = 1.0  # Table 1 (f): a seeded subset of the training targets
    augment: bool = True  # the paper's hybrid augmentation (Sec. 3.1), training only
    rotation_deg: float = 0.15
    shift: float = 0.125
    amp: str = "off"  # autocast precision: off | bf16 | fp16
    channels_last: bool = False  # channels_last(_3d) memory format
    patience: int = 0  # epochs without improvement that stop training; 0: never
    min_delta: float = 0.0  # the improvement of validation MSE that counts
    schedule: str = "none"  # learning rate: none | cosine (per epoch) | onecycle (per batch)
    allow_gaps: bool = False
    data_seed: int = 0  # seed of the synthetic dataset (when no --data)
    timing_repeats: int = 10
    # CPU threads of torch's intra-op pool. Reductions are split across threads, so the
    # same run on 1 and on 2 threads differs in the last digits and then beyond: the count
    # is part of the result, hashed and recorded (docs/architecture.md, "The run cache").
    threads: int = 1
    # Processes of one DDP run (torchrun's WORLD_SIZE): BatchNorm statistics are per rank, so
    # the result depends on it; hashed like the thread count.
    world_size: int = 1
    sync_bn: bool = False  # SyncBatchNorm across ranks (GPUs only)
    model_args: dict[str, Any] = field(default_factory=dict)
    # Not part of the result: excluded from the hash.
    device: str = "auto"
    num_workers: int = 0

    def model_kwargs(self) -> dict[str, Any]:
        """Arguments of `create_model` for this run."""
        kwargs: dict[str, Any] = {
            "window": self.window,
            "image_size": self.image_size,
            "width": self.width,
        }
        if self.dropout is not None:
            kwargs["dropout"] = self.dropout
        kwargs.update(self.model_args)
        return kwargs

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


#: Fields that do not change a run's result (where it runs, how many loader processes).
NOT_HASHED = frozenset({"device", "num_workers"})
#: Keys `--set` may change directly (the rest of `--set` goes to the model).
SETTABLE = tuple(
    f.name
    for f in fields(RunConfig)
    if f.name not in {"model", "profile", "data", "split", "model_args", "world_size"}
)


@dataclass(frozen=True)
class Constraint:
    """What one configuration key accepts (scikit-learn's `_parameter_constraints` idea):
    its type, checked first, then its range. `check` raises one message template."""

    kind: str  # "int", "number", "bool", "choice" or "text"
    low: float | None = None
    high: float | None = None
    low_open: bool = False  # low < value instead of low <= value
    high_open: bool = False
    choices: tuple[str, ...] = ()
    optional: bool = False  # None allowed (the model's own default)

    def describe(self) -> str:
        if self.kind == "choice":
            return "one of " + ", ".join(self.choices)
        words = {"int": "an integer", "number": "a finite number", "bool": "true or false",
                 "text": "a string"}[self.kind]  # fmt: skip
        if self.low is not None and self.high is not None:
            left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
            words += f" in {left}{_num(self.low)}, {_num(self.high)}{right}"
        elif self.low is not None:
            words += f" {'>' if self.low_open else '>='} {_num(self.low)}"
        return words + (" (or none)" if self.optional else "")

    def check(self, name: str, value: Any) -> None:
        if value is None and self.optional:
            return
        if not self._type_ok(value) or not self._range_ok(value):
            raise ValueError(f"{name} must be {self.describe()}, got {value!r}")

    def _type_ok(self, value: Any) -> bool:
        if self.kind == "bool":
            return isinstance(value, bool)
        if isinstance(value, bool):
            return False
        if self.kind == "int":
            return isinstance(value, int)
        if self.kind == "number":
            return isinstance(value, int | float) and math.isfinite(value)
        return isinstance(value, str)

    def _range_ok(self, value: Any) -> bool:
        if self.kind == "choice":
            return value in self.choices
        if self.kind not in ("int", "number"):
            return True
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        return self.high is None or (value < self.high if self.high_open else value <= self.high)


def _num(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else str(value)


#: Every configuration key and what it accepts; `validate` checks a RunConfig against them.
CONSTRAINTS: dict[str, Constraint] = {
    "window": Constraint("int", 1, MAX_WINDOW),
    "seed": Constraint("int", 0),
    "epochs": Constraint("int", 1),
    "batch_size": Constraint("int", 1),
    "lr": Constraint("number", 0, low_open=True),
    "image_size": Constraint("int", 16),
    "width": Constraint("number", 0, low_open=True),
    "target_stride": Constraint("int", 1),
    "weight_decay": Constraint("number", 0),
    "dropout": Constraint("number", 0, 1, high_open=True, optional=True),
    "train_fraction": Constraint("number", 0, 1, low_open=True),
    "augment": Constraint("bool"),
    "rotation_deg": Constraint("number", 0),
    "shift": Constraint("number", 0, 1, high_open=True),
    "amp": Constraint("choice", choices=AMP_MODES),
    "channels_last": Constraint("bool"),
    "patience": Constraint("int", 0),
    "min_delta": Constraint("number", 0),
    "schedule": Constraint("choice", choices=SCHEDULES),
    "allow_gaps": Constraint("bool"),
    "data_seed": Constraint("int", 0),
    "timing_repeats": Constraint("int", 1),
    "threads": Constraint("int", 1),
    "world_size": Constraint("int", 1),
    "sync_bn": Constraint("bool"),
    "device": Constraint("text"),
    "num_workers": Constraint("int", 0),
}


def validate(config: RunConfig) -> None:
    """Refuse a configuration with a value of the wrong type or out of range, naming the
    key; types are checked before ranges. Runs before anything is trained or logged."""
    for name, constraint in CONSTRAINTS.items():
        constraint.check(name, getattr(config, name))
    if config.world_size > config.batch_size:
        raise ValueError(
            f"batch_size must be at least the number of processes ({config.world_size}): the "
            f"global batch is split across them, got {config.batch_size}"
        )
    split = config.split
    if split not in {"random", "grouped"} and not (
        isinstance(split, str) and split.startswith("condition:") and "=" in split
    ):
        raise ValueError(f"split must be random, grouped or condition:KEY=VALUE, got {split!r}")


def default_threads() -> int:
    """`OMP_NUM_THREADS` when set, else the cores this process may run on."""
    import os

    text = os.environ.get("OMP_NUM_THREADS", "").strip()
    if text.isdigit() and int(text) > 0:
        return int(text)
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def parse_value(text: str) -> Any:
    """`--set` values: ints, floats, fractions like 1/8, true/false, none, else the string."""
    lowered = text.strip().lower()
    if lowered in {"true", "yes"}:
        return True
    if lowered in {"false", "no"}:
        return False
    if lowered in {"none", "null"}:
        return None
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    if "/" in text:
        try:
            return float(Fraction(text.strip()))
        except (ValueError, ZeroDivisionError):
            pass
    return text


def parse_sets(pairs: list[str] | None) -> dict[str, Any]:
    """`["alpha=8", "pathways=scene"]` -> `{"alpha": 8, "pathways": "scene"}`."""
    out: dict[str, Any] = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set expects key=value, got {pair!r}")
        out[key.strip().replace("-", "_")] = parse_value(value)
    return out


def config_hash(config: RunConfig, *, data_hash: str, code: str) -> str:
    """Hash of everything that changes the result of `config` (the run cache key): its
    fields, the dataset's content hash and the code fingerprint (`bench.fingerprint`)."""
    payload = {k: v for k, v in config.to_dict().items() if k not in NOT_HASHED}
    if not payload["data"].startswith("synthetic:"):
        payload["data"] = None  # a dataset is identified by its content, not its path
    payload["data_hash"] = data_hash
    payload["code_version"] = code
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def flatten(config: RunConfig) -> dict[str, Any]:
    """Flat key/value pairs for MLflow params (`model_args.alpha` etc.)."""
    flat: dict[str, Any] = {}
    for key, value in config.to_dict().items():
        if key == "model_args":
            for arg, arg_value in value.items():
                flat[f"model_args.{arg}"] = arg_value
        else:
            flat[key] = value
    return flat
