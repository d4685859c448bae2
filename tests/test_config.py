"""Configuration: --set parsing, the config hash and what it covers."""

from dataclasses import replace

import pytest

from bench.config import PROFILES, RunConfig, config_hash, flatten, parse_sets, parse_value


def _config(**kw) -> RunConfig:
    prof = PROFILES["smoke"]
    values = dict(
        model="tdl_simplified",
        profile="smoke",
        data="synthetic:smoke:seed0",
        window=32,
        split="random",
        seed=0,
        epochs=prof.epochs,
        batch_size=prof.batch_size,
        lr=prof.lr,
        image_size=prof.image_size,
        width=prof.width,
        target_stride=prof.target_stride,
    )
    values.update(kw)
    return RunConfig(**values)


def test_parse_values():
    assert parse_value("8") == 8 and isinstance(parse_value("8"), int)
    assert parse_value("1e-3") == pytest.approx(0.001)
    assert parse_value("1/8") == pytest.approx(0.125)
    assert parse_value("false") is False and parse_value("true") is True
    assert parse_value("off") == "off"  # amp=off stays a string
    assert parse_value("scene") == "scene"
    assert parse_sets(["alpha=8", "pathways=scene", "train-fraction=0.1"]) == {
        "alpha": 8,
        "pathways": "scene",
        "train_fraction": 0.1,
    }
    with pytest.raises(ValueError, match="key=value"):
        parse_sets(["alpha"])


def test_hash_covers_result_and_ignores_device():
    base = _config()
    h = config_hash(base, data_hash="d1", code="c1")
    assert config_hash(replace(base, device="cuda", num_workers=4), data_hash="d1", code="c1") == h
    assert config_hash(base, data_hash="d2", code="c1") != h
    assert config_hash(base, data_hash="d1", code="c2") != h
    for change in (
        {"window": 16},
        {"seed": 1},
        {"lr": 1e-4},
        {"augment": False},
        {"model_args": {"alpha": 8}},
        {"split": "grouped"},
        {"train_fraction": 0.1},
    ):
        assert config_hash(replace(base, **change), data_hash="d1", code="c1") != h, change


def test_dataset_path_does_not_enter_hash_but_content_does():
    a = _config(data="/data/one")
    b = _config(data="/elsewhere/one")
    assert config_hash(a, data_hash="x", code="c") == config_hash(b, data_hash="x", code="c")


def test_flatten_model_args():
    flat = flatten(_config(model_args={"alpha": 8, "pathways": "scene"}))
    assert flat["model_args.alpha"] == 8 and flat["model_args.pathways"] == "scene"
    assert "model_args" not in flat and flat["model"] == "tdl_simplified"
