"""The material contact laws of the four objects, their parameters and per-group variation.

Units: millimetres, newtons, seconds. `d` is the indentation below the object's rest surface.
The force comes from a contact law per material with hysteresis, so it depends on the
deformation seen AND on its history (docs/architecture.md "Synthetic data"):

- sponge: Hunt-Crossley loading `F = k d^n (1 + alpha dd/dt)`; its surface recovers with a
  time constant and can push back only as fast as it recovers, so on unloading the force is
  lower at the same depth and drops to zero while the dent is still visible;
- paper cup: stiff, then buckles past a critical deflection (the force drops, the wall
  visibly folds) and unfolds slowly once released;
- tube: elastic Hertz-like contact `F = k d^1.5 (1 + alpha dd/dt)`;
- stapler: stiff contact on an arm held by a preloaded hinge spring with friction; the arm
  rotates, and friction makes loading and unloading forces differ at the same angle.

The laws' equations are `bench.data.synth.physics.press_*`; here are their parameters. The
parameters named in a law's `varied` change per group by a factor U(1 - v, 1 + v) (`vary`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import ClassVar

import numpy as np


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


def vary(law: MaterialLaw, rng: np.random.Generator, variation: float) -> MaterialLaw:
    """`law` with each of its `varied` parameters scaled by a factor U(1 - v, 1 + v)."""
    factors = rng.uniform(1.0 - variation, 1.0 + variation, size=len(law.varied))
    return replace(law, **{n: getattr(law, n) * float(f) for n, f in zip(law.varied, factors)})


def law_to_json(law: MaterialLaw) -> dict:
    """Every parameter of `law` as JSON types, floats rounded to 6 decimals (meta.json)."""
    return {f.name: _rounded(getattr(law, f.name)) for f in fields(law)}


def _rounded(value):
    if isinstance(value, float):
        return round(value, 6)
    if isinstance(value, tuple):
        return [_rounded(v) for v in value]
    return value
