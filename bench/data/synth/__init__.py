"""The built-in synthetic dataset: a rod probe pressing four objects, filmed at 120 fps.

It writes exactly the real layout (docs/architecture.md "Data"), plus `meta.json` with every
generator parameter, the group boundaries and the noise floor. The physics is chosen so that
the paper's questions are real questions on it: the force depends on the deformation seen
AND on its history, material parameters vary per group, light levels change brightness and
sensor noise, and the load cell adds noise and a per-group zero offset.

- `spec`: `SynthSpec`, every parameter of the generator, and its profiles;
- `laws`: the material contact laws of the four objects and their per-group variation;
- `physics`: press cycles, the laws' integration, one `ConditionTrack` per condition;
- `render`: one scene per object and the frames of a group;
- `raster`: the anti-aliased shapes, resizes and remap that `render` draws with, in numpy;
- `writer`: `generate` (labels, JPEGs by a process pool, meta.json) and `ensure_synthetic`.

Determinism: each condition's physics and each group's rendering draw from a numpy Generator
seeded with (seed, condition index[, group]), so a process pool gives the same bytes as one
process; and the pictures are numpy arithmetic that IEEE 754 fixes, so every CPU, numpy and
OpenCV release (4.8 to 5.x, which only encodes the JPEGs) gives the same bytes too.
"""

from bench.data.synth.laws import PaperCupLaw, SpongeLaw, StaplerLaw, TubeLaw
from bench.data.synth.physics import (
    press_papercup,
    press_sponge,
    press_stapler,
    press_tube,
    simulate_condition,
)
from bench.data.synth.spec import SYNTH_PROFILES, SynthSpec, validate_spec
from bench.data.synth.writer import GENERATOR_VERSION, ensure_synthetic, generate

__all__ = [
    "GENERATOR_VERSION",
    "SYNTH_PROFILES",
    "PaperCupLaw",
    "SpongeLaw",
    "StaplerLaw",
    "SynthSpec",
    "TubeLaw",
    "ensure_synthetic",
    "generate",
    "press_papercup",
    "press_sponge",
    "press_stapler",
    "press_tube",
    "simulate_condition",
    "validate_spec",
]
