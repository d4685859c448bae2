"""Profiles and the resolved configuration of one run.

A profile fixes the scale of a run (DESIGN.md "Profiles"); a `RunConfig` is everything that
decides a run's result, resolved from the profile, the command line and `--set key=value`
pairs. Its hash (`config_hash`) is what the run cache keys on: it covers every field that
changes the result and leaves out the ones that do not (device, data-loader workers).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field, fields
from fractions import Fraction
from pathlib import Path
from typing import Any

#: Largest window in use: targets are the frames with this many frames behind them, so window
#: 16 and window 32 runs see the same train/val/test targets (DESIGN.md "Identical splits").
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
    ),
    "quick": Profile(
        name="quick",
        synth="quick",
        image_size=48,
        width=0.25,
        window=32,
        epochs=6,
        batch_size=32,
        lr=1e-3,
        target_stride=8,
        timing_repeats=10,
        description="the nine models of Table 1 on a 2-core CPU in about half an hour",
        # bf16 autocast with channels_last: 2-3x faster training on a CPU with AMX (the heavy
        # per-frame baselines most); recorded with every run like any other setting.
        amp="bf16",
        channels_last=True,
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
    allow_gaps: bool = False
    data_seed: int = 0  # seed of the synthetic dataset (when no --data)
    timing_repeats: int = 10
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


#: Fields that do not change a run's result (DESIGN.md: device name aside, output paths).
NOT_HASHED = frozenset({"device", "num_workers"})
#: Keys `--set` may change directly (the rest of `--set` goes to the model).
SETTABLE = tuple(
    f.name
    for f in fields(RunConfig)
    if f.name not in {"model", "profile", "data", "split", "model_args"}
)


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


def code_version(model: str | None = None) -> str:
    """Fingerprint of the code that decides a run's result: the data pipeline, the training
    loop, the metrics and the model's own source files.

    Tables, CLI, tracking and plotting code are left out, and so are the other models' files:
    changing them does not change what this model learns, so it must not invalidate its runs.
    (The profile's values reach the hash through the configuration fields themselves.)
    """
    root = Path(__file__).resolve().parent.parent
    data = ("layout", "cache", "windows", "splits", "normalize", "augment", "loader")
    parts = [root / "bench" / "data" / f"{name}.py" for name in data]
    parts += [root / "bench" / "train.py", root / "bench" / "evaluate.py"]
    if model is not None:
        from bench.registry import model_source_files

        parts += [Path(p) for p in model_source_files(model)]
    digest = hashlib.sha256()
    for path in parts:
        if path.exists():
            digest.update(path.resolve().relative_to(root).as_posix().encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def config_hash(config: RunConfig, *, data_hash: str, code: str | None = None) -> str:
    """Hash of everything that changes the result of `config` (the run cache key)."""
    payload = {k: v for k, v in config.to_dict().items() if k not in NOT_HASHED}
    if not payload["data"].startswith("synthetic:"):
        payload["data"] = None  # a dataset is identified by its content, not its path
    payload["data_hash"] = data_hash
    payload["code_version"] = code or code_version(config.model)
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
