"""The data a run is trained on, prepared before any MLflow run exists: the dataset read
and checked, the targets and the split picked (`prepare_data`), every frame decoded once
into the uint8 cache (`decode_frames`) and the normalisation fitted on the training fold
(`fit_normalisation`). The first steps of the recipe (`bench.recipe.train`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from bench.data.normalize import ForceScaler, ImageStats
from bench.recipe.config import MAX_WINDOW, RunConfig

# --------------------------------------------------------------------------- data


@dataclass
class PreparedData:
    """The dataset of a run, checked, with its targets split into folds (no decoding yet)."""

    path: Path
    name: str
    content_hash: str
    frames: pd.DataFrame
    split: object  # bench.data.splits.Split
    split_path: Path
    split_hash: str
    cache: np.ndarray | None = None  # (N, S, S, 3) uint8, set by `decode_frames`


def prepare_data(config: RunConfig, *, progress: bool = True) -> PreparedData:
    """Load and check the dataset, pick the targets and the split (cheap: no decoding).

    The split is drawn with the run's seed (docs/architecture.md, "Splits"): seed s trains on
    split s, so the variance of the split enters the spread over seeds, while every model of
    one seed shares that seed's folds (the rows of a table stay paired seed by seed). A
    `train_fraction` below 1 keeps a subset of that split's training fold, drawn with the
    same seed.
    """
    from bench.data.layout import load_dataset
    from bench.data.reference import dataset_path, parse_reference
    from bench.data.splits import load_or_make_split
    from bench.data.windows import target_rows

    synthetic = parse_reference(config.data)  # (profile, seed), or None for a folder
    path = dataset_path(config.data, progress=progress)
    name = f"synthetic-{synthetic[0]}" if synthetic else path.name
    index = load_dataset(path, allow_gaps=config.allow_gaps)
    content_hash = index.content_hash()
    targets = target_rows(index.frames, max_window=MAX_WINDOW, stride=config.target_stride)
    if len(targets) < 10:
        raise ValueError(
            f"{path}: only {len(targets)} target frames with {MAX_WINDOW} frames behind them "
            f"(target_stride {config.target_stride}); a 10-fold split needs at least 10"
        )
    split, split_path, split_hash = load_or_make_split(
        index.frames,
        targets,
        config.split,
        seed=config.seed,  # seeds crossed with splits: seed s trains on split s, every model
        content_hash=content_hash,
        window=MAX_WINDOW,
    )
    if config.train_fraction < 1:
        split = split.subsample_train(config.train_fraction, seed=config.seed)
    return PreparedData(path, name, content_hash, index.frames, split, split_path, split_hash)


def decode_frames(config: RunConfig, data: PreparedData, *, progress: bool = True) -> np.ndarray:
    """Every frame at the run's resolution, decoded once into the memory-mapped cache."""
    from bench.data.cache import build_frame_cache

    data.cache = build_frame_cache(
        data.frames, data.content_hash, config.image_size, progress=progress
    )
    return data.cache


# --------------------------------------------------------------------------- normalisation


@dataclass(frozen=True)
class Normalisation:
    """Force min-max and image statistics, both fitted on the training fold (paper 3.1)."""

    force: ForceScaler
    image: ImageStats

    def to_dict(self) -> dict:
        return {
            "force_min": self.force.fmin,
            "force_max": self.force.fmax,
            "image_mean": list(self.image.mean),
            "image_std": list(self.image.std),
        }


def fit_normalisation(data: PreparedData) -> Normalisation:
    forces = data.frames["force"].to_numpy(np.float64)
    return Normalisation(
        force=ForceScaler.fit(forces[data.split.train]),
        image=ImageStats.fit(data.cache, data.split.train, seed=0),
    )
