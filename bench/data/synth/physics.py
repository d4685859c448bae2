"""The simulated probe, objects and load cell: press cycles, contact laws, one track per condition.

- A rod presses the object from above along its own axis, tilted by the condition's angle
  (0-30 degrees), in press cycles of varied depth, speed and dwell (each group differs).
- The force comes from the material's contact law (`bench.data.synth.laws`) with
  hysteresis; the `press_*` functions below integrate them frame by frame.
- Material parameters vary per group (`SynthSpec.material_variation`); the load cell adds
  Gaussian noise and a small zero offset per group (near-zero, sometimes negative values out
  of contact).

Determinism: condition `index` draws from a numpy Generator seeded with (seed, index, 0)
(docs/architecture.md "Synthetic data").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bench.data.synth.laws import (
    MaterialLaw,
    PaperCupLaw,
    SpongeLaw,
    StaplerLaw,
    TubeLaw,
    law_to_json,
    vary,
)
from bench.data.synth.spec import SynthSpec, condition_name


@dataclass(frozen=True)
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


# --- press cycles ------------------------------------------------------------------------


@dataclass(frozen=True)
class PressCycle:
    """One press: its depth, and the frames from the start of the descent to the end of the rise."""

    depth_mm: float
    start_frame: int  # counted from the group's first frame (0)
    end_frame: int

    def to_json(self, first_frame: int) -> dict:
        """meta.json's record, frames numbered as in a condition where the group starts at
        frame `first_frame`."""
        return {
            "depth_mm": self.depth_mm,
            "start_frame": first_frame + self.start_frame,
            "end_frame": first_frame + self.end_frame,
        }


@dataclass(frozen=True)
class PressTrajectory:
    """The tip's motion during a group of press cycles, one entry per frame."""

    tip: np.ndarray  # mm, positive down
    velocity: np.ndarray  # mm / s, positive down
    cycles: tuple[PressCycle, ...]


def press_trajectory(
    rng: np.random.Generator,
    n_frames: int,
    n_cycles: int,
    fps: float,
    depth: tuple[float, float],
    clearance: float,
) -> PressTrajectory:
    """Tip depth and velocity (mm, mm/s; positive down) of a group of press cycles.

    Each cycle rests, descends, dwells and rises with smooth (cosine) velocity profiles; the
    phase durations are random and scaled so the group lasts exactly `n_frames` frames, so
    depth, speed and dwell all vary from cycle to cycle.
    """
    depths = rng.uniform(*depth, size=n_cycles)
    durations = _phase_durations(rng, n_cycles, n_frames, fps)
    ends = np.cumsum(durations)
    starts = ends - durations
    z_from, z_to, cycles = [], [], []
    for c, d in enumerate(depths):
        z_from += [-clearance, -clearance, d, d]
        z_to += [-clearance, d, d, -clearance]
        cycles.append(
            PressCycle(
                depth_mm=round(float(d), 4),
                start_frame=int(math.ceil(starts[4 * c + 1] * fps)),
                end_frame=int(math.floor(ends[4 * c + 3] * fps)),
            )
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
    return PressTrajectory(tip=tip, velocity=velocity, cycles=tuple(cycles))


def _phase_durations(
    rng: np.random.Generator, n_cycles: int, n_frames: int, fps: float
) -> np.ndarray:
    """Seconds of each phase: per cycle rest, descent, dwell, rise; then a final rest."""
    weights = []
    for _ in range(n_cycles):
        weights += [
            rng.uniform(0.15, 0.35),
            rng.uniform(0.2, 0.4),
            rng.uniform(0.0, 0.25),
            rng.uniform(0.15, 0.4),
        ]
    weights.append(rng.uniform(0.1, 0.25))  # final rest
    return np.asarray(weights) / np.sum(weights) * (n_frames / fps)


# --- contact laws ------------------------------------------------------------------------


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


@dataclass(frozen=True)
class ContactResponse:
    """What an object does under a stretch of tip motion, one entry per frame."""

    force: list[float]  # N, normal to the rest surface, noise-free
    surface: list[float]  # mm: visible deflection under the probe
    fold: list[float]  # 0..1: how buckled the paper cup's wall is (0 for other objects)


# The laws whose objects do not fold; the paper cup's press_papercup also returns its fold.
_PRESS_UNFOLDING = {"sponge": press_sponge, "tube": press_tube, "stapler": press_stapler}


def press(
    obj: str,
    law: MaterialLaw,
    tip: np.ndarray,
    velocity: np.ndarray,
    dt: float,
    state: dict[str, float],
) -> ContactResponse:
    """The contact law of `obj` over the tip motion; `state` carries the material's memory."""
    if obj == "papercup":
        force, surface, fold = press_papercup(law, tip, velocity, dt, state)
    else:
        force, surface = _PRESS_UNFOLDING[obj](law, tip, velocity, dt, state)
        fold = [0.0] * len(tip)
    return ContactResponse(force=force, surface=surface, fold=fold)


# --- one condition -----------------------------------------------------------------------


@dataclass(frozen=True)
class GroupTrack:
    """One group of press cycles of a condition, one entry per frame, and its meta.json record."""

    tip: np.ndarray
    tip_velocity: np.ndarray
    surface: np.ndarray
    fold: np.ndarray
    force: np.ndarray
    label: np.ndarray
    record: dict  # index, frames, load-cell offset, clearance, material parameters, cycles


def simulate_condition(spec: SynthSpec, index: int) -> ConditionTrack:
    """Probe, material state and load cell of condition `index` of `spec.conditions()`.

    Groups follow each other in time, so the material state (a sponge still recovering, a
    cup still folded) carries over from one group to the next.
    """
    obj, angle, lux = spec.conditions()[index]
    rng = np.random.default_rng([spec.seed, index, 0])
    state: dict[str, float] = {}
    groups: list[GroupTrack] = []
    first_frame = 1
    for group in range(spec.groups_per_condition):
        groups.append(_simulate_group(spec, obj, angle, group, first_frame, rng, state))
        first_frame += len(groups[-1].tip)

    tip = np.concatenate([g.tip for g in groups])
    surface = np.concatenate([g.surface for g in groups])
    label = np.concatenate([g.label for g in groups])
    return ConditionTrack(
        name=condition_name(obj, angle, lux),
        object=obj,
        angle=angle,
        lux=lux,
        tip=tip,
        tip_velocity=np.concatenate([g.tip_velocity for g in groups]),
        surface=surface,
        surface_x=_dent_position(tip, surface, angle),
        fold=np.concatenate([g.fold for g in groups]),
        force=np.concatenate([g.force for g in groups]),
        label=label,
        dummy=rng.normal(0.0, spec.dummy_sigma, size=len(label)),
        groups=[g.record for g in groups],
    )


def _simulate_group(
    spec: SynthSpec,
    obj: str,
    angle: int,
    group: int,
    first_frame: int,
    rng: np.random.Generator,
    state: dict[str, float],
) -> GroupTrack:
    """Group `group` of a condition, starting at frame `first_frame` in material `state`."""
    jitter = spec.frames_per_group_jitter
    n = spec.frames_per_group + (int(rng.integers(-jitter, jitter + 1)) if jitter else 0)
    n_cycles = max(1, round(n / spec.frames_per_cycle))
    law = vary(spec.law(obj), rng, spec.material_variation)
    clearance = float(rng.uniform(*spec.clearance_mm))
    motion = press_trajectory(rng, n, n_cycles, spec.fps, law.depth, clearance)
    contact = press(obj, law, motion.tip, motion.velocity, 1.0 / spec.fps, state)
    axial = 1.0 / math.cos(math.radians(angle))  # sticking tip: the reaction is along the rod
    force = np.asarray(contact.force) * axial
    offset = float(rng.normal(0.0, spec.load_cell_offset_sigma))
    label = force + offset + rng.normal(0.0, spec.load_cell_sigma, size=n)
    record = {
        "index": group,
        "first_frame": first_frame,
        "last_frame": first_frame + n - 1,
        "n_frames": n,
        "load_cell_offset": round(offset, 6),
        "clearance_mm": round(clearance, 4),
        "material": law_to_json(law),
        "cycles": [c.to_json(first_frame) for c in motion.cycles],
    }
    return GroupTrack(
        tip=np.asarray(motion.tip, dtype=np.float64),
        tip_velocity=np.asarray(motion.velocity, dtype=np.float64),
        surface=np.asarray(contact.surface, dtype=np.float64),
        fold=np.asarray(contact.fold, dtype=np.float64),
        force=np.asarray(force, dtype=np.float64),
        label=np.asarray(label, dtype=np.float64),
        record=record,
    )


def _dent_position(tip: np.ndarray, surface: np.ndarray, angle: int) -> np.ndarray:
    """mm from the rest contact: the deformation sits where the tilted tip last touched."""
    tip_x = -tip * math.tan(math.radians(angle))
    touching = (tip > 0) & (surface > 0)
    last_touch = np.maximum.accumulate(np.where(touching, np.arange(len(tip)), 0))
    return np.where(touching | (last_touch > 0), tip_x[last_touch], 0.0)
