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


# The frames of generator version 3, as the renderer gives them (not JPEG-encoded): frames
# 1, 30, 45 and 60 of one condition of each object in the smoke profile (the first three at
# rest, pressing and buckled or dented), their raw BGR bytes hashed in that order by
# `_frame_digest` (the first 16 hex digits of the sha256), computed with numpy 2.4 on x86-64.
FRAME_DIGESTS = {
    "papercup_20": "a23d8096a8ed2fee",
    "sponge_0": "2ca970e8930e42b5",
    "stapler_0": "c224b324de6df732",
    "tube_0": "de783d6e1f76bd85",
}


def _frame_digest(name: str) -> str:
    import hashlib

    from bench.data.synth.render import render_frames

    spec = SYNTH_PROFILES["smoke"]
    index = [f"{o}_{a}" for o, a, _ in spec.conditions()].index(name)
    job = writer._render_jobs(spec, index, simulate_condition(spec, index), "unused")[0]
    frames = list(render_frames(spec, index, 0, job.motion))
    digest = hashlib.sha256()
    for k in (0, 29, 44, 59):
        assert frames[k].shape == (128, 128, 3) and frames[k].dtype == np.uint8
        digest.update(frames[k].tobytes())
    return digest.hexdigest()[:16]


def test_the_renderer_draws_the_frames_it_drew():
    """Any change to the renderer's arithmetic shows here: then it is a new generator
    version (writer.GENERATOR_VERSION), new digests and a new quick dataset hash."""
    assert {name: _frame_digest(name) for name in FRAME_DIGESTS} == FRAME_DIGESTS


@pytest.mark.skipif(not _avx512_features(), reason="this CPU has no AVX-512: nothing to differ")
def test_the_frames_are_the_same_without_avx512():
    """The renderer gives the same frames with numpy's AVX-512 kernels turned off."""
    import os
    import subprocess
    import sys

    code = ("from tests.test_synth import FRAME_DIGESTS, _frame_digest; "
            "print(' '.join(_frame_digest(name) for name in FRAME_DIGESTS))")  # fmt: skip
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(_avx512_features())}
    root = Path(__file__).resolve().parent.parent
    done = subprocess.run([sys.executable, "-c", code], env=env, cwd=root,
                          capture_output=True, text=True, check=True)  # fmt: skip
    assert done.stdout.split() == list(FRAME_DIGESTS.values())


# results/quick was trained on the quick dataset 672f8c0c, drawn by generator version 2 (with
# OpenCV); the committed quick runs are recomputed on this one, version 3's (numpy).
QUICK_DATA_HASH = "17cba5ae3aaadece98e3064eea3b5b80d9aa59bc36c636449a16d3a47875d859"


@pytest.mark.slow
def test_the_quick_dataset_is_generator_version_3s(tmp_path):
    """The quick profile's dataset, generated here, hashes to QUICK_DATA_HASH; its labels and
    noise floor are those of version 2 (only the pictures changed)."""
    from bench.data.layout import scan_dataset

    assert GENERATOR_VERSION == "3"
    meta = generate(tmp_path / "quick", SYNTH_PROFILES["quick"], progress=False)
    assert scan_dataset(tmp_path / "quick").content_hash() == QUICK_DATA_HASH
    floor = meta["noise_floor"]
    assert (floor["force_min"], floor["force_max"]) == (-0.0464346, 4.32075)
    assert floor["mse"] == pytest.approx(5.243205749911362e-06, rel=1e-12)
    assert floor["mse_with_offsets"] == pytest.approx(8.449538719239323e-06, rel=1e-12)


@pytest.mark.parametrize("data", ["synthetic:smoke", "synthetic:smoke:0", "synthetic:smoke:seedx",
                                  "synthetic:smoke:seed1:extra"])  # fmt: skip
def test_a_malformed_synthetic_reference_is_named_before_anything_is_made(data, tmp_path,
                                                                       monkeypatch):  # fmt: skip
    import dataclasses

    from bench.lifecycle import harness
    from bench.recipe.prepare import prepare_data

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


# --------------------------------------------------------------------------- the renderer's drawing


def test_a_disc_colours_its_inside_half_its_edge_and_leaves_the_outside():
    from bench.data.synth import raster

    image = np.full((3, 9, 9), 100, np.uint8)  # BGR planes
    raster.circle(image, (4.0, 4.0), 2.0, (200, 50, 0))
    assert image[:, 4, 4].tolist() == [200, 50, 0]  # 2 px inside: the colour exactly
    assert image[:, 3, 4].tolist() == [200, 50, 0]  # 1 px inside
    assert image[:, 4, 6].tolist() == [150, 75, 50]  # its centre on the edge: half, 100 + d / 2
    # (row 5, column 6): sqrt(5) - 2 = 0.236 px out, covered 0.5 - 0.236 = 0.264:
    # 100 + 100 * 0.264 = 126.4, 100 - 50 * 0.264 = 86.8, 100 - 100 * 0.264 = 73.6.
    assert image[:, 5, 6].tolist() == [126, 87, 74]
    assert image[:, 4, 7].tolist() == [100, 100, 100]  # 1 px out: untouched
    assert image[:, 2, 6].tolist() == [100, 100, 100]  # sqrt(8) - 2 = 0.83 px out
    assert (image[:, 0, :] == 100).all() and (image[:, :, 0] == 100).all()


def test_a_polygon_covers_pixels_on_its_edges_half_in_either_orientation():
    from bench.data.synth import raster

    square = [(2, 2), (6, 2), (6, 6), (2, 6)]  # edges through pixel centres
    expected = np.zeros((9, 9))
    expected[2:7, 2:7] = 0.5  # the edges and corners
    expected[3:6, 3:6] = 1.0  # inside
    for points in (square, square[::-1]):
        plane = np.zeros((9, 9))
        raster.convex_polygon(plane, points, 1.0)
        assert plane.tolist() == expected.tolist()
    grown = np.zeros((9, 9))
    raster.convex_polygon(grown, square, 1.0, grow=0.5)  # the edges half a pixel further out
    assert grown[2:7, 2:7].tolist() == np.ones((5, 5)).tolist() and grown.sum() == 25
    # On an integer image a half is rounded half to even: 10 + (13 - 10) / 2 = 11.5 -> 12.
    image = np.full((1, 9, 9), 10, np.uint8)
    raster.convex_polygon(image, square, 13)
    assert (image[0, 2, 3], image[0, 4, 4], image[0, 1, 4]) == (12, 13, 10)
    with pytest.raises(ValueError, match="not a convex polygon"):
        raster.convex_polygon(plane, [(0, 0), (4, 0), (1, 1), (0, 4)], 1.0)


def test_a_line_is_a_band_of_its_thickness_with_round_ends():
    from bench.data.synth import raster

    plane = np.zeros((7, 10))
    raster.line(plane, (2, 3), (7, 3), 2.0, 1.0)  # 1 px either side of row 3, columns 2..7
    assert plane[3, 2:8].tolist() == [1.0] * 6  # on the line
    assert plane[2, 2:8].tolist() == plane[4, 2:8].tolist() == [0.5] * 6  # 1 px off: its edge
    assert plane[1].sum() == plane[5].sum() == 0.0  # 2 px off
    assert (plane[3, 1], plane[3, 8], plane[3, 0], plane[3, 9]) == (0.5, 0.5, 0.0, 0.0)  # ends
    # (row 2, column 1): sqrt(2) - 1 = 0.414 px beyond the round end, covered 0.086.
    assert plane[2, 1] == pytest.approx(0.5 - (math.sqrt(2) - 1))


def test_band_pixels_lists_every_pixel_within_reach_of_a_segment():
    from bench.data.synth import raster

    rng = np.random.default_rng(4)
    x, y = np.meshgrid(np.arange(50.0), np.arange(40.0))
    for _ in range(40):
        p, q = tuple(rng.uniform(-20, 70, 2)), tuple(rng.uniform(-20, 70, 2))
        reach = float(rng.uniform(0.5, 8))
        rows, cols, bx, by = raster.band_pixels((40, 50), p, q, reach)
        listed = set(zip(rows.tolist(), cols.tolist()))
        assert len(listed) == len(rows)  # distinct
        assert all(0 <= r < 40 and 0 <= c < 50 for r, c in listed)
        near = np.argwhere(raster.segment_distance(x, y, p, q) < reach)
        assert set(map(tuple, near.tolist())) <= listed
        assert (bx == cols).all() and (by == rows).all()


def test_the_resizes_on_numbers_worked_out_by_hand():
    from bench.data.synth import raster

    ramp = np.tile(np.arange(16, dtype=np.float32), (8, 1))  # value = column
    # Output column j samples the input at x = (j + 0.5) * n_in / n_out - 0.5 (OpenCV's
    # geometry). Linear: where both taps lie inside, a ramp comes back exactly; the borders
    # are replicated.
    linear = raster.resize(ramp[:4, :6], 4, 12, "linear")  # as the table's 6 streaks
    assert linear.dtype == np.float32 and linear.shape == (4, 12)
    assert (linear[:, 1:11] == np.arange(1, 11) / 2 - 0.25).all()
    assert (linear[:, 0] == 0).all() and (linear[:, 11] == 5).all()
    # Cubic, Keys' kernel with OpenCV's a = -0.75: a constant comes back exactly, and a ramp
    # halfway between samples (x = 2j + 0.5 here) ...
    assert (raster.resize(np.full((8, 8), 3.0, np.float32), 128, 128, "cubic") == 3.0).all()
    assert (raster.resize(ramp, 4, 8, "cubic")[:, 1:7] == np.arange(1, 7) * 2 + 0.5).all()
    # ... but a quarter of the way, with weights (-27, 225, 67, -9) / 256 on the taps at
    # x - 1.25 .. x + 1.75, 3/64 off: the kernel reproduces a ramp only for a = -0.5.
    cubic = raster.resize(ramp[:, :8], 8, 16, "cubic")
    x = np.arange(3, 13) / 2 - 0.25
    assert (cubic[:, 3:13] == x + np.where(x % 1 == 0.25, 3, -3) / 64).all()


def test_the_resizes_and_the_remap_are_opencvs_up_to_float32_rounding():
    """The same geometry and kernels as the OpenCV calls they replace (cv2.resize INTER_CUBIC
    8x8 -> 128, INTER_LINEAR 128x6 -> 128, cv2.remap INTER_LINEAR at full precision as 5.x
    does it, a constant 0 border): the pictures keep their look."""
    import cv2

    from bench.data.synth import raster

    rng = np.random.default_rng(2)
    low = rng.standard_normal((8, 8)).astype(np.float32)
    ours = raster.resize(low, 128, 128, "cubic")
    theirs = cv2.resize(low, (128, 128), interpolation=cv2.INTER_CUBIC)
    assert np.abs(ours - theirs).max() < 1e-5
    streaks = rng.standard_normal((128, 6)).astype(np.float32)
    ours = raster.resize(streaks, 128, 128, "linear")
    theirs = cv2.resize(streaks, (128, 128), interpolation=cv2.INTER_LINEAR)
    assert np.abs(ours - theirs).max() < 1e-5
    patch = rng.uniform(0, 255, (4, 20, 30)).astype(np.float32)
    map_x = np.broadcast_to(np.arange(5, 25, dtype=np.float32), (20, 20))
    map_y = rng.uniform(-3, 21, (20, 20)).astype(np.float32)
    ours = raster.remap_bilinear(patch, map_x, map_y)
    theirs = cv2.remap(np.ascontiguousarray(patch.transpose(1, 2, 0)), np.ascontiguousarray(map_x),
                       map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                       borderValue=(0, 0, 0, 0))  # fmt: skip
    difference = np.abs(ours.transpose(1, 2, 0) - theirs).max()
    tolerance = 1e-3 if cv2.__version__ >= "5" else 8.0  # 4.x samples at 1/32 px steps
    assert difference < tolerance


def test_the_bilinear_remap_interpolates_inside_and_reads_0_outside():
    from bench.data.synth import raster

    src = np.arange(12, dtype=np.float32).reshape(1, 3, 4)  # value = 4 * row + column
    map_x = np.array([[0.0, 1.5, 2.25, 3.0, -0.5, 3.5]], np.float32)
    map_y = np.array([[0.0, 1.0, 0.5, 2.5, 1.0, 0.0]], np.float32)
    out = raster.remap_bilinear(src, map_x, map_y)
    # Inside: the ramp 4 y + x; beyond the last row or column, or before the first, the
    # missing taps read 0: (3, 2.5) -> 11 / 2, (-0.5, 1) -> 4 / 2, (3.5, 0) -> 3 / 2.
    assert out.tolist() == [[[0.0, 5.5, 4.25, 5.5, 2.0, 1.5]]]
