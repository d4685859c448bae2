"""The synthetic dataset: physics on hand-worked numbers, determinism, layout, noise floor."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bench.data import synth
from bench.data.layout import load_dataset
from bench.data.synth import (
    GENERATOR_VERSION,
    SYNTH_PROFILES,
    PaperCupLaw,
    SpongeLaw,
    StaplerLaw,
    TubeLaw,
    ensure_synthetic,
    generate,
    press_papercup,
    press_sponge,
    press_stapler,
    press_tube,
    simulate_condition,
    writer,
)

DT = 1.0 / 120.0
# Two conditions of 40 frames at 48 px: a fraction of a second.
TINY = replace(
    SYNTH_PROFILES["smoke"],
    profile="tiny",
    objects=("sponge", "papercup"),
    angles=(10,),
    frames_per_group=40,
    image_size=48,
)


# Every test in its own folder, with its own cache (and store).
pytestmark = pytest.mark.usefixtures("new_store")


def files_of(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


# --- contact laws, on numbers worked out by hand ----------------------------------------


def test_sponge_unloads_lower_than_it_loads_at_equal_depth():
    law = SpongeLaw()  # k 0.10, n 1.4, alpha 0.01 s/mm, tau 0.5 s
    # Down at 10 mm/s to 6 mm, then up at 2 mm/s; read both passes at 3 mm.
    down = np.arange(0, 721) / 120.0 * 10.0  # 0 .. 6 mm in 0.05 mm steps
    down = down[down <= 6.0]
    up = 6.0 - np.arange(1, 361) / 120.0 * 2.0  # 6 .. 0 mm
    tip = np.concatenate([down, up])
    velocity = np.concatenate([np.full(len(down), 10.0), np.full(len(up), -2.0)])
    forces, surfaces = press_sponge(law, tip, velocity, DT, {})
    forces = np.asarray(forces)
    loading = forces[np.flatnonzero(np.isclose(down, 3.0))[0]]
    unloading = forces[len(down) + np.flatnonzero(np.isclose(up, 3.0))[0]]
    elastic = 0.10 * 3.0**1.4  # 0.4655 N
    assert loading == pytest.approx(elastic * (1 + 0.01 * 10.0))  # 0.5121 N
    assert unloading == pytest.approx(elastic * (1 - 0.5 * 2.0 / 3.0))  # 0.3104 N
    # Rising at 2 mm/s the foam keeps up (d / tau > 2 mm/s) down to 1 mm, then lets go.
    surfaces = np.asarray(surfaces)
    deep = tip >= 1.01
    assert surfaces[deep] == pytest.approx(tip[deep])
    assert forces[len(down) :][up < 0.99].max() == 0.0


def test_sponge_surface_lags_a_fast_retreat_with_zero_force():
    law = SpongeLaw(recovery_tau=0.5)
    tip = np.array([6.0, 6.0, 0.0, -5.0, -5.0])  # the probe leaves at once
    forces, surfaces = press_sponge(law, tip, np.zeros(5), DT, {})
    assert forces[0] == pytest.approx(0.10 * 6.0**1.4)
    assert forces[2:] == [0.0, 0.0, 0.0]
    # The dent recovers as exp(-t / tau): still 6 * exp(-3 / 60) mm three frames later.
    assert surfaces[4] == pytest.approx(6.0 * math.exp(-3 * DT / 0.5))


def test_paper_cup_buckles_and_the_force_drops():
    law = PaperCupLaw()  # k 2 N/mm, d_c 1.6 mm, r 0.45, k2 0.12 N/mm
    tip = np.array([1.5] + [2.0] * 60)
    forces, _, folds = press_papercup(law, tip, np.zeros(len(tip)), DT, {})
    assert forces[0] == pytest.approx(2.0 * 1.5)  # 3.0 N before buckling
    assert folds[-1] == pytest.approx(1.0, abs=1e-6)
    assert forces[-1] == pytest.approx(0.45 * 2.0 * 1.6 + 0.12 * (2.0 - 1.6), abs=1e-5)  # 1.488
    # Released, the wall unfolds with tau 0.3 s: after 36 frames (0.3 s) fold = exp(-1).
    _, _, later = press_papercup(law, np.full(36, -3.0), np.zeros(36), DT, {"fold": 1.0})
    assert later[-1] == pytest.approx(math.exp(-1.0))


def test_tube_is_hertz_like():
    law = TubeLaw()  # k 0.15, n 1.5, alpha 0.004 s/mm
    forces, surfaces = press_tube(law, np.array([-1.0, 4.0, 4.0]), np.array([0, 0, 5.0]), DT, {})
    assert forces == pytest.approx([0.0, 0.15 * 8.0, 0.15 * 8.0 * (1 + 0.004 * 5.0)])
    assert surfaces == [0.0, 4.0, 4.0]


def test_stapler_hinge_friction_makes_loading_and_unloading_differ():
    law = StaplerLaw()  # kc 15, preload 1.2, kh 0.35, friction 0.2
    forces, arm = press_stapler(law, np.array([3.0, 4.0, 3.0]), np.zeros(3), DT, {})
    # Loading: 15 (3 - a) = 1.2 + 0.35 a + 0.2 -> a = 43.6 / 15.35.
    assert arm[0] == pytest.approx(43.6 / 15.35)
    assert forces[0] == pytest.approx(1.2 + 0.35 * arm[0] + 0.2)  # 2.394 N
    # Back at 3 mm from above: 15 (3 - a) = 1.2 + 0.35 a - 0.2 -> a = 44.0 / 15.35.
    assert arm[2] == pytest.approx(44.0 / 15.35)
    assert forces[2] == pytest.approx(1.2 + 0.35 * arm[2] - 0.2)  # 2.003 N
    # Below the preload the arm does not move: a stiff contact only.
    small, still = press_stapler(law, np.array([0.05]), np.zeros(1), DT, {})
    assert still == [0.0] and small[0] == pytest.approx(15 * 0.05)


# --- a whole condition ------------------------------------------------------------------


@pytest.mark.parametrize("obj", ["sponge", "papercup", "tube", "stapler"])
def test_force_near_zero_out_of_contact_positive_in_contact(obj):
    spec = replace(SYNTH_PROFILES["quick"], objects=(obj,), angles=(20,), lux_levels=(550,))
    track = simulate_condition(spec, 0)
    free = track.force == 0.0
    assert free.sum() > 50 and (~free).sum() > 50
    # Out of contact the load cell reads its offset plus noise: near zero, some negative.
    assert np.abs(track.label[free]).max() < 0.08
    assert (track.label[free] < 0).any()
    # Pressing down and touching (a recovering sponge may still be below the tip).
    pressed = (track.tip > 1.5) & (track.tip >= track.surface - 1e-9) & (track.tip_velocity >= 0)
    assert pressed.sum() > 20
    assert track.force[pressed].min() > 0.1
    assert 1.0 < track.label.max() < 8.0  # a few newtons
    # Group boundaries tile frames 1..N.
    bounds = [(g["first_frame"], g["last_frame"]) for g in track.groups]
    assert bounds[0][0] == 1 and bounds[-1][1] == len(track.label)
    assert all(b[0] == a[1] + 1 for a, b in zip(bounds, bounds[1:]))


def test_sponge_dent_is_visible_while_the_force_is_zero():
    spec = replace(SYNTH_PROFILES["quick"], objects=("sponge",), angles=(0,), lux_levels=(350,))
    track = simulate_condition(spec, 0)
    lagging = (track.surface > 1.0) & (track.force == 0.0)
    assert lagging.sum() > 10  # same picture of a dent, two different forces: history matters


def test_tilted_rod_reads_the_axial_force():
    law = TubeLaw()
    spec0 = replace(SYNTH_PROFILES["smoke"], objects=("tube",), angles=(0,), material_variation=0)
    spec30 = replace(spec0, angles=(30,))
    a, b = simulate_condition(spec0, 0), simulate_condition(spec30, 0)
    assert np.allclose(a.tip, b.tip)  # same seed, same condition index: same motion
    assert np.allclose(b.force, a.force / math.cos(math.radians(30)))
    assert a.force.max() == pytest.approx(law.stiffness * a.tip.max() ** 1.5, rel=0.05)


# --- the dataset on disk ----------------------------------------------------------------


def test_profiles_have_the_issue_sizes():
    sizes = {}
    for name, spec in SYNTH_PROFILES.items():
        sizes[name] = (len(spec.conditions()), spec.groups_per_condition, spec.frames_per_group)
    assert sizes == {"smoke": (8, 1, 80), "quick": (48, 3, 160), "paper": (48, 17, 500)}
    assert SYNTH_PROFILES["paper"].frames_per_group_jitter == 20  # 480..520 frames per group
    assert SYNTH_PROFILES["quick"].image_size == 128 and SYNTH_PROFILES["quick"].fps == 120


def test_generate_is_deterministic_and_seeded(tmp_path):
    generate(tmp_path / "a", TINY, progress=False, workers=1)
    generate(tmp_path / "b", TINY, progress=False, workers=2)  # a process pool: same bytes
    generate(tmp_path / "c", replace(TINY, seed=1), progress=False, workers=1)
    a, b, c = files_of(tmp_path / "a"), files_of(tmp_path / "b"), files_of(tmp_path / "c")
    assert len(a) == 2 * 41 + 1  # 2 conditions x (40 images + test.txt) + meta.json
    assert a == b
    assert a.keys() == c.keys()
    assert a["sponge_10_75/test.txt"] != c["sponge_10_75/test.txt"]
    assert a["sponge_10_75/20.jpg"] != c["sponge_10_75/20.jpg"]


def test_generated_dataset_reads_cleanly_with_meta(tmp_path):
    meta = generate(tmp_path / "d", SYNTH_PROFILES["smoke"], progress=False)
    index = load_dataset(tmp_path / "d", decode=True)  # what `bench data check` runs
    assert index.problems == []
    assert len(index.frames) == meta["n_frames"] == 640
    assert {(c.object, c.angle, c.lux) for c in index.conditions} == {
        (o, a, 550) for o in ("papercup", "sponge", "stapler", "tube") for a in (0, 20)
    }
    assert (
        index.frames.groupby("condition")["frame"]
        .apply(list)
        .map(lambda f: f == list(range(1, 81)))
        .all()
    )

    on_disk = json.loads((tmp_path / "d" / "meta.json").read_text())
    assert on_disk == json.loads(json.dumps(meta))
    assert on_disk["complete"] and on_disk["spec"]["profile"] == "smoke"
    assert on_disk["spec"]["image_size"] == 128 and on_disk["spec"]["jpeg_quality"] == 90
    sponge = next(c for c in on_disk["conditions"] if c["name"] == "sponge_0_75")
    assert sponge["groups"][0]["first_frame"] == 1 and sponge["groups"][0]["last_frame"] == 80
    assert "stiffness" in sponge["groups"][0]["material"]
    assert sponge["load_cell_sigma"] == 0.01

    # The noise floor, recomputed from the labels as written.
    y = index.frames["force"].to_numpy()
    fmin, fmax = y.min(), y.max()
    floor = on_disk["noise_floor"]
    mse = 0.01**2 / (fmax - fmin) ** 2
    assert floor["mse"] == pytest.approx(mse)
    assert floor["r2"] == pytest.approx(1 - mse / np.var((y - fmin) / (fmax - fmin)))
    assert (floor["force_min"], floor["force_max"]) == (pytest.approx(fmin), pytest.approx(fmax))
    assert "MSE_floor = mean(sigma^2) / (fmax - fmin)^2" in floor["formula"]
    assert floor["mse"] < floor["mse_with_offsets"] < 1e-3


def test_generate_never_overwrites_user_data(tmp_path):
    user = tmp_path / "mine"
    user.mkdir()
    (user / "notes.txt").write_text("precious")
    with pytest.raises(FileExistsError, match="refusing"):
        generate(user, TINY, progress=False)
    assert [p.name for p in user.iterdir()] == ["notes.txt"]

    generate(tmp_path / "s", TINY, progress=False)
    generate(tmp_path / "s", TINY, progress=False)  # the same spec again: allowed
    with pytest.raises(FileExistsError):
        generate(tmp_path / "s", replace(TINY, seed=5), progress=False)


def test_ensure_synthetic_generates_once_into_the_cache(tmp_path, monkeypatch):
    monkeypatch.setitem(SYNTH_PROFILES, "smoke", TINY)
    path = ensure_synthetic("smoke", seed=3, root=tmp_path / "syn", progress=False)
    assert path == tmp_path / "syn" / f"smoke-seed3-{GENERATOR_VERSION}"
    assert json.loads((path / "meta.json").read_text())["spec"]["seed"] == 3
    assert sorted(p.name for p in (tmp_path / "syn").iterdir()) == [path.name]  # no temp left

    def fail(*args, **kwargs):
        raise AssertionError("regenerated")

    # Without a root it lives in the cache folder (VISFORCE_CACHE here).
    cached = ensure_synthetic("smoke", progress=False)
    assert cached == tmp_path / "cache" / "synthetic" / f"smoke-seed0-{GENERATOR_VERSION}"

    monkeypatch.setattr(writer, "generate", fail)
    assert ensure_synthetic("smoke", seed=3, root=tmp_path / "syn") == path
    assert ensure_synthetic("smoke", progress=False) == cached
    with pytest.raises(ValueError, match="unknown synthetic profile 'huge'"):
        ensure_synthetic("huge")


def test_interrupted_generation_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setitem(SYNTH_PROFILES, "smoke", TINY)

    def interrupted(out, spec, **kwargs):
        (Path(out) / "sponge_10_75").mkdir()
        raise KeyboardInterrupt

    monkeypatch.setattr(writer, "generate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ensure_synthetic("smoke", root=tmp_path / "syn", progress=False)
    assert list((tmp_path / "syn").iterdir()) == []


def test_spec_validation_names_the_parameter():
    with pytest.raises(ValueError, match="SynthSpec.lux_levels"):
        synth.validate_spec(replace(TINY, lux_levels=(400,)))
    with pytest.raises(ValueError, match="SynthSpec.objects"):
        synth.validate_spec(replace(TINY, objects=("rock",)))


# --------------------------------------------------------------------------- the same bytes on every CPU


def _avx512_features() -> list[str]:
    """numpy's AVX-512 dispatch targets that this CPU has (empty without AVX-512)."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as features
    except ImportError:  # numpy 1.x
        from numpy.core._multiarray_umath import __cpu_features__ as features
    return [name for name, found in features.items()
            if found and (name.startswith("AVX512") or name == "X86_V4")]  # fmt: skip


def test_power_is_numpys_scalar_power_in_the_arrays_dtype():
    from bench.data.synth.render import _power

    base = np.array([[0.25, 16.0, 1.0], [0.0, 4.0, 2.25]], np.float32)
    got = _power(base, 0.5)
    assert got.dtype == np.float32 and got.shape == (2, 3)
    assert got.tolist() == [[0.5, 4.0, 1.0], [0.0, 2.0, 1.5]]  # square roots, exact
    x = np.random.default_rng(0).uniform(0.5, 1.5, 500).astype(np.float32)
    scalar = [np.float32(v) ** np.float32(0.8) for v in x]
    assert _power(x, 0.8).tobytes() == np.array(scalar, np.float32).tobytes()


@pytest.mark.skipif(not _avx512_features(), reason="this CPU has no AVX-512: nothing to differ")
def test_the_renderers_power_equals_the_array_power_of_a_cpu_without_avx512():
    """numpy's array power on a CPU without AVX-512 (here: its AVX-512 kernels turned off in
    a subprocess) is what `_power` gives in this process, kernels on, for the same values."""
    import os
    import subprocess
    import sys

    from bench.data.synth.render import _power

    x = np.random.default_rng(1).uniform(0.5, 1.5, 20000).astype(np.float32)
    code = ("import sys, numpy as np; x = np.frombuffer(sys.stdin.buffer.read(), np.float32); "
            "sys.stdout.buffer.write((x ** 0.8).tobytes() + (x ** 0.7).tobytes())")  # fmt: skip
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(_avx512_features())}
    done = subprocess.run([sys.executable, "-c", code], input=x.tobytes(), env=env,
                          capture_output=True, check=True)  # fmt: skip
    assert done.stdout == _power(x, 0.8).tobytes() + _power(x, 0.7).tobytes()
    assert done.stdout != (x**0.8).tobytes() + (x**0.7).tobytes()  # the kernels do differ here


@pytest.mark.slow
def test_the_quick_dataset_is_the_one_the_committed_quick_runs_trained_on(tmp_path):
    """The quick profile's dataset, generated here, hashes to the data hash that every
    committed quick run records (results/quick/runs/*/run.json)."""
    from bench.data.layout import scan_dataset

    runs = Path(__file__).resolve().parent.parent / "results" / "quick" / "runs"
    recorded = {json.loads(p.read_text())["tags"]["bench.data_hash"]
                for p in runs.glob("*/run.json")}  # fmt: skip
    assert len(recorded) == 1, recorded
    generate(tmp_path / "quick", SYNTH_PROFILES["quick"], progress=False)
    assert scan_dataset(tmp_path / "quick").content_hash() == recorded.pop()


@pytest.mark.parametrize("data", ["synthetic:smoke", "synthetic:smoke:0", "synthetic:smoke:seedx",
                                  "synthetic:smoke:seed1:extra"])  # fmt: skip
def test_a_malformed_synthetic_reference_is_named_before_anything_is_made(data, tmp_path,
                                                                       monkeypatch):  # fmt: skip
    import dataclasses

    from bench.lifecycle import harness
    from bench.train import prepare_data

    monkeypatch.setenv("VISFORCE_CACHE", str(tmp_path / "cache"))
    config = dataclasses.replace(harness.resolve_config("resnet50", profile="smoke"), data=data)
    with pytest.raises(ValueError, match=rf"data '{data}': expected synthetic:<profile>:seed<N>"):
        prepare_data(config, progress=False)
    assert not (tmp_path / "cache").exists()  # nothing generated


def test_the_synthetic_reference_round_trips():
    from bench.data.reference import parse_reference, synthetic_reference

    assert synthetic_reference("quick", 3) == "synthetic:quick:seed3"
    assert parse_reference("synthetic:quick:seed3") == ("quick", 3)
    assert parse_reference("my_dataset") is None
