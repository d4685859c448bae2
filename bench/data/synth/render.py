"""The pictures: one scene per object, and the frames of a group of press cycles.

A scene is the static part of one condition's picture (wall, table, the object at rest, the
light level); `render_frames` draws the rod and the deformed object on it for every frame of
a group, with brightness, flicker and sensor noise (docs/architecture.md "Synthetic data").

Determinism: the scene of condition `index` draws from a numpy Generator seeded with
(seed, index, 1), its object's texture or colour from (seed, index, 3), and the frames of
group `group` from (seed, index, 2, group), so a process pool over groups gives the same
bytes as one process. The same bytes on every x86-64 CPU as well: numpy's array `power`
has AVX-512 kernels that round the last bit differently from its other paths (its exp,
log and arctan2 too, none of which is used on arrays here), so the frames raise arrays to
a power only through `_power`, numpy's scalar path, which is the same with or without
AVX-512 (docs/architecture.md "Synthetic data").
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from bench.data.synth.spec import SynthSpec

_SHIFT = 4  # cv2 fixed-point bits: sub-pixel geometry, so small motions change the image
_ONE = 1 << _SHIFT


def _fx(value: float) -> int:
    return int(round(value * _ONE))


def _power(base: np.ndarray, exponent: float) -> np.ndarray:
    """`base ** exponent` element by element in `base`'s dtype, through numpy's scalar path
    (the C library's pow): equal, bit for bit, to the array power of a CPU without AVX-512,
    whichever CPU runs it (see the module's docstring)."""
    base = np.asarray(base)
    power = base.dtype.type(exponent)
    values = [value**power for value in base.ravel()]
    return np.array(values, dtype=base.dtype).reshape(base.shape)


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
        self._draw_clamp(image, cx, cy)

    def _draw_clamp(self, image: np.ndarray, cx: float, cy: float) -> None:
        """The clamp of the translation stage, 34 mm up the rod from its end's centre."""
        cv2, mm = self.cv2, self.mm
        sin, cos = math.sin(self.angle), math.cos(self.angle)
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
        shade = _power(1.0 / scale, 0.8)  # compressed material looks darker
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
        shade = (
            0.45
            + 0.55 * _power(np.sin(np.pi * y), 0.7)
            + 0.35 * np.exp(-(((y - 0.28) / 0.08) ** 2))
        )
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


@dataclass(frozen=True)
class GroupMotion:
    """What the camera sees move during one group, one entry per frame."""

    tip: np.ndarray  # mm below the rest surface along the vertical (negative: above it)
    surface: np.ndarray  # mm: visible deflection of the object under the probe (>= 0)
    surface_x: np.ndarray  # mm: lateral position of that deflection, from the rest contact
    fold: np.ndarray  # 0..1: how buckled the paper cup's wall is (0 for other objects)


def render_frames(spec: SynthSpec, index: int, group: int, motion: GroupMotion):
    """Yield the uint8 BGR frames of one group of condition `index` (sensor noise included).

    The sensor noise is drawn from a bank of noise images, each frame taking a random image
    and a random 2-D shift of it: as random as fresh noise to any model, at a fraction of the
    cost of drawing 3 * size^2 normals per frame.
    """
    scene = _scene(spec, index)
    cv2 = scene.cv2
    rng = np.random.default_rng([spec.seed, index, 2, group])
    size = spec.image_size
    n_frames = len(motion.tip)
    noise = np.round(rng.standard_normal((8, size, size, 3)) * scene.noise_sigma)
    noise = np.tile(np.clip(noise, -255, 255), (1, 2, 2, 1))
    # Signed noise as two saturating uint8 operations: + its positive part, - its negative part.
    brighter = np.maximum(noise, 0).astype(np.uint8)
    darker = np.maximum(-noise, 0).astype(np.uint8)
    picks = rng.integers(0, [len(noise), size, size], size=(n_frames, 3))
    flicker = 1.0 + rng.normal(0.0, spec.flicker, size=n_frames)
    for i in range(n_frames):
        image = scene.background.copy()
        scene.draw_object(
            image, float(motion.surface[i]), float(motion.surface_x[i]), float(motion.fold[i])
        )
        scene.draw_rod(image, float(motion.tip[i]))
        lit = cv2.multiply(image, scene.gain_map, scale=float(flicker[i]) / 255.0)
        k, dy, dx = picks[i]
        lit = cv2.add(lit, brighter[k, dy : dy + size, dx : dx + size])
        yield cv2.subtract(lit, darker[k, dy : dy + size, dx : dx + size])
