"""Configuration: --set parsing, the config hash and what it covers."""

import dataclasses
from dataclasses import replace

import pytest

from bench.recipe import kernels
from bench.recipe.config import (
    CONSTRAINTS,
    NOT_HASHED,
    PROFILES,
    SETTABLE,
    SETTINGS,
    RunConfig,
    check_settings,
    config_hash,
    flatten,
    parse_sets,
    parse_value,
    profile_values,
)
from bench.recipe.profiles_text import PROFILE_DESCRIPTIONS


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


# --- the settings table -------------------------------------------------------------------

#: `RunConfig.to_dict()`'s keys, in order (the order of a run's MLflow params); their names
#: and values are the run cache key, so a renamed key re-keys every cached run.
KEYS = (
    "model profile data window split seed epochs batch_size lr image_size width target_stride "
    "weight_decay dropout train_fraction augment rotation_deg shift amp channels_last patience "
    "min_delta budgets schedule allow_gaps data_seed timing_repeats threads cpu_isa world_size sync_bn "
    "model_args device num_workers"
).split()


@pytest.mark.parametrize(
    ("arguments", "expected"),
    [
        ({"model": "tdl_simplified", "profile": "smoke"}, "1e53a9a7312af5277e0c"),
        (
            {"model": "tdl_full", "profile": "quick",
             "sets": {"lr": 0.01, "amp": "off", "alpha": 8, "beta": 2}},
            "75fab6cda2a8df4b60c4",  # quick at 32 px, width 0.125, a 12-epoch budget
        ),
        (
            {"model": "tdl_simplified", "profile": "paper", "window": 16, "seed": 3,
             "split": "grouped", "sets": {"schedule": "cosine", "train_fraction": 0.5,
                                          "gamma": 0.25}},
            "60cb15b2275f272e02bf",
        ),
    ],
)  # fmt: skip
def test_hashes_of_known_configurations_are_pinned(monkeypatch, arguments, expected):
    from bench.lifecycle.harness import resolve_config

    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # the paper profile takes the thread count
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    # The paper profile's cpu_isa=native is hashed with the host's kernels: an AVX-512 one here.
    monkeypatch.setattr(kernels, "host_capability", lambda *args, **kwargs: "AVX512")
    monkeypatch.setattr(kernels.platform, "machine", lambda: "x86_64")
    config = resolve_config(**arguments)
    assert list(config.to_dict()) == KEYS
    assert config_hash(config, data_hash="x", code="y") == expected


def test_run_config_is_the_tables_run_settings():
    fields = dataclasses.fields(RunConfig)
    assert [f.name for f in fields] == KEYS
    assert [f.name for f in fields] == [s.name for s in SETTINGS.values() if s.run]
    defaults = {f.name: f.default for f in fields if f.default is not dataclasses.MISSING}
    assert defaults["amp"] == "off" and defaults["threads"] == 1 and defaults["shift"] == 0.125
    assert defaults["dropout"] is None and "epochs" not in defaults and "lr" not in defaults
    assert _config().model_args == {} and _config().model_args is not _config().model_args
    assert NOT_HASHED == {"device", "num_workers"}
    assert set(KEYS) - set(SETTABLE) == {"model", "profile", "data", "split", "model_args",
                                         "world_size"}  # fmt: skip
    assert list(CONSTRAINTS) == [k for k in KEYS if k not in
                                 {"model", "profile", "data", "split", "model_args"}]  # fmt: skip
    assert CONSTRAINTS["amp"].choices == ("off", "bf16", "fp16")


def test_profiles_take_their_values_from_the_table(monkeypatch):
    smoke, quick, paper = PROFILES["smoke"], PROFILES["quick"], PROFILES["paper"]
    assert (smoke.image_size, quick.image_size, paper.image_size) == (32, 32, 112)
    assert (smoke.epochs, quick.epochs, paper.epochs) == (2, 12, 200)
    assert (smoke.amp, quick.amp, paper.amp) == ("off", "off", "off")  # fp32 everywhere
    assert (smoke.seeds, quick.seeds, paper.seeds) == (1, 3, 1)
    assert (smoke.threads, quick.threads, paper.threads) == (1, 1, None)
    assert paper.synth == "paper" and quick.patience == 0 and quick.min_delta == 1e-4
    assert quick.reference_budgets == (6, 12, 24, 48, 96)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    monkeypatch.setenv("WORLD_SIZE", "2")
    values = profile_values("paper")
    assert (values["threads"], values["world_size"], values["schedule"]) == (3, 2, "none")
    assert profile_values("quick")["threads"] == 1  # the profile's own, not OMP_NUM_THREADS
    assert "synth" not in values and "seeds" not in values  # the profile's, not the run's


def test_a_table_that_cannot_build_a_profile_is_refused():
    def table(**changes):
        return {**SETTINGS, "epochs": dataclasses.replace(SETTINGS["epochs"], **changes)}

    check_settings(SETTINGS)
    with pytest.raises(
        ValueError, match="setting epochs of profile quick must be an integer >= 1, got 0"
    ):
        check_settings(table(profiles={"smoke": 2, "quick": 0, "paper": 200}))
    with pytest.raises(ValueError, match="setting epochs: no default and no value for paper"):
        check_settings(table(profiles={"smoke": 2, "quick": 20}))
    with pytest.raises(ValueError, match="setting epochs: unknown profiles fast"):
        check_settings(table(profiles={"smoke": 2, "quick": 20, "paper": 200, "fast": 1}))


def test_profile_descriptions_are_presentation_kept_out_of_the_config():
    assert set(PROFILE_DESCRIPTIONS) == set(PROFILES)
    assert not hasattr(PROFILES["quick"], "description")
