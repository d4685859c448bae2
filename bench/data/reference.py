"""The reference a run names the built-in synthetic dataset by: `synthetic:<profile>:seed<N>`.

A run's `data` is a dataset folder or such a reference (`bench.recipe.config.RunConfig.data`);
`dataset_path` gives the folder either way, generating the synthetic dataset on first use.
"""

from __future__ import annotations

from pathlib import Path

PREFIX = "synthetic:"


def synthetic_reference(profile: str, seed: int) -> str:
    """`synthetic:<profile>:seed<seed>`."""
    return f"{PREFIX}{profile}:seed{int(seed)}"


def parse_reference(data: str) -> tuple[str, int] | None:
    """(profile, seed) of a synthetic reference; None for anything else (a folder). A
    reference that is malformed is a ValueError naming it."""
    if not data.startswith(PREFIX):
        return None
    parts = data.split(":")
    if len(parts) != 3 or not parts[2].startswith("seed") or not parts[2][4:].isdigit():
        raise ValueError(f"data {data!r}: expected {PREFIX}<profile>:seed<N>")
    return parts[1], int(parts[2][4:])


def dataset_path(data: str, *, progress: bool = True) -> Path:
    """The folder of `data`: the synthetic dataset it names (made on first use), else the
    folder itself."""
    parsed = parse_reference(data)
    if parsed is None:
        return Path(data)
    from bench.data.synth.writer import ensure_synthetic

    profile, seed = parsed
    return ensure_synthetic(profile, seed=seed, progress=progress)


__all__ = ["PREFIX", "dataset_path", "parse_reference", "synthetic_reference"]
