"""Identical splits: fold sizes, roles, grouped leakage, condition hold-out, manifests, and
seeds crossed with splits (each seed its own split, shared by every model of that seed)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from bench.data.splits import (
    condition_split_problem,
    load_manifest,
    load_or_make_split,
    make_split,
    save_manifest,
)
from bench.data.windows import target_rows, window_frame_rows

CONDITIONS = [  # (condition folder, object, angle, lux)
    ("sponge_0_50", "sponge", 0, 350),
    ("sponge_10_75", "sponge", 10, 550),
    ("tube_0_100", "tube", 0, 750),
    ("papercup_10_70", "papercup", 10, 550),
]


def frames_table(n_per_condition: int) -> pd.DataFrame:
    """Four conditions of frames 1..n, in the layout of DatasetIndex.frames."""
    rows = [
        (name, obj, angle, lux, f, f"/data/{name}/{f}.jpg", 0.01 * f)
        for name, obj, angle, lux in CONDITIONS
        for f in range(1, n_per_condition + 1)
    ]
    return pd.DataFrame(
        rows, columns=["condition", "object", "angle", "lux", "frame", "path", "force"]
    )


def assert_disjoint_roles(split) -> None:
    for rows in (split.train, split.val, split.test):
        assert rows.dtype == np.int64
        assert np.all(np.diff(rows) > 0)
    everything = np.concatenate([split.train, split.val, split.test])
    assert np.unique(everything).size == everything.size, "a target is in two roles"


def test_random_split_is_8_1_1_and_covers_every_target():
    frames = frames_table(200)
    targets = target_rows(frames, 32)
    assert targets.size == 4 * 169  # frames 32..200 of each condition
    split = make_split(frames, targets, "random", seed=3)
    assert_disjoint_roles(split)
    # 676 targets in 10 folds: six folds of 68 and four of 67.
    assert len(split.val) in (67, 68) and len(split.test) in (67, 68)
    assert len(split.train) == 676 - len(split.val) - len(split.test)
    assert 8 * 67 <= len(split.train) <= 8 * 68
    assert np.array_equal(np.sort(np.concatenate([split.train, split.val, split.test])), targets)
    # Windows 16 and 32 use the same targets: the split does not depend on the run's window.
    assert np.array_equal(make_split(frames, targets, "random", seed=3, window=16).test, split.test)


def test_random_split_seed_changes_the_assignment():
    frames = frames_table(100)
    targets = target_rows(frames, 32)
    a = make_split(frames, targets, "random", seed=0)
    b = make_split(frames, targets, "random", seed=0)
    c = make_split(frames, targets, "random", seed=1)
    assert np.array_equal(a.test, b.test) and np.array_equal(a.train, b.train)
    assert not np.array_equal(a.test, c.test)


def test_grouped_split_shares_no_frame_between_training_and_held_out_windows():
    frames = frames_table(400)
    targets = target_rows(frames, 32)
    split = make_split(frames, targets, "grouped", seed=0, window=32)
    assert split.block_length == 128
    assert_disjoint_roles(split)
    # Per condition: blocks at positions 0-127, 128-255, 256-383 keep positions 31-127 etc.
    # (97 targets each); the last 16 frames (384-399) hold none. 4 x 3 x 97 = 1164 targets.
    kept = np.concatenate([split.train, split.val, split.test])
    assert kept.size == 1164
    assert set(np.unique(kept % 400 % 128)) == set(range(31, 128))
    # 12 equal blocks into 10 folds: val and test hold one or two blocks each.
    assert len(split.val) in (97, 194) and len(split.test) in (97, 194)
    train_frames = window_frame_rows(split.train, 32)
    held_out_frames = window_frame_rows(np.concatenate([split.val, split.test]), 32)
    assert np.intersect1d(train_frames, held_out_frames).size == 0
    # The same check fails for a random split, so it is a real check.
    random = make_split(frames, targets, "random", seed=0)
    shared = np.intersect1d(
        window_frame_rows(random.train, 32),
        window_frame_rows(np.concatenate([random.val, random.test]), 32),
    )
    assert shared.size > 0


def test_grouped_split_needs_enough_blocks():
    frames = frames_table(200)
    targets = target_rows(frames, 32)
    # A given block_length is used as given: 128 cuts each condition into 0-127 and 128-199,
    # 2 blocks with targets each, 8 in all.
    with pytest.raises(ValueError, match="only 8 blocks of targets for 10 folds; use a shorter"):
        make_split(frames, targets, "grouped", block_length=128)
    with pytest.raises(ValueError, match="block_length"):
        make_split(frames, targets, "grouped", block_length=32)


def test_grouped_default_block_length_shrinks_on_small_data():
    frames = frames_table(200)  # targets at positions 31..199 of each condition
    targets = target_rows(frames, 32)
    split = make_split(frames, targets, "grouped", seed=0)
    # A third block per condition needs a target at 2L + 31 <= 199, so L <= 84: blocks 0-83,
    # 84-167, 168-251 keep positions 31-83 (53), 115-167 (53) and 199 (1). 4 x 3 = 12 blocks
    # of 4 x 107 = 428 targets; every L from 85 to 128 gives 2 blocks per condition, 8 in all.
    assert split.block_length == 84
    assert_disjoint_roles(split)
    kept = np.concatenate([split.train, split.val, split.test])
    assert kept.size == 428
    expected = {*range(31, 84), *range(115, 168), 199}
    assert set(np.unique(kept % 200)) == expected
    with pytest.raises(ValueError, match="only 8 blocks of targets for 10 folds"):
        make_split(frames, targets, "grouped", seed=0, block_length=85)
    train_frames = window_frame_rows(split.train, 32)
    held_out_frames = window_frame_rows(np.concatenate([split.val, split.test]), 32)
    assert np.intersect1d(train_frames, held_out_frames).size == 0
    # The manifest header records the length it used.
    again = make_split(frames, targets, "grouped", seed=0)
    assert again.block_length == 84 and np.array_equal(again.test, split.test)


def test_grouped_default_block_length_error_names_the_numbers():
    # 64 frames per condition: targets at positions 31..63. A second block needs a target at
    # L + 31 <= 63, so L <= 32 = window: every L from 33 to 128 gives 1 block per condition.
    frames = frames_table(64)
    with pytest.raises(
        ValueError,
        match=r"only 4 blocks of targets for 10 folds at the default block_length=128 "
        r"\(4 x window\), and no shorter block_length down to 33 \(window \+ 1\)",
    ):
        make_split(frames, target_rows(frames, 32), "grouped")


def test_condition_split_holds_out_exactly_the_matching_conditions():
    frames = frames_table(100)
    targets = target_rows(frames, 32)  # 69 per condition
    split = make_split(frames, targets, "condition:object=sponge", seed=0)
    assert_disjoint_roles(split)
    assert set(frames.loc[split.test, "object"]) == {"sponge"}
    assert len(split.test) == 2 * 69
    assert set(frames.loc[np.concatenate([split.train, split.val]), "object"]) == {
        "tube",
        "papercup",
    }
    # The 138 other targets split 8:1 (9 folds: val 15 or 16).
    assert len(split.val) in (15, 16) and len(split.train) == 138 - len(split.val)
    by_angle = make_split(frames, targets, "condition:angle=10", seed=0)
    assert set(frames.loc[by_angle.test, "condition"]) == {"sponge_10_75", "papercup_10_70"}
    by_lux = make_split(frames, targets, "condition:lux=750", seed=0)
    assert set(frames.loc[by_lux.test, "condition"]) == {"tube_0_100"}
    # "paper cup" is the other spelling of papercup.
    spelled = make_split(frames, targets, "condition:object=paper cup", seed=0)
    assert set(frames.loc[spelled.test, "condition"]) == {"papercup_10_70"}


def test_condition_split_problem_names_what_the_data_lacks():
    frames = frames_table(100)  # 69 targets per condition
    targets = target_rows(frames, 32)
    assert condition_split_problem(frames, targets, "condition:object=sponge") is None
    assert condition_split_problem(frames, targets, "condition:lux=999", data="d") == (
        "no condition with lux=999 in d (lux values present: 350, 550, 750)"
    )
    # Only the two 550-lux conditions: holding 550 out holds out all 138 targets.
    bright = frames[frames["lux"] == 550].reset_index(drop=True)
    assert condition_split_problem(bright, target_rows(bright, 32), "condition:lux=550") == (
        "holding out lux=550 leaves nothing to train on: every condition of the dataset has it"
    )
    # 40 frames at stride 4: targets at positions 31, 35 and 39 of each condition, 12 in all.
    # Holding out the 550-lux pair leaves 2 x 3 = 6 targets for 9 folds.
    short = frames_table(40)
    sparse = target_rows(short, 32, stride=4)
    assert sparse.size == 12
    message = "holding out lux=550 leaves 6 targets of the dataset to train and validate on"
    assert condition_split_problem(short, sparse, "condition:lux=550").startswith(message)
    with pytest.raises(ValueError, match=message + "; 9 folds need at least 9"):
        make_split(short, sparse, "condition:lux=550")
    # tube_0_100 cut to 20 frames: none has 31 frames behind it, so lux 750 has no target.
    cut = frames[(frames["condition"] != "tube_0_100") | (frames["frame"] <= 20)]
    cut = cut.reset_index(drop=True)
    assert condition_split_problem(cut, target_rows(cut, 32), "condition:lux=750") == (
        "the conditions with lux=750 in the dataset hold no target frame to test on"
    )


@pytest.mark.parametrize(
    ("protocol", "message"),
    [
        ("kfold", "unknown protocol 'kfold'; expected one of random, grouped"),
        ("condition", "unknown protocol 'condition'"),
        ("condition:colour=red", "KEY one of object, angle, lux"),
        (
            "condition:object=banana",
            "no condition with object=banana in the dataset \\(object values present: papercup, "
            "sponge, tube\\)",
        ),
        ("condition:angle=steep", "angle must be an integer, got 'steep'; present values: 0, 10"),
        ("condition:lux=999", "lux values present: 350, 550, 750"),
    ],
)
def test_bad_protocol_is_refused_with_the_allowed_values(protocol, message):
    frames = frames_table(50)
    with pytest.raises(ValueError, match=message):
        make_split(frames, target_rows(frames, 32), protocol)


def test_subsample_train_keeps_val_and_test():
    frames = frames_table(100)
    split = make_split(frames, target_rows(frames, 32), "random", seed=0)
    small = split.subsample_train(0.1, seed=5)
    assert len(small.train) == round(0.1 * len(split.train))
    assert np.isin(small.train, split.train).all() and np.all(np.diff(small.train) > 0)
    assert np.array_equal(small.val, split.val) and np.array_equal(small.test, split.test)
    assert np.array_equal(split.subsample_train(0.1, seed=5).train, small.train)
    assert not np.array_equal(split.subsample_train(0.1, seed=6).train, small.train)
    assert np.array_equal(split.subsample_train(1.0, seed=5).train, split.train)
    for bad in (0.0, 1.5, -0.1):
        with pytest.raises(ValueError, match=r"fraction: expected a number in \(0, 1\]"):
            split.subsample_train(bad, seed=0)


def test_manifest_bytes_hash_and_round_trip(tmp_path):
    frames = frames_table(60)
    targets = target_rows(frames, 32)
    split = make_split(frames, targets, "random", seed=0)
    sha_a = save_manifest(split, frames, tmp_path / "a.csv")
    sha_b = save_manifest(make_split(frames, targets, seed=0), frames, tmp_path / "b.csv")
    sha_c = save_manifest(make_split(frames, targets, seed=1), frames, tmp_path / "c.csv")
    assert sha_a == sha_b and sha_a != sha_c
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    lines = (tmp_path / "a.csv").read_text().splitlines()
    header = json.loads(lines[0].removeprefix("# split "))
    assert header["protocol"] == "random" and header["seed"] == 0 and header["n_folds"] == 10
    # 4 x 29 = 116 targets: folds of 12, 12, 12, 12, 12, 12, 11, 11, 11 (val), 11 (test).
    assert header["counts"] == {"train": 94, "val": 11, "test": 11}
    assert lines[1] == "condition,frame,role"
    # Targets in row order: the first is sponge_0_50's frame 32.
    assert lines[2].startswith("sponge_0_50,32,")
    assert len(lines) == 2 + targets.size
    loaded, sha = load_manifest(tmp_path / "a.csv", frames)
    assert sha == sha_a
    for role in ("train", "val", "test"):
        assert np.array_equal(getattr(loaded, role), getattr(split, role))


def test_manifest_of_other_data_is_refused(tmp_path):
    frames = frames_table(60)
    save_manifest(make_split(frames, target_rows(frames, 32)), frames, tmp_path / "m.csv")
    with pytest.raises(ValueError, match=r"m.csv: line 3: frame 32 of condition 'sponge_0_50'"):
        load_manifest(tmp_path / "m.csv", frames[frames["object"] != "sponge"])


def test_load_or_make_split_reuses_the_manifest(tmp_path):
    frames = frames_table(200)
    targets = target_rows(frames, 32)
    split, path, sha = load_or_make_split(
        frames, targets, "grouped", seed=0, content_hash="abc123", window=16, cache_dir=tmp_path
    )
    assert path.parent == tmp_path and path.exists()
    mtime = path.stat().st_mtime_ns
    again, path_again, sha_again = load_or_make_split(
        frames, targets, "grouped", seed=0, content_hash="abc123", window=16, cache_dir=tmp_path
    )
    assert (path_again, sha_again) == (path, sha)
    assert path.stat().st_mtime_ns == mtime
    assert np.array_equal(again.test, split.test) and again.block_length == 64
    # Another seed or another target stride is another manifest.
    _, path_seed, sha_seed = load_or_make_split(
        frames, targets, "grouped", seed=1, content_hash="abc123", window=16, cache_dir=tmp_path
    )
    _, path_stride, _ = load_or_make_split(
        frames,
        target_rows(frames, 32, stride=2),
        "grouped",
        seed=0,
        content_hash="abc123",
        window=16,
        cache_dir=tmp_path,
    )
    assert len({path, path_seed, path_stride}) == 3 and sha_seed != sha


def test_random_split_manifest_is_shared_by_window_16_and_32_runs(tmp_path):
    frames = frames_table(100)
    targets = target_rows(frames, 32)
    found = [
        load_or_make_split(
            frames, targets, "random", seed=0, content_hash="h", window=w, cache_dir=tmp_path
        )
        for w in (16, 32)
    ]
    assert found[0][1:] == found[1][1:]  # same manifest path and sha256
    assert len(list(tmp_path.iterdir())) == 1


def test_each_seed_trains_on_its_own_split_and_every_model_of_a_seed_on_the_same(store):
    """Seeds crossed with splits (bench.recipe.prepare.prepare_data): at the smoke profile,
    seed 0 and seed 1 of one model have different split manifests (their sha256 differ, and
    so do their test folds), while two models of one seed share that seed's manifest byte for
    byte, so the rows of a table stay paired seed by seed. A `train_fraction` subset is
    drawn from its own seed's training fold, validation and test as that seed's."""
    from bench.lifecycle.resolve import resolve_config
    from bench.recipe.prepare import prepare_data

    def prepared(model, seed, **sets):
        config = resolve_config(model, profile="smoke", seed=seed, sets=sets)
        return prepare_data(config, progress=False)

    resnet = [prepared("resnet50", seed) for seed in (0, 1)]
    tdl = [prepared("tdl_simplified", seed) for seed in (0, 1)]
    assert resnet[0].split_hash != resnet[1].split_hash
    assert not np.array_equal(resnet[0].split.test, resnet[1].split.test)
    assert [d.split.seed for d in resnet] == [0, 1] and "_seed1_" in resnet[1].split_path.name
    for ours, theirs in zip(resnet, tdl):
        assert ours.split_hash == theirs.split_hash and ours.split_path == theirs.split_path
        assert np.array_equal(ours.split.test, theirs.split.test)
    small = prepared("resnet50", 1, train_fraction=0.1)
    assert small.split_hash == resnet[1].split_hash  # the manifest is the seed's full split
    assert np.isin(small.split.train, resnet[1].split.train).all()
    assert len(small.split.train) == round(0.1 * len(resnet[1].split.train))
    assert np.array_equal(small.split.test, resnet[1].split.test)
    assert np.array_equal(small.split.val, resnet[1].split.val)
