"""Profiles and the resolved configuration of one run.

A profile fixes the scale of a run (docs/architecture.md, "Profiles"); a `RunConfig` is
everything that decides a run's result, resolved from the profile, the command line and
`--set key=value` pairs. Its hash (`config_hash`) is what the run cache keys on: it covers every field that
changes the result and leaves out the ones that do not (device, data-loader workers).

Every setting is declared once, in `SETTINGS`: its type and accepted values, its `RunConfig`
default, its value in each profile that sets one, whether it is hashed and what it means.
`RunConfig`, `Profile`, `PROFILES`, `CONSTRAINTS`, `NOT_HASHED`, `SETTABLE` and
`profile_values` are derived from that table. The profiles' descriptions in words are
presentation and live in `bench.recipe.profiles_text`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

from bench.data.reference import parse_reference
from bench.recipe.kernels import CPU_ISAS, FLOOR, hash_value

#: Largest window in use: targets are the frames with this many frames behind them, so window
#: 16 and window 32 runs see the same train/val/test targets (docs/architecture.md, "Splits").
MAX_WINDOW = 32

AMP_MODES = ("off", "bf16", "fp16")
SCHEDULES = ("none", "cosine", "onecycle")
SPLIT_PROTOCOLS = ("random", "grouped", "condition:KEY=VALUE")
#: The profiles, smallest first (docs/architecture.md, "Profiles").
PROFILE_NAMES = ("smoke", "quick", "paper")


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


#: The default of a `RunConfig` field that has none: resolved for every run. (Not
#: `dataclasses.MISSING`: as the default of `Setting.default` it would make it required.)
REQUIRED: Any = _Required()


@dataclass(frozen=True)
class Constraint:
    """What one configuration key accepts (scikit-learn's `_parameter_constraints` idea):
    its type, checked first, then its range. `check` raises one message template."""

    kind: str  # "int", "number", "bool", "choice", "text" or "ints" (ascending, distinct)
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
                 "text": "a string", "ints": "ascending distinct integers"}[self.kind]  # fmt: skip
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
        if self.kind == "ints":
            return isinstance(value, tuple) and all(
                isinstance(v, int) and not isinstance(v, bool) for v in value
            )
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
        if self.kind == "ints":
            low = -math.inf if self.low is None else self.low
            return list(value) == sorted(set(value)) and all(v >= low for v in value)
        if self.kind not in ("int", "number"):
            return True
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        return self.high is None or (value < self.high if self.high_open else value <= self.high)


def _num(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else str(value)


@dataclass(frozen=True)
class Setting:
    """One configuration key, declared once.

    `run`: a `RunConfig` field (in table order); False: an attribute of the profiles only.
    `profiles`: None for a setting no profile decides; else its value in each profile that
    sets one (an attribute of every `Profile`): a profile that sets none takes `default`, or,
    with `fallback`, the value `fallback()` gives when the run is resolved.
    `hashed`: part of the run cache key. `settable`: `--set` may change it. `in_name`: a run's
    name shows it when it differs from the profile."""

    name: str
    type: str  # the field's annotation
    constraint: Constraint | None  # None: checked by `validate` itself, or not a value
    help: str
    default: Any = REQUIRED
    profiles: Mapping[str, Any] | None = None
    hashed: bool = True
    settable: bool = True
    in_name: bool = True
    fallback: Callable[[], Any] | None = None
    factory: Callable[[], Any] | None = None  # a mutable default, made afresh per config
    run: bool = True

    def profile_value(self, profile: str) -> Any:
        """This setting's attribute on `profile` (None: `fallback` decides per run)."""
        if self.profiles and profile in self.profiles:
            return self.profiles[profile]
        return None if self.fallback is not None else self.default


def default_threads() -> int:
    """`OMP_NUM_THREADS` when set, else the cores this process may run on."""
    text = os.environ.get("OMP_NUM_THREADS", "").strip()
    if text.isdigit() and int(text) > 0:
        return int(text)
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _world_size() -> int:
    """torchrun's WORLD_SIZE: the processes of this run (1 without torchrun)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def _every(value: Any) -> dict[str, Any]:
    return dict.fromkeys(PROFILE_NAMES, value)


_POSITIVE = Constraint("number", 0, low_open=True)
_FRACTION = Constraint("number", 0, 1, high_open=True)

#: Every setting, in `RunConfig`'s field order (those without a default first).
SETTINGS: dict[str, Setting] = {s.name: s for s in (
    Setting("model", "str", None, help="the registered model to train", settable=False),
    Setting("profile", "str", None, help="the profile of the run's scale", settable=False),
    Setting("data", "str", None, help='a dataset folder, or "synthetic:<profile>:seed<N>"',
            settable=False, in_name=False),
    Setting("synth", "str", None, help="the synthetic dataset profile used when no --data is given",
            profiles={name: name for name in PROFILE_NAMES}, run=False),
    Setting("window", "int", Constraint("int", 1, MAX_WINDOW), help="frames per clip",
            profiles=_every(32), in_name=False),  # the run name's head shows it
    Setting("split", "str", None, help="random | grouped | condition:KEY=VALUE", settable=False),
    Setting("seed", "int", Constraint("int", 0), help="the training seed", in_name=False),
    Setting("seeds", "int", Constraint("int", 1), help="training seeds a table reports (mean +- std "
            "over seeds 0..seeds-1)", default=1, profiles={"quick": 3}, run=False),
    # The budget. quick's is sized by the cost model (results/quick/cost.md): Table 1, three
    # seeds, one thread per run, in at most 45 minutes on 2 cores even if every run used it.
    Setting("epochs", "int", Constraint("int", 1), help="the epoch budget",
            profiles={"smoke": 2, "quick": 12, "paper": 200}),
    Setting("batch_size", "int", Constraint("int", 1), help="clips per global batch",
            profiles={"smoke": 8, "quick": 32, "paper": 32}),
    Setting("lr", "float", _POSITIVE, help="Adam's learning rate", profiles=_every(1e-3)),
    Setting("image_size", "int", Constraint("int", 16), help="frame height and width, in pixels",
            profiles={"smoke": 32, "quick": 32, "paper": 112}),
    Setting("width", "float", _POSITIVE, help="multiplier on every channel and hidden size",
            profiles={"smoke": 0.125, "quick": 0.125, "paper": 1.0}),
    Setting("target_stride", "int", Constraint("int", 1), help="lambda of paper Eq. 3: every "
            "lambda-th valid target frame", profiles={"smoke": 2, "quick": 8, "paper": 1}),
    Setting("weight_decay", "float", Constraint("number", 0), help="Adam's weight decay",
            default=0.0),
    Setting("dropout", "float | None", Constraint("number", 0, 1, high_open=True, optional=True),
            help="dropout of the model (none: the model's own default)", default=None),
    Setting("train_fraction", "float", Constraint("number", 0, 1, low_open=True),
            help="Table 1 (f): a seeded subset of the training targets", default=1.0),
    Setting("augment", "bool", Constraint("bool"), help="the paper's hybrid augmentation "
            "(Sec. 3.1), training only", default=True),
    Setting("rotation_deg", "float", Constraint("number", 0), help="augmentation rotation range",
            default=0.15),
    Setting("shift", "float", _FRACTION, help="augmentation shift range", default=0.125),
    # Autocast precision, recorded with every run like any other setting. bf16 is 2-3x
    # faster than fp32 on a CPU with AMX or AVX512-BF16, and 5-30x slower on one without
    # (AVX2 only): every profile trains in fp32 (results/quick/precision.md).
    Setting("amp", "str", Constraint("choice", choices=AMP_MODES), help="autocast precision of "
            "training, evaluation and timing: off | bf16 | fp16", default="off", profiles={}),
    Setting("channels_last", "bool", Constraint("bool"), help="channels_last(_3d) memory format",
            default=False, profiles={"quick": True}),
    # The stopping rule: stop when validation loss has not improved by more than `min_delta`
    # for `patience` epochs (0: train the whole budget); `epochs` is the budget. No profile
    # stops by the rule: it stopped runs inside a plateau of the validation curve, and a run
    # without it is a prefix of its longer reference run (`bench.tables.reference`).
    Setting("patience", "int", Constraint("int", 0), help="epochs without improvement that stop "
            "training (0: never)", default=0, profiles={}),
    Setting("min_delta", "float", Constraint("number", 0), help="the improvement of validation MSE "
            "that counts", default=0.0, profiles={"quick": 1e-4}),
    # The budgets a run reads itself at: after epoch E of `budgets`, the best-validation
    # weights so far are tested too and logged as `budget_E/...` (one training, every budget,
    # `bench.recipe.train.fit`). Testing changes nothing of the training that follows, so with
    # no stopping rule and a constant learning rate, budget E of a long run is the run
    # trained for E epochs (docs/architecture.md, "One training, every budget").
    Setting("budgets", "tuple[int, ...]", Constraint("ints", 1), help="epochs after which the best "
            "weights so far are tested too, e.g. 6,12,24 (each at most the epoch budget)",
            default=()),
    # The certified reference's budgets (`bench.tables.reference`): a row's reference run
    # trains to the last and is read at each; quick's last is eight times its budget.
    Setting("reference_budgets", "tuple[int, ...]", Constraint("ints", 1), help="the budgets a "
            "row's reference run is read at; it trains to the last", default=(),
            profiles={"smoke": (1, 2, 4, 8), "quick": (6, 12, 24, 48, 96), "paper": (200,)},
            run=False),
    Setting("schedule", "str", Constraint("choice", choices=SCHEDULES), help="learning rate: none | "
            "cosine (per epoch) | onecycle (per batch)", default="none", profiles={}),
    Setting("allow_gaps", "bool", Constraint("bool"), help="accept a dataset with missing frames",
            default=False),
    Setting("data_seed", "int", Constraint("int", 0), help="seed of the synthetic dataset (when no "
            "--data)", default=0),
    Setting("timing_repeats", "int", Constraint("int", 1), help="timed repeats per batch size",
            default=10, profiles={"smoke": 3, "quick": 10, "paper": 30}),
    # Torch's intra-op pool. Reductions are split across threads, so the same run on 1 and
    # on 2 threads differs in the last digits and then beyond: the count is part of the
    # result, hashed and recorded (docs/architecture.md, "The run cache"). One thread is as
    # fast as two at smoke's size and unaffected by a busy neighbour (benchmarks/
    # contention.py: 0.95x of its time alone, against 3.3x for two threads).
    Setting("threads", "int", Constraint("int", 1), help="CPU threads of a run (a profile without "
            "one: OMP_NUM_THREADS, else the cores this process may use)", default=1,
            profiles={"smoke": 1, "quick": 1}, fallback=default_threads, in_name=False),
    # The CPU kernels (ATen's capability, oneDNN's ISA): an AVX-512 host trains another
    # model than an AVX2 one from the same seed, so the set is part of the result, hashed
    # (native: with the host's capability) and put in force before torch loads
    # (`bench.recipe.kernels`). The committed profiles pin the x86-64 floor; paper takes the host's.
    Setting("cpu_isa", "str", Constraint("choice", choices=CPU_ISAS), help="CPU kernels of a run: "
            "avx2 (the x86-64 floor) | avx512 | native (the host's own)", default=FLOOR,
            profiles={"smoke": FLOOR, "quick": FLOOR, "paper": "native"}),
    # BatchNorm statistics are per rank, so the result depends on it; hashed like threads.
    Setting("world_size", "int", Constraint("int", 1), help="processes of one DDP run (torchrun's "
            "WORLD_SIZE)", default=1, settable=False, fallback=_world_size),
    Setting("sync_bn", "bool", Constraint("bool"), help="SyncBatchNorm across ranks (GPUs only)",
            default=False),
    Setting("model_args", "dict[str, Any]", None, help="the model's own arguments (--set keys that "
            "are not settings)", factory=dict, settable=False),
    # Not part of the result: excluded from the hash.
    Setting("device", "str", Constraint("text"), help="auto | cpu | cuda", default="auto",
            hashed=False, in_name=False),
    Setting("num_workers", "int", Constraint("int", 0), help="data-loader processes", default=0,
            hashed=False, in_name=False),
)}  # fmt: skip


def check_settings(settings: Mapping[str, Setting]) -> None:
    """Refuse a settings table that cannot build a `RunConfig` or a profile: a value for an
    unknown profile, a field without a default that some profile leaves unset, or a profile
    value its own constraint refuses. Raises ValueError naming the setting."""
    for s in settings.values():
        if s.profiles is None:
            continue
        unknown = sorted(set(s.profiles) - set(PROFILE_NAMES))
        if unknown:
            raise ValueError(f"setting {s.name}: unknown profiles {', '.join(unknown)}")
        missing = [p for p in PROFILE_NAMES if p not in s.profiles]
        if s.default is REQUIRED and s.factory is None and s.fallback is None and missing:
            raise ValueError(f"setting {s.name}: no default and no value for {', '.join(missing)}")
        for profile, value in s.profiles.items():
            if s.constraint is not None:
                s.constraint.check(f"setting {s.name} of profile {profile}", value)


check_settings(SETTINGS)
_RUN = tuple(s for s in SETTINGS.values() if s.run)


def _field(setting: Setting) -> tuple:
    if setting.factory is not None:
        return setting.name, setting.type, field(default_factory=setting.factory)
    if setting.default is REQUIRED:
        return setting.name, setting.type
    return setting.name, setting.type, field(default=setting.default)


def _model_kwargs(self) -> dict[str, Any]:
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


def _to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)


def parse_budgets(value: Any) -> Any:
    """`budgets` as a tuple: `--set budgets=6,12,24` arrives as the text "6,12,24" (a resume
    command writes the tuple, "(6, 12, 24)"), one budget as an int, a list from JSON; anything
    else is left for `validate` to refuse by name."""
    if isinstance(value, str):
        parts = [part.strip() for part in value.strip("()[] ").split(",") if part.strip()]
        return tuple(int(part) if part.lstrip("-").isdigit() else part for part in parts)
    if isinstance(value, int) and not isinstance(value, bool):
        return (value,)
    return tuple(value) if isinstance(value, list) else value


def _post_init(self) -> None:
    object.__setattr__(self, "budgets", parse_budgets(self.budgets))


#: Everything that decides one run, one field per run setting of `SETTINGS`, in its order.
#: Built by `resolve_config`, never by hand.
RunConfig = dataclasses.make_dataclass(
    "RunConfig",
    [_field(s) for s in _RUN],
    namespace={"model_kwargs": _model_kwargs, "to_dict": _to_dict, "__post_init__": _post_init,
               "__doc__": "Everything that decides one run. Built by `resolve_config`, never "
               "by hand; its fields are the run settings of `bench.recipe.config.SETTINGS`."},
    frozen=True,
)  # fmt: skip
RunConfig.__module__ = __name__  # pickled configs (job arguments) find it here

#: A profile: the value of each setting a profile decides (`Setting.profiles`).
Profile = dataclasses.make_dataclass(
    "Profile",
    [("name", "str")]
    + [(s.name, s.type if s.fallback is None else f"{s.type} | None")
       for s in SETTINGS.values() if s.profiles is not None],
    namespace={"__doc__": "The scale of a run: data, resolution, width, schedule."},
    frozen=True,
)  # fmt: skip
Profile.__module__ = __name__

PROFILES: dict[str, Profile] = {
    name: Profile(name=name, **{s.name: s.profile_value(name) for s in SETTINGS.values()
                                if s.profiles is not None})
    for name in PROFILE_NAMES
}  # fmt: skip

#: Fields that do not change a run's result (where it runs, how many loader processes).
NOT_HASHED = frozenset(s.name for s in _RUN if not s.hashed)
#: Keys `--set` may change directly (the rest of `--set` goes to the model).
SETTABLE = tuple(s.name for s in _RUN if s.settable)
#: Keys a run's name shows when they differ from the profile.
IN_RUN_NAME = tuple(s.name for s in _RUN if s.settable and s.in_name)
#: Every configuration key and what it accepts; `validate` checks a RunConfig against them.
CONSTRAINTS: dict[str, Constraint] = {
    s.name: s.constraint for s in _RUN if s.constraint is not None
}


def profile_values(profile: str) -> dict[str, Any]:
    """The `RunConfig` values profile `profile` decides before the command line does: each
    profile setting (the profile's value, else the setting's default), with `fallback`
    settings (threads, world_size) taken from this process where the profile sets none."""
    prof = PROFILES[profile]
    values: dict[str, Any] = {}
    for s in _RUN:
        if s.profiles is None and s.fallback is None:
            continue
        value = getattr(prof, s.name) if s.profiles is not None else None
        values[s.name] = s.fallback() if value is None and s.fallback is not None else value
    return values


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
    if config.budgets and config.budgets[-1] > config.epochs:
        raise ValueError(
            f"budgets must be at most the epoch budget ({config.epochs}), got {config.budgets}"
        )
    split = config.split
    if split not in {"random", "grouped"} and not (
        isinstance(split, str) and split.startswith("condition:") and "=" in split
    ):
        raise ValueError(f"split must be random, grouped or condition:KEY=VALUE, got {split!r}")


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
    fields, the dataset's content hash and the code fingerprint (`bench.lifecycle.fingerprint`)."""
    payload = {k: v for k, v in config.to_dict().items() if k not in NOT_HASHED}
    if parse_reference(payload["data"]) is None:
        payload["data"] = None  # a dataset is identified by its content, not its path
    payload["cpu_isa"] = hash_value(payload["cpu_isa"])  # native: the host's kernels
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
