"""The built-in synthetic dataset: a rod probe pressing four objects, filmed at 120 fps.

It writes exactly the real layout (DESIGN.md "Data"): `[object]_[degree]_[code]/N.jpg` and
`test.txt` lines `N,force,dummy`, plus `meta.json` with every generator parameter, the group
boundaries and the noise floor. The physics is chosen so that the paper's questions are real
questions on it:

- A rod presses the object from above along its own axis, tilted by the condition's angle
  (0-30 degrees), in press cycles of varied depth, speed and dwell (each group differs).
- The force comes from a contact law per material with hysteresis, so it depends on the
  deformation seen AND on its history:
  * sponge: Hunt-Crossley loading `F = k d^n (1 + alpha dd/dt)`; its surface recovers with a
    time constant and can push back only as fast as it recovers, so on unloading the force
    is lower at the same depth and drops to zero while the dent is still visible;
  * paper cup: stiff, then buckles past a critical deflection (the force drops, the wall
    visibly folds) and unfolds slowly once released;
  * tube: elastic Hertz-like contact `F = k d^1.5 (1 + alpha dd/dt)`;
  * stapler: stiff contact on an arm held by a preloaded hinge spring with friction; the arm
    rotates, and friction makes loading and unloading forces differ at the same angle.
  Material parameters vary per group (`material_variation`, uniform +-15 % by default).
- Light levels change brightness and sensor noise; the load cell adds Gaussian noise and a
  small zero offset per group (near-zero, sometimes negative values out of contact).

Determinism: each condition's physics and each group's rendering draw from a numpy Generator
seeded with (seed, condition index[, group]), so a process pool gives the same bytes as one
process.
"""

from __future__ import annotations

import functools
import json
import math
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import ClassVar

import numpy as np

from bench.data.layout import LABEL_FILE, OBJECTS
from bench.paths import cache_root

GENERATOR_NAME = "visforce-bench synthetic"
GENERATOR_VERSION = "1"
META_FILE = "meta.json"

# Illumination code written in folder names for each lux level (the reader maps them back).
CODE_BY_LUX = {350: 50, 550: 75, 750: 100}

NOISE_FLOOR_FORMULA = (
    "MSE_floor = mean(sigma^2) / (fmax - fmin)^2, R2_floor = 1 - MSE_floor / Var(y), with "
    "sigma the load-cell noise (N) of each frame, fmin / fmax the min and max of all labels "
    "and y = (label - fmin) / (fmax - fmin) the min-max-normalised labels. A lower bound: the "
    "per-group zero offsets (see *_with_offsets) and per-group material variation are also "
    "invisible to a camera."
)


# --- material laws -----------------------------------------------------------------------
# Units: millimetres, newtons, seconds. `d` is the indentation below the object's rest surface.


@dataclass(frozen=True)
class SpongeLaw:
    """Soft foam, slow to recover."""

    stiffness: float = 0.10  # k, N / mm^n
    exponent: float = 1.4  # n
    damping: float = 0.01  # alpha, s / mm: Hunt-Crossley loading term
    recovery_tau: float = 0.5  # s: the free surface relaxes as exp(-t / tau)
    depth: tuple[float, float] = (4.0, 10.0)  # press depth range, mm
    varied: ClassVar[tuple[str, ...]] = ("stiffness", "damping", "recovery_tau")


@dataclass(frozen=True)
class PaperCupLaw:
    """An upside-down paper cup: stiff, buckles past a critical deflection."""

    stiffness: float = 2.0  # N / mm before buckling
    damping: float = 0.003  # s / mm
    buckle_deflection: float = 1.6  # mm: d_c, the wall buckles beyond it
    post_buckle_ratio: float = 0.45  # buckled force at d_c as a fraction of k d_c
    post_buckle_stiffness: float = 0.12  # N / mm beyond d_c once buckled
    release_ratio: float = 0.4  # the fold starts to recover below release_ratio * d_c
    buckle_tau: float = 0.01  # s: snap-through
    recovery_tau: float = 0.3  # s: the wall unfolds this slowly
    fold: float = 3.0  # mm: outward displacement of the crease when fully buckled
    depth: tuple[float, float] = (1.0, 7.0)
    varied: ClassVar[tuple[str, ...]] = (
        "stiffness",
        "buckle_deflection",
        "post_buckle_ratio",
        "post_buckle_stiffness",
        "recovery_tau",
    )


@dataclass(frozen=True)
class TubeLaw:
    """A rubber tube lying on its side: elastic."""

    stiffness: float = 0.15  # N / mm^n
    exponent: float = 1.5  # Hertz-like
    damping: float = 0.004  # s / mm
    depth: tuple[float, float] = (2.5, 7.5)
    varied: ClassVar[tuple[str, ...]] = ("stiffness", "damping")


@dataclass(frozen=True)
class StaplerLaw:
    """A stapler pressed on its top arm: stiff contact, preloaded hinge spring, friction."""

    contact_stiffness: float = 15.0  # N / mm between tip and arm
    preload: float = 1.2  # N: the spring holds the arm up against its stop
    hinge_stiffness: float = 0.35  # N / mm of arm travel at the contact point
    hinge_friction: float = 0.2  # N: Coulomb friction of the hinge
    travel: float = 7.0  # mm: the arm bottoms out beyond it
    depth: tuple[float, float] = (1.5, 6.5)
    varied: ClassVar[tuple[str, ...]] = ("preload", "hinge_stiffness", "hinge_friction")


MaterialLaw = SpongeLaw | PaperCupLaw | TubeLaw | StaplerLaw


@dataclass(frozen=True)
class SynthSpec:
    """Every parameter of the generator; `meta.json` records it whole."""

    profile: str = "quick"
    objects: tuple[str, ...] = OBJECTS
    angles: tuple[int, ...] = (0, 10, 20, 30)  # degrees from vertical
    lux_levels: tuple[int, ...] = (350, 550, 750)
    groups_per_condition: int = 3
    frames_per_group: int = 160
    frames_per_group_jitter: int = 8  # each group has frames_per_group +- this many
    frames_per_cycle: int = 170  # a group holds round(frames / this) press cycles (>= 1)
    image_size: int = 128
    fps: float = 120.0
    seed: int = 0
    jpeg_quality: int = 90
    field_of_view_mm: float = 64.0  # the image width in millimetres
    clearance_mm: tuple[float, float] = (4.0, 8.0)  # tip rest height above the surface
    rod_radius_mm: float = 2.2
    load_cell_sigma: float = 0.01  # N, Gaussian noise of every label
    load_cell_offset_sigma: float = 0.008  # N, zero offset drawn per group
    dummy_sigma: float = 0.003  # the unused third label field: noise of this size
    material_variation: float = 0.15  # per-group factor U(1 - v, 1 + v) on varied parameters
    reference_lux: int = 750
    brightness_exponent: float = 0.7  # gain = (lux / reference_lux) ** exponent
    sensor_noise: float = 2.5  # grey levels of noise at reference_lux
    sensor_noise_exponent: float = 0.75  # noise = sensor_noise * (reference_lux / lux) ** exp
    flicker: float = 0.01  # relative per-frame brightness jitter
    sponge: SpongeLaw = field(default_factory=SpongeLaw)
    papercup: PaperCupLaw = field(default_factory=PaperCupLaw)
    tube: TubeLaw = field(default_factory=TubeLaw)
    stapler: StaplerLaw = field(default_factory=StaplerLaw)

    def law(self, obj: str) -> MaterialLaw:
        return getattr(self, obj)

    def conditions(self) -> list[tuple[str, int, int]]:
        """(object, angle, lux) of every condition, in the order that seeds them."""
        return [(o, a, lux) for o in self.objects for a in self.angles for lux in self.lux_levels]

    def to_json(self) -> dict:
        """The spec as JSON types (tuples become lists), as stored in meta.json."""
        return json.loads(json.dumps(asdict(self)))


SYNTH_PROFILES: dict[str, SynthSpec] = {
    "smoke": SynthSpec(
        profile="smoke",
        angles=(0, 20),
        lux_levels=(550,),
        groups_per_condition=1,
        frames_per_group=80,
        frames_per_group_jitter=0,
    ),
    "quick": SynthSpec(profile="quick"),
    "paper": SynthSpec(
        profile="paper",
        groups_per_condition=17,
        frames_per_group=500,
        frames_per_group_jitter=20,
    ),
}


def condition_name(obj: str, angle: int, lux: int) -> str:
    return f"{obj}_{angle}_{CODE_BY_LUX[lux]}"


def validate_spec(spec: SynthSpec) -> None:
    """Raise ValueError naming the first parameter that the generator cannot honour."""
    checks = [
        (set(spec.objects) <= set(OBJECTS) and spec.objects, "objects", f"a subset of {OBJECTS}"),
        (all(0 <= a <= 60 for a in spec.angles) and spec.angles, "angles", "degrees in 0..60"),
        (set(spec.lux_levels) <= set(CODE_BY_LUX) and spec.lux_levels, "lux_levels", "350/550/750"),
        (spec.groups_per_condition >= 1, "groups_per_condition", ">= 1"),
        (spec.frames_per_group - spec.frames_per_group_jitter >= 16, "frames_per_group", ">= 16"),
        (spec.frames_per_group_jitter >= 0, "frames_per_group_jitter", ">= 0"),
        (spec.frames_per_cycle >= 16, "frames_per_cycle", ">= 16"),
        (spec.image_size >= 32, "image_size", ">= 32 pixels"),
        (spec.fps > 0, "fps", "> 0"),
        (spec.seed >= 0, "seed", ">= 0"),
        (1 <= spec.jpeg_quality <= 100, "jpeg_quality", "in 1..100"),
    ]
    for ok, name, expected in checks:
        if not ok:
            raise ValueError(f"SynthSpec.{name} = {getattr(spec, name)!r}: expected {expected}")


# --- physics -----------------------------------------------------------------------------


@dataclass
class ConditionTrack:
    """The simulated probe, object and load cell of one condition, one entry per frame."""

    name: str
    object: str
    angle: int
    lux: int
    tip: np.ndarray  # mm below the rest surface along the vertical (negative: above it)
    tip_velocity: np.ndarray  # mm / s, positive downwards
    surface: np.ndarray  # mm: visible deflection of the object under the probe (>= 0)
    surface_x: np.ndarray  # mm: lateral position of that deflection, from the rest contact
    fold: np.ndarray  # 0..1: how buckled the paper cup's wall is (0 for other objects)
    force: np.ndarray  # N along the rod, noise-free
    label: np.ndarray  # N as the load cell reports it (noise and offset)
    dummy: np.ndarray  # the unused third label field
    groups: list[dict]  # per group: frames, offset, material parameters, press cycles


def press_trajectory(
    rng: np.random.Generator,
    n_frames: int,
    n_cycles: int,
    fps: float,
    depth: tuple[float, float],
    clearance: float,
) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Tip depth and velocity (mm, mm/s; positive down) of a group of press cycles.

    Each cycle rests, descends, dwells and rises with smooth (cosine) velocity profiles; the
    phase durations are random and scaled so the group lasts exactly `n_frames` frames, so
    depth, speed and dwell all vary from cycle to cycle.
    """
    weights = []
    depths = rng.uniform(*depth, size=n_cycles)
    for _ in range(n_cycles):
        weights += [
            rng.uniform(0.15, 0.35),
            rng.uniform(0.2, 0.4),
            rng.uniform(0.0, 0.25),
            rng.uniform(0.15, 0.4),
        ]
    weights.append(rng.uniform(0.1, 0.25))  # final rest
    durations = np.asarray(weights) / np.sum(weights) * (n_frames / fps)
    ends = np.cumsum(durations)
    starts = ends - durations
    z_from, z_to, cycles = [], [], []
    for c, d in enumerate(depths):
        z_from += [-clearance, -clearance, d, d]
        z_to += [-clearance, d, d, -clearance]
        cycles.append(
            {
                "depth_mm": round(float(d), 4),
                "start_frame_in_group": int(math.ceil(starts[4 * c + 1] * fps)),
                "end_frame_in_group": int(math.floor(ends[4 * c + 3] * fps)),
            }
        )
    z_from.append(-clearance)
    z_to.append(-clearance)
    z_from, z_to = np.asarray(z_from), np.asarray(z_to)

    t = np.arange(n_frames) / fps
    k = np.minimum(np.searchsorted(ends, t, side="right"), len(ends) - 1)
    u = np.clip((t - starts[k]) / durations[k], 0.0, 1.0)
    span = z_to[k] - z_from[k]
    tip = z_from[k] + span * (1.0 - np.cos(np.pi * u)) / 2.0
    velocity = span * np.pi / 2.0 * np.sin(np.pi * u) / durations[k]
    return tip, velocity, cycles


def press_sponge(
    law: SpongeLaw, tip: np.ndarray, velocity: np.ndarray, dt: float, state: dict[str, float]
) -> tuple[list, list]:
    """Hunt-Crossley loading; the surface relaxes as exp(-t/tau) and limits unloading.

    The surface follows the tip while the tip is below where the free surface would be; on
    unloading the foam pushes only as fast as it recovers: F = k d^n max(0, 1 + tau dd/dt / d),
    which is zero exactly when the tip leaves faster than the free recovery rate d / tau.
    """
    decay = math.exp(-dt / law.recovery_tau)
    z_s = state.get("surface", 0.0)
    forces, surfaces = [], []
    for z, v in zip(tip.tolist(), velocity.tolist()):
        z_free = z_s * decay
        if z > 0.0 and z >= z_free:
            z_s = z
            elastic = law.stiffness * z**law.exponent
            if v >= 0.0:
                f = elastic * (1.0 + law.damping * v)
            else:
                f = elastic * max(0.0, 1.0 + law.recovery_tau * v / z)
        else:
            z_s = max(z_free, 0.0)
            f = 0.0
        forces.append(f)
        surfaces.append(z_s)
    state["surface"] = z_s
    return forces, surfaces


def press_papercup(
    law: PaperCupLaw, tip: np.ndarray, velocity: np.ndarray, dt: float, state: dict[str, float]
) -> tuple[list, list, list]:
    """Linear until the wall buckles at d_c, then a lower post-buckling branch.

    The buckled fraction b snaps to 1 beyond d_c (tau = buckle_tau), holds while the
    deflection stays above release_ratio * d_c and relaxes to 0 below it (recovery_tau):
    F = (1 - b) k d + b F_buckled(d), with F_buckled = r k d up to d_c, then
    r k d_c + k2 (d - d_c); times (1 + alpha dd/dt), clipped at zero.
    """
    k, d_c, r = law.stiffness, law.buckle_deflection, law.post_buckle_ratio
    snap = 1.0 - math.exp(-dt / law.buckle_tau)
    unfold = 1.0 - math.exp(-dt / law.recovery_tau)
    b = state.get("fold", 0.0)
    forces, surfaces, folds = [], [], []
    for z, v in zip(tip.tolist(), velocity.tolist()):
        d = max(z, 0.0)
        if d > d_c:
            b += (1.0 - b) * snap
        elif d < law.release_ratio * d_c:
            b -= b * unfold
        if d > 0.0:
            buckled = r * k * d if d <= d_c else r * k * d_c + law.post_buckle_stiffness * (d - d_c)
            f = ((1.0 - b) * k * d + b * buckled) * (1.0 + law.damping * v)
            f = max(f, 0.0)
        else:
            f = 0.0
        forces.append(f)
        surfaces.append(d)
        folds.append(b)
    state["fold"] = b
    return forces, surfaces, folds


def press_tube(
    law: TubeLaw, tip: np.ndarray, velocity: np.ndarray, dt: float, state: dict[str, float]
) -> tuple[list, list]:
    """Hunt-Crossley F = k d^n (1 + alpha dd/dt), clipped at zero; the surface follows the tip."""
    forces, surfaces = [], []
    for z, v in zip(tip.tolist(), velocity.tolist()):
        d = max(z, 0.0)
        f = max(law.stiffness * d**law.exponent * (1.0 + law.damping * v), 0.0) if d > 0 else 0.0
        forces.append(f)
        surfaces.append(d)
    return forces, surfaces


def press_stapler(
    law: StaplerLaw, tip: np.ndarray, velocity: np.ndarray, dt: float, state: dict[str, float]
) -> tuple[list, list]:
    """Quasi-static arm with a preloaded spring and hinge friction (stick-slip).

    The arm (travel a at the contact point) moves down only when the contact force
    kc (s - a) exceeds preload + kh a + friction, up only when it falls below
    preload + kh a - friction; in between it sticks. F = kc max(0, s - a).
    """
    kc, kh = law.contact_stiffness, law.hinge_stiffness
    a = state.get("arm", 0.0)
    forces, surfaces = [], []
    for s in tip.tolist():
        a_down = (kc * s - law.preload - law.hinge_friction) / (kc + kh)
        a_up = (kc * s - law.preload + law.hinge_friction) / (kc + kh)
        if a_down > a:
            a = min(a_down, law.travel)
        elif a_up < a:
            a = max(a_up, 0.0)
        forces.append(kc * max(0.0, s - a))
        surfaces.append(a)
    state["arm"] = a
    return forces, surfaces


def _vary(law: MaterialLaw, rng: np.random.Generator, variation: float) -> MaterialLaw:
    factors = rng.uniform(1.0 - variation, 1.0 + variation, size=len(law.varied))
    return replace(law, **{n: getattr(law, n) * float(f) for n, f in zip(law.varied, factors)})


def _law_json(law: MaterialLaw) -> dict:
    return {f.name: _round(getattr(law, f.name)) for f in fields(law)}


def _round(value):
    if isinstance(value, float):
        return round(value, 6)
    if isinstance(value, tuple):
        return [_round(v) for v in value]
    return value


def simulate_condition(spec: SynthSpec, index: int) -> ConditionTrack:
    """Probe, material state and load cell of condition `index` of `spec.conditions()`.

    Groups follow each other in time, so the material state (a sponge still recovering, a
    cup still folded) carries over from one group to the next.
    """
    obj, angle, lux = spec.conditions()[index]
    rng = np.random.default_rng([spec.seed, index, 0])
    dt = 1.0 / spec.fps
    axial = 1.0 / math.cos(math.radians(angle))  # sticking tip: the reaction is along the rod
    base_law = spec.law(obj)
    state: dict[str, float] = {}
    parts: dict[str, list] = {k: [] for k in ("tip", "vel", "surf", "fold", "force", "label")}
    groups = []
    first = 1
    for g in range(spec.groups_per_condition):
        jitter = spec.frames_per_group_jitter
        n = spec.frames_per_group + (int(rng.integers(-jitter, jitter + 1)) if jitter else 0)
        n_cycles = max(1, round(n / spec.frames_per_cycle))
        law = _vary(base_law, rng, spec.material_variation)
        clearance = float(rng.uniform(*spec.clearance_mm))
        tip, vel, cycles = press_trajectory(rng, n, n_cycles, spec.fps, law.depth, clearance)
        if obj == "sponge":
            force, surf = press_sponge(law, tip, vel, dt, state)
            fold = [0.0] * n
        elif obj == "papercup":
            force, surf, fold = press_papercup(law, tip, vel, dt, state)
        elif obj == "tube":
            force, surf = press_tube(law, tip, vel, dt, state)
            fold = [0.0] * n
        else:
            force, surf = press_stapler(law, tip, vel, dt, state)
            fold = [0.0] * n
        force = np.asarray(force) * axial
        offset = float(rng.normal(0.0, spec.load_cell_offset_sigma))
        label = force + offset + rng.normal(0.0, spec.load_cell_sigma, size=n)
        for c in cycles:
            c["start_frame"] = first + c.pop("start_frame_in_group")
            c["end_frame"] = first + c.pop("end_frame_in_group")
        groups.append(
            {
                "index": g,
                "first_frame": first,
                "last_frame": first + n - 1,
                "n_frames": n,
                "load_cell_offset": round(offset, 6),
                "clearance_mm": round(clearance, 4),
                "material": _law_json(law),
                "cycles": cycles,
            }
        )
        first += n
        for key, values in zip(parts, (tip, vel, surf, fold, force, label)):
            parts[key].append(np.asarray(values, dtype=np.float64))

    tip = np.concatenate(parts["tip"])
    surface = np.concatenate(parts["surf"])
    # The deformation sits where the (tilted) tip last touched the object.
    tip_x = -tip * math.tan(math.radians(angle))
    touching = (tip > 0) & (surface > 0)
    last_touch = np.maximum.accumulate(np.where(touching, np.arange(len(tip)), 0))
    surface_x = np.where(touching | (last_touch > 0), tip_x[last_touch], 0.0)
    label = np.concatenate(parts["label"])
    return ConditionTrack(
        name=condition_name(obj, angle, lux),
        object=obj,
        angle=angle,
        lux=lux,
        tip=tip,
        tip_velocity=np.concatenate(parts["vel"]),
        surface=surface,
        surface_x=surface_x,
        fold=np.concatenate(parts["fold"]),
        force=np.concatenate(parts["force"]),
        label=label,
        dummy=rng.normal(0.0, spec.dummy_sigma, size=len(label)),
        groups=groups,
    )


# --- rendering ---------------------------------------------------------------------------

_SHIFT = 4  # cv2 fixed-point bits: sub-pixel geometry, so small motions change the image
_ONE = 1 << _SHIFT


def _fx(value: float) -> int:
    return int(round(value * _ONE))


def _pts(points) -> np.ndarray:
    return np.round(np.asarray(points, dtype=np.float64) * _ONE).astype(np.int32).reshape(-1, 1, 2)


class _Scene:
    """The static part of one condition's picture, and how to draw a frame of it."""

    def __init__(self, spec: SynthSpec, index: int):
        import cv2

        self.cv2 = cv2
        obj, angle, lux = spec.conditions()[index]
        rng = np.random.default_rng([spec.seed, index, 1])
        size = spec.image_size
        self.size = size
        self.mm = size / spec.field_of_view_mm  # pixels per millimetre
        self.angle = math.radians(angle)
        self.rod_radius = spec.rod_radius_mm * self.mm
        self.table_y = 0.8 * size
        self.center_x = size / 2 + rng.uniform(-2.0, 2.0) * self.mm
        self.background = self._background(rng)
        self.contact = (self.center_x, self.table_y)  # overwritten by the object

        gain = (lux / spec.reference_lux) ** spec.brightness_exponent
        yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / (size - 1) - 0.5
        vignette = 1.0 - 0.35 * (xx**2 + yy**2)
        # Brightness as a uint8 map applied with cv2.multiply(..., scale=flicker / 255).
        self.gain_map = np.repeat(np.round(255 * gain * vignette)[..., None], 3, axis=2).astype(
            np.uint8
        )
        self.noise_sigma = spec.sensor_noise * (spec.reference_lux / lux) ** (
            spec.sensor_noise_exponent
        )

    def _background(self, rng: np.random.Generator) -> np.ndarray:
        cv2, size = self.cv2, self.size
        low = cv2.resize(
            rng.standard_normal((8, 8)).astype(np.float32),
            (size, size),
            interpolation=cv2.INTER_CUBIC,
        )
        wall = np.array([200, 196, 188], np.float32) + 8.0 * low[..., None]
        rows = np.arange(size, dtype=np.float32)[:, None, None]
        wall = wall * (0.9 + 0.1 * rows / size)
        streaks = cv2.resize(
            rng.standard_normal((size, 6)).astype(np.float32),
            (size, size),
            interpolation=cv2.INTER_LINEAR,
        )
        table = np.array([70, 110, 150], np.float32) + 10.0 * streaks[..., None]
        image = np.where(rows < self.table_y, wall, table)
        image = np.clip(image, 0, 255).astype(np.uint8)
        y = int(round(self.table_y))
        cv2.line(image, (0, y), (size - 1, y), (50, 80, 110), 1, cv2.LINE_AA)
        return image

    def draw_object(self, image: np.ndarray, surface: float, surface_x: float, fold: float):
        raise NotImplementedError

    def draw_rod(self, image: np.ndarray, tip: float) -> None:
        """The rod, moving along its tilted axis; `tip` mm below the rest contact point."""
        cv2, mm = self.cv2, self.mm
        sin, cos = math.sin(self.angle), math.cos(self.angle)
        tip_x = self.contact[0] - tip * math.tan(self.angle) * mm
        tip_y = self.contact[1] + tip * mm
        cx, cy = tip_x, tip_y - self.rod_radius  # centre of the hemispherical end
        far = 1.5 * self.size
        end = (cx + far * sin, cy - far * cos)
        thickness = max(2, int(round(2 * self.rod_radius)))
        cv2.line(
            image,
            (_fx(cx), _fx(cy)),
            (_fx(end[0]), _fx(end[1])),
            (150, 150, 156),
            thickness,
            cv2.LINE_AA,
            _SHIFT,
        )
        cv2.circle(
            image,
            (_fx(cx), _fx(cy)),
            _fx(self.rod_radius),
            (150, 150, 156),
            -1,
            cv2.LINE_AA,
            _SHIFT,
        )
        hx, hy = cx - 0.35 * self.rod_radius * cos, cy - 0.35 * self.rod_radius * sin
        cv2.line(
            image,
            (_fx(hx), _fx(hy)),
            (_fx(hx + far * sin), _fx(hy - far * cos)),
            (215, 215, 220),
            max(1, thickness // 4),
            cv2.LINE_AA,
            _SHIFT,
        )
        # The clamp of the translation stage, 34 mm up the rod.
        along, across = 34.0 * mm, 2.2 * self.rod_radius
        bx, by = cx + along * sin, cy - along * cos
        ux, uy = sin, -cos
        px, py = cos, sin
        clamp = [
            (bx + across * px, by + across * py),
            (bx + across * px + 5 * mm * ux, by + across * py + 5 * mm * uy),
            (bx - across * px + 5 * mm * ux, by - across * py + 5 * mm * uy),
            (bx - across * px, by - across * py),
        ]
        cv2.fillPoly(image, [_pts(clamp)], (45, 45, 50), cv2.LINE_AA, _SHIFT)


class _BlockScene(_Scene):
    """A block-like object (sponge, tube) whose top is dented under the probe.

    The dent is drawn by remapping the object's texture column by column: the material
    between the dented top and the table is compressed, so its texture visibly squeezes.
    """

    width_mm: float
    height_mm: float
    dent_half_width_mm: float

    def __init__(self, spec: SynthSpec, index: int):
        super().__init__(spec, index)
        rng = np.random.default_rng([spec.seed, index, 3])
        self.w = max(4, int(round(self.width_mm * self.mm)))
        self.h = max(4, int(round(self.height_mm * self.mm)))
        self.x0 = int(round(self.center_x - self.w / 2))
        self.y0 = int(round(self.table_y)) - self.h
        self.patch = self._texture(rng)  # (h, w, 4) float32, alpha in channel 3 (0..1)
        self.contact = (self.center_x, float(self.y0))
        self.rows = np.arange(self.h, dtype=np.float32)[:, None]
        self.cols_mm = (np.arange(self.w) + self.x0 - self.center_x) / self.mm
        # Frames start from the object at rest; only the dented columns are redrawn.
        self.wall = self.background.copy()
        self._draw_columns(self.background, np.zeros(self.w, np.float32), 0, self.w)

    def _texture(self, rng: np.random.Generator) -> np.ndarray:
        raise NotImplementedError

    def _draw_columns(self, image: np.ndarray, dent: np.ndarray, c0: int, c1: int) -> None:
        """Redraw patch columns c0..c1 with their tops lowered by `dent` pixels."""
        cv2 = self.cv2
        scale = self.h / (self.h - dent)
        map_y = ((self.rows - dent) * scale).astype(np.float32)
        map_x = np.broadcast_to(np.arange(c0, c1, dtype=np.float32), map_y.shape)
        warped = cv2.remap(
            self.patch,
            np.ascontiguousarray(map_x),
            map_y,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(0, 0, 0, 0),
        )
        shade = (1.0 / scale) ** 0.8  # compressed material looks darker
        alpha = warped[..., 3:4]
        rows = slice(self.y0, self.y0 + self.h)
        cols = slice(self.x0 + c0, self.x0 + c1)
        roi = self.wall[rows, cols].astype(np.float32)
        roi = roi * (1.0 - alpha) + warped[..., :3] * (alpha * shade[None, :, None])
        image[rows, cols] = roi.astype(np.uint8)

    def draw_object(self, image, surface, surface_x, fold):
        if surface * self.mm < 0.01:
            return
        u = (self.cols_mm - surface_x) / self.dent_half_width_mm
        inside = np.flatnonzero(np.abs(u) < 1)
        if len(inside) == 0:
            return
        c0, c1 = int(inside[0]), int(inside[-1]) + 1
        u = u[c0:c1]
        dent = surface * self.mm * (1 + np.cos(np.pi * u)) / 2
        self._draw_columns(image, np.minimum(dent, self.h - 2).astype(np.float32), c0, c1)


class _SpongeScene(_BlockScene):
    width_mm, height_mm, dent_half_width_mm = 36.0, 18.0, 10.0

    def _texture(self, rng):
        cv2, h, w = self.cv2, self.h, self.w
        tex = np.empty((h, w, 3), np.float32)
        tex[:] = (60, 195, 235)
        tex += rng.normal(0, 6, size=(h, w, 1)).astype(np.float32)
        for _ in range(int(h * w / 5)):
            x, y = rng.uniform(0, w), rng.uniform(0, h)
            r = rng.uniform(0.25, 0.7) * self.mm
            shade = float(rng.uniform(0.45, 0.8))
            color = (60 * shade, 195 * shade, 235 * shade)
            cv2.circle(tex, (_fx(x), _fx(y)), _fx(r), color, -1, cv2.LINE_AA, _SHIFT)
        tex[:, :2] *= 0.75
        tex[:, -2:] *= 0.75
        tex[-1:] *= 0.7
        alpha = np.ones((h, w, 1), np.float32)
        return np.concatenate([np.clip(tex, 0, 255), alpha * 1.0], axis=2)


class _TubeScene(_BlockScene):
    width_mm, height_mm, dent_half_width_mm = 46.0, 14.0, 5.5

    def _texture(self, rng):
        cv2, h, w = self.cv2, self.h, self.w
        y = (np.arange(h, dtype=np.float32) + 0.5) / h
        shade = 0.45 + 0.55 * np.sin(np.pi * y) ** 0.7 + 0.35 * np.exp(-(((y - 0.28) / 0.08) ** 2))
        tex = np.array([165, 140, 45], np.float32)[None, None, :] * shade[:, None, None]
        tex = np.broadcast_to(tex, (h, w, 3)).copy()
        tex += rng.normal(0, 2.0, size=(1, w, 1)).astype(np.float32)
        alpha = np.zeros((h, w), np.float32)
        radius = h / 2
        cv2.rectangle(
            alpha, (_fx(radius), 0), (_fx(w - 1 - radius), _fx(h - 1)), 1.0, -1, cv2.LINE_AA, _SHIFT
        )
        for cx in (radius - 0.5, w - radius - 0.5):
            cv2.circle(
                alpha, (_fx(cx), _fx(radius - 0.5)), _fx(radius), 1.0, -1, cv2.LINE_AA, _SHIFT
            )
        return np.concatenate([np.clip(tex, 0, 255), alpha[..., None]], axis=2)


class _PaperCupScene(_Scene):
    """An upside-down paper cup: the top moves down, past buckling the walls fold out."""

    height_mm, top_mm, rim_mm, crease_at = 30.0, 19.0, 28.0, 0.45

    def __init__(self, spec: SynthSpec, index: int):
        super().__init__(spec, index)
        self.law = spec.papercup
        self.contact = (self.center_x, self.table_y - self.height_mm * self.mm)
        rng = np.random.default_rng([spec.seed, index, 3])
        self.band = tuple(float(c) for c in rng.uniform(0.9, 1.0) * np.array([60, 60, 200]))

    def draw_object(self, image, surface, surface_x, fold):
        cv2, mm, x, base = self.cv2, self.mm, self.center_x, self.table_y
        height = (self.height_mm - surface) * mm
        top_y = base - height
        crease_y = base - self.crease_at * height
        crease_half = (self.rim_mm + (self.top_mm - self.rim_mm) * self.crease_at) / 2 * mm
        bulge = fold * (self.law.fold + 0.4 * max(0.0, surface - self.law.buckle_deflection)) * mm
        rim, top = self.rim_mm / 2 * mm, self.top_mm / 2 * mm
        left = [(x - rim, base), (x - crease_half - bulge, crease_y), (x - top, top_y)]
        right = [(x + top, top_y), (x + crease_half + bulge, crease_y), (x + rim, base)]
        outline = left + right
        cv2.fillPoly(image, [_pts(outline)], (222, 228, 232), cv2.LINE_AA, _SHIFT)
        lower = [left[0], left[1], right[1], right[2]]
        dim = 1.0 - 0.25 * fold
        cv2.fillPoly(image, [_pts(lower)], (200 * dim, 208 * dim, 214 * dim), cv2.LINE_AA, _SHIFT)

        def wall(points, frac):  # a point on the upper wall segment at `frac` of the height
            (x1, y1), (x2, y2) = points
            y = base - frac * height
            t = (y - y1) / (y2 - y1)
            return (x1 + t * (x2 - x1), y)

        band = [
            wall((left[1], left[2]), 0.62),
            wall((left[1], left[2]), 0.76),
            wall((right[1], right[0]), 0.76),
            wall((right[1], right[0]), 0.62),
        ]
        cv2.fillPoly(image, [_pts(band)], self.band, cv2.LINE_AA, _SHIFT)
        cv2.polylines(image, [_pts(outline)], True, (120, 125, 130), 1, cv2.LINE_AA, _SHIFT)
        if fold > 0.02:
            c = 200 - 110 * fold
            cv2.line(
                image,
                (_fx(left[1][0]), _fx(crease_y)),
                (_fx(right[1][0]), _fx(crease_y)),
                (c, c, c),
                1,
                cv2.LINE_AA,
                _SHIFT,
            )


class _StaplerScene(_Scene):
    """A stapler: the top arm rotates about its hinge as the probe pushes it down."""

    arm_mm, thickness_mm, rest_deg, contact_mm = 50.0, 7.0, 6.0, 34.0

    def __init__(self, spec: SynthSpec, index: int):
        super().__init__(spec, index)
        mm = self.mm
        self.hinge = (self.center_x - 23 * mm, self.table_y - 9 * mm)
        self.rest = math.radians(self.rest_deg)
        self.contact = self._arm_point(self.contact_mm, self.thickness_mm - 1, self.rest)
        cv2 = self.cv2
        base = [
            (self.center_x - 26 * mm, self.table_y),
            (self.center_x - 26 * mm, self.table_y - 6 * mm),
            (self.center_x + 26 * mm, self.table_y - 6 * mm),
            (self.center_x + 26 * mm, self.table_y),
        ]
        cv2.fillPoly(self.background, [_pts(base)], (55, 55, 60), cv2.LINE_AA, _SHIFT)
        cv2.circle(
            self.background,
            (_fx(self.hinge[0]), _fx(self.hinge[1])),
            _fx(2.2 * mm),
            (90, 90, 95),
            -1,
            cv2.LINE_AA,
            _SHIFT,
        )

    def _arm_point(self, u: float, w: float, phi: float) -> tuple[float, float]:
        """Point `u` mm along the arm and `w` mm above its axis, arm raised by `phi`."""
        mm, (hx, hy) = self.mm, self.hinge
        return (
            hx + (u * math.cos(phi) - w * math.sin(phi)) * mm,
            hy + (-u * math.sin(phi) - w * math.cos(phi)) * mm,
        )

    def draw_object(self, image, surface, surface_x, fold):
        cv2, mm = self.cv2, self.mm
        phi = self.rest - surface / self.contact_mm
        spring_u = 40.0
        top = self._arm_point(spring_u, -1.0, phi)
        bottom = (top[0], self.table_y - 6 * mm)
        n = 8
        zig = [
            (
                top[0] + (1.2 * mm if i % 2 else -1.2 * mm) * (0 < i < n),
                top[1] + (bottom[1] - top[1]) * i / n,
            )
            for i in range(n + 1)
        ]
        cv2.polylines(image, [_pts(zig)], False, (170, 175, 180), 1, cv2.LINE_AA, _SHIFT)
        arm = [
            self._arm_point(-3, -1, phi),
            self._arm_point(-3, self.thickness_mm - 1, phi),
            self._arm_point(self.arm_mm, self.thickness_mm - 1, phi),
            self._arm_point(self.arm_mm, -1, phi),
        ]
        cv2.fillPoly(image, [_pts(arm)], (40, 40, 165), cv2.LINE_AA, _SHIFT)
        cap = [
            self._arm_point(-3, self.thickness_mm - 1, phi),
            self._arm_point(-3, self.thickness_mm - 2.5, phi),
            self._arm_point(self.arm_mm, self.thickness_mm - 2.5, phi),
            self._arm_point(self.arm_mm, self.thickness_mm - 1, phi),
        ]
        cv2.fillPoly(image, [_pts(cap)], (175, 175, 180), cv2.LINE_AA, _SHIFT)
        cv2.circle(
            image,
            (_fx(self.hinge[0]), _fx(self.hinge[1])),
            _fx(1.0 * mm),
            (30, 30, 30),
            -1,
            cv2.LINE_AA,
            _SHIFT,
        )


_SCENES = {
    "sponge": _SpongeScene,
    "tube": _TubeScene,
    "papercup": _PaperCupScene,
    "stapler": _StaplerScene,
}


@functools.lru_cache(maxsize=4)
def _scene(spec: SynthSpec, index: int) -> _Scene:
    return _SCENES[spec.conditions()[index][0]](spec, index)


def render_frames(
    spec: SynthSpec,
    index: int,
    group: int,
    tip: np.ndarray,
    surface: np.ndarray,
    surface_x: np.ndarray,
    fold: np.ndarray,
):
    """Yield the uint8 BGR frames of one group of condition `index` (sensor noise included).

    The sensor noise is drawn from a bank of noise images, each frame taking a random image
    and a random 2-D shift of it: as random as fresh noise to any model, at a fraction of the
    cost of drawing 3 * size^2 normals per frame.
    """
    scene = _scene(spec, index)
    cv2 = scene.cv2
    rng = np.random.default_rng([spec.seed, index, 2, group])
    size = spec.image_size
    noise = np.round(rng.standard_normal((8, size, size, 3)) * scene.noise_sigma)
    noise = np.tile(np.clip(noise, -255, 255), (1, 2, 2, 1))
    # Signed noise as two saturating uint8 operations: + its positive part, - its negative part.
    brighter = np.maximum(noise, 0).astype(np.uint8)
    darker = np.maximum(-noise, 0).astype(np.uint8)
    picks = rng.integers(0, [len(noise), size, size], size=(len(tip), 3))
    flicker = 1.0 + rng.normal(0.0, spec.flicker, size=len(tip))
    for i in range(len(tip)):
        image = scene.background.copy()
        scene.draw_object(image, float(surface[i]), float(surface_x[i]), float(fold[i]))
        scene.draw_rod(image, float(tip[i]))
        lit = cv2.multiply(image, scene.gain_map, scale=float(flicker[i]) / 255.0)
        k, dy, dx = picks[i]
        lit = cv2.add(lit, brighter[k, dy : dy + size, dx : dx + size])
        yield cv2.subtract(lit, darker[k, dy : dy + size, dx : dx + size])


def _render_group(task: tuple) -> int:
    """Worker: render and write the JPEGs of one group; returns the number of frames."""
    import cv2

    cv2.setNumThreads(1)
    spec, index, group, first_frame, folder, tip, surface, surface_x, fold = task
    params = [cv2.IMWRITE_JPEG_QUALITY, spec.jpeg_quality]
    frames = render_frames(spec, index, group, tip, surface, surface_x, fold)
    for offset, image in enumerate(frames):
        ok, data = cv2.imencode(".jpg", image, params)
        if not ok:
            raise RuntimeError(f"cv2.imencode failed for frame {first_frame + offset} in {folder}")
        with open(os.path.join(folder, f"{first_frame + offset}.jpg"), "wb") as fh:
            fh.write(data.tobytes())
    return len(tip)


# --- writing a dataset -------------------------------------------------------------------


def _read_meta(folder: Path) -> dict | None:
    try:
        meta = json.loads((folder / META_FILE).read_text())
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) and meta.get("generator") == GENERATOR_NAME else None


def _prepare_output(out: Path, spec: SynthSpec) -> None:
    """Create `out`, or accept it if empty or a synthetic dataset of this very spec."""
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out}: exists and is not a folder")
    if out.exists() and any(out.iterdir()):
        meta = _read_meta(out)
        same = (
            meta is not None
            and meta.get("generator_version") == GENERATOR_VERSION
            and meta.get("spec") == spec.to_json()
        )
        if not same:
            raise FileExistsError(
                f"--out {out}: folder is not empty and is not a synthetic dataset of this "
                f"spec (profile {spec.profile!r}, seed {spec.seed}, generator "
                f"{GENERATOR_VERSION}); refusing to write into it: choose a new or empty folder"
            )
    out.mkdir(parents=True, exist_ok=True)
    marker = {
        "generator": GENERATOR_NAME,
        "generator_version": GENERATOR_VERSION,
        "complete": False,
        "spec": spec.to_json(),
    }
    _write_json(out / META_FILE, marker)


def _write_json(path: Path, obj: dict) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


def _label_text(track: ConditionTrack) -> tuple[str, np.ndarray]:
    """test.txt content `N,force,dummy` (6 significant digits) and the forces as written."""
    lines = [
        f"{n},{f:.6g},{d:.6g}"
        for n, f, d in zip(
            range(1, len(track.label) + 1), track.label.tolist(), track.dummy.tolist()
        )
    ]
    written = np.array([float(line.split(",")[1]) for line in lines])
    return "\n".join(lines) + "\n", written


def noise_floor(labels: list[np.ndarray], sigmas: list[float], offsets: list[np.ndarray]) -> dict:
    """The best MSE / R2 any model can reach on min-max-normalised labels (NOISE_FLOOR_FORMULA).

    `labels` per condition; `sigmas` the load-cell noise of each condition; `offsets` the
    zero offset of each frame of each condition.
    """
    y_all = np.concatenate(labels)
    fmin, fmax = float(y_all.min()), float(y_all.max())
    span2 = (fmax - fmin) ** 2
    n = np.array([len(y) for y in labels], dtype=np.float64)
    mean_sigma2 = float(np.sum(n * np.square(sigmas)) / n.sum())
    var_y = float(np.var((y_all - fmin) / (fmax - fmin)))
    mse = mean_sigma2 / span2
    mse_offsets = (mean_sigma2 + float(np.mean(np.square(np.concatenate(offsets))))) / span2
    return {
        "mse": mse,
        "r2": 1.0 - mse / var_y,
        "mse_with_offsets": mse_offsets,
        "r2_with_offsets": 1.0 - mse_offsets / var_y,
        "load_cell_sigma": math.sqrt(mean_sigma2),
        "force_min": fmin,
        "force_max": fmax,
        "normalised_label_variance": var_y,
        "formula": NOISE_FLOOR_FORMULA,
    }


def _pool_context():
    import multiprocessing as mp

    methods = mp.get_all_start_methods()
    return mp.get_context("forkserver" if "forkserver" in methods else "spawn")


def generate(
    out: Path | str, spec: SynthSpec, *, progress: bool = True, workers: int | None = None
) -> dict:
    """Write the synthetic dataset of `spec` into `out`; return (and write) its meta.json.

    Refuses a non-empty `out` unless it holds a synthetic dataset of the same spec and
    generator version (user data is never overwritten). Physics runs here (it is cheap);
    the frames are rendered by a process pool over (condition, group).
    """
    from tqdm import tqdm

    validate_spec(spec)
    out = Path(out)
    _prepare_output(out, spec)

    tracks = [simulate_condition(spec, i) for i in range(len(spec.conditions()))]
    tasks, written_labels = [], []
    for index, track in enumerate(tracks):
        folder = out / track.name
        folder.mkdir(exist_ok=True)
        text, written = _label_text(track)
        (folder / LABEL_FILE).write_text(text)
        written_labels.append(written)
        for g in track.groups:
            lo, hi = g["first_frame"] - 1, g["last_frame"]
            tasks.append(
                (
                    spec,
                    index,
                    g["index"],
                    g["first_frame"],
                    str(folder),
                    track.tip[lo:hi],
                    track.surface[lo:hi],
                    track.surface_x[lo:hi],
                    track.fold[lo:hi],
                )
            )
    total = sum(len(t[5]) for t in tasks)

    if workers is None:
        workers = 1 if total < 2000 else (os.cpu_count() or 1)
    workers = max(1, min(workers, len(tasks)))
    bar = tqdm(total=total, unit="frame", desc=f"synth {spec.profile}", disable=not progress)
    try:
        if workers == 1:
            for task in tasks:
                bar.update(_render_group(task))
        else:
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(workers, mp_context=_pool_context()) as pool:
                futures = [pool.submit(_render_group, t) for t in tasks]
                try:
                    for future in as_completed(futures):
                        bar.update(future.result())
                except BaseException:
                    for future in futures:
                        future.cancel()
                    raise
    finally:
        bar.close()

    offsets = [
        np.concatenate([np.full(g["n_frames"], g["load_cell_offset"]) for g in t.groups])
        for t in tracks
    ]
    floor = noise_floor(written_labels, [spec.load_cell_sigma] * len(tracks), offsets)
    meta = {
        "generator": GENERATOR_NAME,
        "generator_version": GENERATOR_VERSION,
        "complete": True,
        "spec": spec.to_json(),
        "n_frames": total,
        "force_unit": "N",
        "noise_floor": floor,
        "conditions": [
            {
                "name": t.name,
                "object": t.object,
                "angle": t.angle,
                "lux": t.lux,
                "illumination_code": CODE_BY_LUX[t.lux],
                "n_frames": len(t.label),
                "load_cell_sigma": spec.load_cell_sigma,
                "force_min": float(w.min()),
                "force_max": float(w.max()),
                "groups": t.groups,
            }
            for t, w in zip(tracks, written_labels)
        ],
    }
    _write_json(out / META_FILE, meta)
    return meta


def is_complete(folder: Path) -> bool:
    """Whether `folder` holds a finished synthetic dataset of this generator version."""
    meta = _read_meta(folder)
    return bool(
        meta and meta.get("complete") and meta.get("generator_version") == GENERATOR_VERSION
    )


def ensure_synthetic(
    profile: str = "quick", seed: int = 0, *, root: Path | None = None, progress: bool = True
) -> Path:
    """The synthetic dataset of `profile` and `seed`, generated on first use.

    It lives in `(root or cache_root()/"synthetic") / f"{profile}-seed{seed}-{GENERATOR_VERSION}"`;
    it is written to a hidden temporary sibling and renamed when complete, so an interrupted
    generation never looks like a dataset.
    """
    if profile not in SYNTH_PROFILES:
        raise ValueError(
            f"unknown synthetic profile {profile!r}; known: {', '.join(SYNTH_PROFILES)}"
        )
    spec = replace(SYNTH_PROFILES[profile], seed=seed)
    base = Path(root) if root is not None else cache_root() / "synthetic"
    final = base / f"{profile}-seed{seed}-{GENERATOR_VERSION}"
    if is_complete(final):
        return final
    if final.exists():
        raise FileExistsError(
            f"{final} exists but is not a complete synthetic dataset; remove it to regenerate"
        )
    base.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=base))
    try:
        generate(tmp, spec, progress=progress)
        try:
            os.rename(tmp, final)
        except OSError:
            if not is_complete(final):  # not a concurrent generation that finished first
                raise
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
