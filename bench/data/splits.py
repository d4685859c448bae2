"""Identical splits of target frames into train / validation / test (docs/architecture.md "Splits", paper 4.1).

A split assigns TARGET frames (see `bench.data.windows`) to `n_folds` folds: all but two are
training folds, one is the validation fold and one the test fold (8 : 1 : 1 for the paper's
10 folds). Protocols:

- ``random`` (the paper's): targets shuffled with the seed into the folds.
- ``grouped`` (leakage-free): each segment is cut into contiguous blocks of `block_length`
  frames; a block goes to one fold whole, and targets whose window would reach into the previous
  block are dropped (a gap of one window), so no validation or test window shares a frame with
  a training window. The default block length is 4 x window, shortened only where the data is
  too small for it (`default_block_length`).
- ``condition:KEY=VALUE`` (generalisation; KEY one of object, angle, lux): every target of the
  matching conditions is the test set; the other targets are split at random into
  `n_folds - 1` folds, one for validation and the rest for training.

The split is saved as a manifest (`save_manifest`), whose sha256 is logged with every run, and
reused from disk (`load_or_make_split`).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from bench.data.windows import as_target_array, position_in_segment, segment_ids

PROTOCOLS = ("random", "grouped", "condition:KEY=VALUE")
CONDITION_KEYS = ("object", "angle", "lux")
MANIFEST_FORMAT = 1
ROLES = ("train", "val", "test")


@dataclass
class Split:
    """Target rows of each role (int64, sorted), and how they were drawn."""

    protocol: str
    seed: int
    train: np.ndarray
    val: np.ndarray
    test: np.ndarray
    n_folds: int = 10
    window: int | None = None  # grouped only: the window whose frames roles never share
    block_length: int | None = None  # grouped only
    train_fraction: float = 1.0
    train_subsample_seed: int | None = None

    def subsample_train(self, fraction: float, seed: int) -> Split:
        """A seeded subset of `fraction` of the training targets; val and test unchanged.

        Table 1 (f) trains on 10 % of the data. The kept targets stay sorted.
        """
        if not isinstance(fraction, (int, float)) or not 0.0 < fraction <= 1.0:
            raise ValueError(f"fraction: expected a number in (0, 1], got {fraction!r}")
        n_keep = max(1, int(round(fraction * len(self.train))))
        rng = np.random.default_rng(seed)
        keep = np.sort(rng.choice(len(self.train), size=n_keep, replace=False))
        return replace(
            self,
            train=self.train[keep],
            train_fraction=self.train_fraction * float(fraction),
            train_subsample_seed=int(seed),
        )

    def roles(self) -> dict[str, np.ndarray]:
        """The three target arrays by role name."""
        return {"train": self.train, "val": self.val, "test": self.test}


def make_split(
    frames: pd.DataFrame,
    targets: np.ndarray,
    protocol: str = "random",
    *,
    seed: int = 0,
    n_folds: int = 10,
    window: int = 32,
    block_length: int | None = None,
) -> Split:
    """Assign `targets` (rows of `frames`) to train / val / test under `protocol`.

    `window` is the LARGEST window in use (32), not a run's Δt; only ``grouped`` uses it (no
    frame of a training window is in a validation or test window of that length, so neither
    in any shorter window). `block_length` (``grouped`` only) defaults to 4 * window frames, or
    on data too small for that to a shorter length (`default_block_length`).
    ``random`` and ``condition`` splits do not depend on the window at all.
    """
    targets = _check_target_array(targets, len(frames))
    if not isinstance(n_folds, int) or n_folds < 3:
        raise ValueError(f"n_folds: expected an integer >= 3, got {n_folds!r}")
    if not isinstance(window, int) or window < 1:
        raise ValueError(f"window: expected a positive integer, got {window!r}")
    if protocol == "random":
        train, val, test = _random_roles(targets, n_folds, seed)
        return Split(protocol, seed, train, val, test, n_folds=n_folds)
    if protocol == "grouped":
        return _grouped_split(frames, targets, n_folds, seed, window, block_length)
    if protocol.startswith("condition:"):
        problem = condition_split_problem(frames, targets, protocol, n_folds=n_folds)
        if problem is not None:
            raise ValueError(f"protocol: {protocol!r}: {problem}")
        is_test = _condition_mask(frames, protocol)[2][targets]
        rest = targets[~is_test]
        folds = _shuffled_folds(rest, n_folds - 1, seed)
        val = np.sort(folds[-1])
        train = np.sort(np.concatenate(folds[:-1]))
        return Split(protocol, seed, train, val, targets[is_test].copy(), n_folds=n_folds)
    raise ValueError(
        f"protocol: unknown protocol {protocol!r}; expected one of {', '.join(PROTOCOLS)} "
        f"(KEY one of {', '.join(CONDITION_KEYS)}, e.g. condition:object=sponge)"
    )


def save_manifest(split: Split, frames: pd.DataFrame, path: Path) -> str:
    """Write the split's manifest to `path` and return the sha256 hex digest of its bytes.

    Line 1 is ``# split {json}`` with protocol, seed, n_folds, window, block_length and the
    role counts; then a CSV with columns condition,frame,role, one line per target in row
    order. The same split always gives the same bytes. Written to a temporary file and renamed,
    so an interrupted write never leaves a manifest that looks complete.
    """
    data = _manifest_bytes(split, frames)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return hashlib.sha256(data).hexdigest()


def load_manifest(path: Path, frames: pd.DataFrame) -> tuple[Split, str]:
    """Read a manifest written by `save_manifest`; return the split and the file's sha256.

    Raises ValueError naming the file when it does not parse or names a frame that `frames`
    does not hold.
    """
    path = Path(path)
    data = path.read_bytes()
    text = data.decode("utf-8")
    first, _, body = text.partition("\n")
    if not first.startswith("# split "):
        raise ValueError(f"{path}: line 1: expected '# split {{json}}', got {first[:60]!r}")
    try:
        header = json.loads(first[len("# split ") :])
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: line 1: header is not valid JSON ({err})") from err
    if header.get("format") != MANIFEST_FORMAT:
        raise ValueError(
            f"{path}: line 1: manifest format {header.get('format')!r}, expected {MANIFEST_FORMAT}"
        )
    table = pd.read_csv(io.StringIO(body), dtype={"condition": str, "frame": np.int64})
    if list(table.columns) != ["condition", "frame", "role"]:
        raise ValueError(f"{path}: line 2: expected columns condition,frame,role")
    bad_role = ~table["role"].isin(ROLES)
    if bad_role.any():
        line = int(np.argmax(bad_role.to_numpy())) + 3
        raise ValueError(f"{path}: line {line}: role must be one of {', '.join(ROLES)}")
    lookup = pd.DataFrame(
        {
            "condition": frames["condition"].astype(str).to_numpy(),
            "frame": frames["frame"].to_numpy(dtype=np.int64),
            "row": np.arange(len(frames), dtype=np.int64),
        }
    )
    merged = table.merge(lookup, on=["condition", "frame"], how="left", sort=False)
    if merged["row"].isna().any():
        line = int(np.argmax(merged["row"].isna().to_numpy())) + 3
        missing = table.iloc[line - 3]
        raise ValueError(
            f"{path}: line {line}: frame {missing['frame']} of condition "
            f"{missing['condition']!r} is not in the dataset; the manifest belongs to other data"
        )
    rows = merged["row"].to_numpy(dtype=np.int64)
    roles = {role: np.sort(rows[(merged["role"] == role).to_numpy()]) for role in ROLES}
    split = Split(
        protocol=header["protocol"],
        seed=int(header["seed"]),
        train=roles["train"],
        val=roles["val"],
        test=roles["test"],
        n_folds=int(header["n_folds"]),
        window=header.get("window"),
        block_length=header.get("block_length"),
        train_fraction=float(header.get("train_fraction", 1.0)),
        train_subsample_seed=header.get("train_subsample_seed"),
    )
    return split, hashlib.sha256(data).hexdigest()


def load_or_make_split(
    frames: pd.DataFrame,
    targets: np.ndarray,
    protocol: str,
    *,
    seed: int,
    content_hash: str,
    window: int = 32,
    cache_dir: Path | None = None,
    n_folds: int = 10,
) -> tuple[Split, Path, str]:
    """The split for (dataset, protocol, seed, targets), from its manifest on disk or new.

    Manifests live under `cache_dir` (default ``cache_root()/"splits"``), named by the content
    hash, the protocol, the seed, n_folds, the window (``grouped`` only: the other protocols do
    not depend on it, so Δt=16 and Δt=32 runs share one manifest) and a signature of the target
    rows (which encodes the largest window and the stride λ). Returns (split, manifest path,
    sha256).
    """
    targets = _check_target_array(targets, len(frames))
    if cache_dir is None:
        from bench.recipe.paths import cache_root

        cache_dir = cache_root() / "splits"
    cache_dir = Path(cache_dir)
    targets_signature = hashlib.sha256(targets.astype("<i8").tobytes()).hexdigest()[:12]
    slug = re.sub(r"[^A-Za-z0-9]+", "-", protocol).strip("-")
    window_part = f"_w{window}" if protocol == "grouped" else ""
    name = (
        f"{content_hash[:16]}_{slug}_seed{seed}_folds{n_folds}{window_part}"
        f"_t{targets_signature}.csv"
    )
    path = cache_dir / name
    if path.exists():
        split, sha = load_manifest(path, frames)
        if split.protocol != protocol or split.seed != seed:
            raise ValueError(
                f"{path}: holds protocol={split.protocol!r} seed={split.seed}, expected "
                f"protocol={protocol!r} seed={seed}; delete the file to remake it"
            )
        kept = np.concatenate([split.train, split.val, split.test])
        if not np.isin(kept, targets).all():
            raise ValueError(
                f"{path}: names targets that are not among the given targets; delete the file "
                "to remake it"
            )
        return split, path, sha
    split = make_split(frames, targets, protocol, seed=seed, n_folds=n_folds, window=window)
    sha = save_manifest(split, frames, path)
    return split, path, sha


def _random_roles(
    targets: np.ndarray, n_folds: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    folds = _shuffled_folds(targets, n_folds, seed)
    train = np.sort(np.concatenate(folds[:-2]))
    return train, np.sort(folds[-2]), np.sort(folds[-1])


def _shuffled_folds(targets: np.ndarray, n_folds: int, seed: int) -> list[np.ndarray]:
    """`targets` shuffled with `seed` and cut into `n_folds` folds whose sizes differ by <= 1."""
    if targets.size < n_folds:
        raise ValueError(
            f"targets: {targets.size} targets cannot fill {n_folds} folds; expected at least "
            f"{n_folds}"
        )
    shuffled = np.random.default_rng(seed).permutation(targets)
    return np.array_split(shuffled, n_folds)


def default_block_length(
    frames: pd.DataFrame, targets: np.ndarray, n_folds: int, window: int, *, seed: int = 0
) -> int:
    """The ``grouped`` block length when none is given: 4 * window, if the data allows it.

    Where 4 * window gives no usable split (fewer blocks with targets than folds, or an empty
    validation or test fold: a small dataset such as the smoke profile's 80-frame conditions),
    the largest shorter length above `window` that does. Every block drops its first
    window - 1 frames as the gap, so the longest blocks that work keep the most targets. The
    data alone decides it (and the seed, which orders the blocks), so the length is the same
    on every call, and data on which 4 * window works keeps exactly its split. Raises
    ValueError naming the numbers when no length above `window` works.
    """
    preferred = 4 * window
    first_problem = None
    for length in range(preferred, window, -1):
        problem = _grouped_assignment(frames, targets, n_folds, seed, window, length)[1]
        if problem is None:
            return length
        first_problem = first_problem or problem
    raise ValueError(
        f"{first_problem} at the default block_length={preferred} (4 x window), and no shorter "
        f"block_length down to {window + 1} (window + 1) does better; use more data or fewer "
        "folds"
    )


def _grouped_split(
    frames: pd.DataFrame,
    targets: np.ndarray,
    n_folds: int,
    seed: int,
    window: int,
    block_length: int | None,
) -> Split:
    """`make_split`'s ``grouped`` protocol (`block_length` None: `default_block_length`)."""
    if block_length is None:
        block_length = default_block_length(frames, targets, n_folds, window, seed=seed)
    if not isinstance(block_length, int) or block_length <= window:
        raise ValueError(
            f"block_length: expected an integer larger than window={window}, got {block_length!r}"
        )
    roles, problem = _grouped_assignment(frames, targets, n_folds, seed, window, block_length)
    if problem is not None:
        raise ValueError(f"{problem}; use a shorter block_length or more data")
    train, val, test = roles
    return Split("grouped", seed, train, val, test, n_folds=n_folds, window=window,
                 block_length=block_length)  # fmt: skip


def _grouped_assignment(
    frames: pd.DataFrame,
    targets: np.ndarray,
    n_folds: int,
    seed: int,
    window: int,
    block_length: int,
) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray] | None, str | None]:
    """(train, val, test) of a grouped split, or (None, why not) when these blocks give none."""
    position = position_in_segment(frames)[targets]
    # A target is kept only when its whole window lies in its own block: the first window-1
    # frames of every block are the gap that separates it from the block before.
    in_block = position % block_length >= window - 1
    kept = targets[in_block]
    block_in_segment = position[in_block] // block_length
    segment = segment_ids(frames)[kept]
    if kept.size == 0:
        return None, f"block_length: no target's window fits in a block of {block_length} frames"
    block_key = segment * (int(block_in_segment.max()) + 1) + block_in_segment
    blocks, block_of_target, block_sizes = np.unique(
        block_key, return_inverse=True, return_counts=True
    )
    if blocks.size < n_folds:
        return None, f"block_length: only {blocks.size} blocks of targets for {n_folds} folds"
    order = np.random.default_rng(seed).permutation(blocks.size)
    # Cut the shuffled blocks into folds of (nearly) equal target counts: a block goes to the
    # fold in which its middle target falls.
    middle = np.cumsum(block_sizes[order]) - block_sizes[order] / 2.0
    fold_of_shuffled = np.minimum((middle * n_folds / kept.size).astype(np.int64), n_folds - 1)
    fold_of_block = np.empty(blocks.size, dtype=np.int64)
    fold_of_block[order] = fold_of_shuffled
    fold = fold_of_block[block_of_target]
    train = kept[fold < n_folds - 2]
    val = kept[fold == n_folds - 2]
    test = kept[fold == n_folds - 1]
    if val.size == 0 or test.size == 0:
        return None, (
            f"block_length: the grouped split into blocks of {block_length} frames left the "
            "validation or test fold empty"
        )
    return (train, val, test), None


def condition_split_problem(
    frames: pd.DataFrame,
    targets: np.ndarray,
    protocol: str,
    *,
    n_folds: int = 10,
    data: str = "the dataset",
) -> str | None:
    """Why ``condition:KEY=VALUE`` gives no usable split of `targets`, or None when it does.

    Read from the frames table alone, so a table can tell before training: no frame matches
    (the data has no such condition), the matching conditions hold no target to test on, or
    the other conditions hold fewer targets than their `n_folds - 1` training and validation
    folds need (none at all where every condition matches). `data` names the dataset in the
    reason. Raises ValueError for a protocol not of the form condition:KEY=VALUE.
    """
    key, value, mask = _condition_mask(frames, protocol)
    spec = f"{key}={value}"
    if not mask.any():
        present = ", ".join(map(str, sorted(frames[key].unique())))
        return f"no condition with {spec} in {data} ({key} values present: {present})"
    held_out = mask[_check_target_array(targets, len(frames))]
    if not held_out.any():
        return f"the conditions with {spec} in {data} hold no target frame to test on"
    rest = int(np.count_nonzero(~held_out))
    if rest == 0:
        return f"holding out {spec} leaves nothing to train on: every condition of {data} has it"
    if rest < n_folds - 1:
        return (
            f"holding out {spec} leaves {rest} targets of {data} to train and validate on; "
            f"{n_folds - 1} folds need at least {n_folds - 1}"
        )
    return None


def _condition_mask(frames: pd.DataFrame, protocol: str) -> tuple[str, str, np.ndarray]:
    """KEY, VALUE and the boolean mask of the rows whose condition matches them."""
    spec = protocol[len("condition:") :]
    key, sep, value = spec.partition("=")
    if not protocol.startswith("condition:") or not sep or key not in CONDITION_KEYS or not value:
        raise ValueError(
            f"protocol: {protocol!r} is not of the form condition:KEY=VALUE with KEY one of "
            f"{', '.join(CONDITION_KEYS)} (e.g. condition:object=sponge)"
        )
    column = frames[key]
    if key == "object":
        wanted = value.replace(" ", "").lower()
        return key, value, column.astype(str).str.replace(" ", "").str.lower().to_numpy() == wanted
    try:
        wanted_number = int(value)
    except ValueError:
        raise ValueError(
            f"protocol: {protocol!r}: {key} must be an integer, got {value!r}; present "
            f"values: {', '.join(map(str, sorted(column.unique())))}"
        ) from None
    return key, value, column.to_numpy() == wanted_number


def _check_target_array(targets: np.ndarray, n_frames: int) -> np.ndarray:
    targets = as_target_array(targets, n_frames)
    if np.any(np.diff(targets) <= 0):
        raise ValueError("targets: expected strictly increasing rows (as from target_rows)")
    return targets


def _manifest_bytes(split: Split, frames: pd.DataFrame) -> bytes:
    header = {
        "format": MANIFEST_FORMAT,
        "protocol": split.protocol,
        "seed": int(split.seed),
        "n_folds": int(split.n_folds),
        "window": split.window,
        "block_length": split.block_length,
        "train_fraction": split.train_fraction,
        "train_subsample_seed": split.train_subsample_seed,
        "counts": {role: int(rows.size) for role, rows in split.roles().items()},
    }
    rows = np.concatenate([split.train, split.val, split.test]).astype(np.int64)
    role_codes = np.repeat(np.arange(3), [split.train.size, split.val.size, split.test.size])
    if np.unique(rows).size != rows.size:
        raise ValueError("split: a target row is in more than one role")
    order = np.argsort(rows, kind="stable")
    rows, role_codes = rows[order], role_codes[order]
    condition = frames["condition"].astype(str).to_numpy()[rows]
    frame = frames["frame"].to_numpy(dtype=np.int64)[rows]
    buffer = io.StringIO()
    buffer.write("# split " + json.dumps(header, sort_keys=True, separators=(",", ":")) + "\n")
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["condition", "frame", "role"])
    writer.writerows(zip(condition, frame.tolist(), (ROLES[c] for c in role_codes)))
    return buffer.getvalue().encode("utf-8")
