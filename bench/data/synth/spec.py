"""Every parameter of the synthetic dataset (`SynthSpec`), its profiles and their checks.

A spec fixes the conditions (object x angle x lux, docs/architecture.md "Data"), the groups of
press cycles per condition, the camera, the load cell and the material laws; `meta.json`
records it whole.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

from bench.data.layout import OBJECTS
from bench.data.synth.laws import MaterialLaw, PaperCupLaw, SpongeLaw, StaplerLaw, TubeLaw

# Illumination code written in folder names for each lux level (the reader maps them back).
CODE_BY_LUX = {350: 50, 550: 75, 750: 100}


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
