"""The pictures: one scene per object, and the frames of a group of press cycles.

A scene is the static part of one condition's picture (wall, table, the object at rest, the
light level); `render_frames` draws the rod and the deformed object on it for every frame of
a group, with brightness, flicker and sensor noise (docs/architecture.md "Synthetic data").

Determinism: the scene of condition `index` draws from a numpy Generator seeded with
(seed, index, 1), its object's texture or colour from (seed, index, 3), and the frames of
group `group` from (seed, index, 2, group), so a process pool over groups gives the same
bytes as one process. The same bytes on every x86-64 CPU as well: numpy's array `power`
has AVX-512 kernels that round the last bit differently from its other paths (its exp,
log, sin, cos and arctan2 too), so the frames raise arrays to a power only through
`_power`, numpy's scalar path, which is the same with or without AVX-512, and take sines,
cosines and exponentials of arrays only through `_scalar_map` (Python's `math`, element by
element). And the same bytes with every OpenCV: the pictures are drawn, resized and remapped
by `bench.data.synth.raster` (numpy arithmetic in a fixed order), never by OpenCV, whose
`remap` and `resize` differ between 4.x and 5.x; OpenCV only encodes the finished frames
(`writer`), which gives the same bytes from 4.8 to 5.x (docs/architecture.md "Synthetic
data").
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from bench.data.synth import raster
from bench.data.synth.spec import SynthSpec

# The sizes of the shapes as generator version 2 drew them with OpenCV's anti-aliased drawing
# (measured on OpenCV 5.1), so that the pictures keep their look: its lines, polygons and
# discs on uint8 images carry an anti-aliased outline 1.36 px wide, centred on their edge,
# so each reaches 0.68 px beyond its outline; a line of integer thickness t > 1 is a band
# 2 * ceil(t / 2) px wide plus that outline. Its discs on float images (the sponge's pores)
# are hard-edged and cover pi * (r^2 + 0.7) px on average for radii of 0.5-1.4 px.
_AA_REACH = 0.68
_PORE_AREA = 0.7


def _line_width(thickness: int) -> float:
    """The width in pixels of version 2's anti-aliased line of integer `thickness`."""
    return (2 * math.ceil(thickness / 2) if thickness > 1 else 0) + 2 * _AA_REACH


def _power(base: np.ndarray, exponent: float) -> np.ndarray:
    """`base ** exponent` element by element in `base`'s dtype, through numpy's scalar path
    (the C library's pow): equal, bit for bit, to the array power of a CPU without AVX-512,
    whichever CPU runs it (see the module's docstring)."""
    base = np.asarray(base)
    power = base.dtype.type(exponent)
    values = [value**power for value in base.ravel()]
    return np.array(values, dtype=base.dtype).reshape(base.shape)


def _scalar_map(function, values: np.ndarray) -> np.ndarray:
    """`function` (a `math` function of one float) of every element, in `values`' dtype."""
    values = np.asarray(values)
    out = [function(float(value)) for value in values.ravel()]
    return np.array(out, dtype=values.dtype).reshape(values.shape)


@dataclass(frozen=True)
class _RodPixels:
    """The pixels the rod can cover (sorted by `u`) and their coordinates: `u` up the rod's
    axis from its end's rest centre (ox, oy), `v` across it, `vh` across the highlight's."""

    shape: tuple[int, ...]
    index: np.ndarray  # raster.pixel_index of the pixels
    u: np.ndarray
    v2: np.ndarray
    abs_v: np.ndarray
    vh2: np.ndarray
    abs_vh: np.ndarray
    ox: float
    oy: float
    body: float  # the radius of the body, px
    highlight: float  # the half width of the highlight, px
    reach: float  # how far from the axis a pixel's centre can be covered, px
    clamp_index: np.ndarray  # the same for the clamp: its pixels, sorted by clamp_u
    clamp_u: np.ndarray
    clamp_v: np.ndarray  # |v| less the clamp's half width: the signed distance to its sides
    clamp_from: float  # where the clamp starts and ends up the axis from the end, px
    clamp_to: float
    clamp_reach: float


class _Scene:
    """The static part of one condition's picture, and how to draw a frame of it."""

    _rod: _RodPixels | None = None

    def __init__(self, spec: SynthSpec, index: int):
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
        # Brightness as a map of whole grey levels (the same for the three channels), times
        # flicker / 255 per frame.
        self.gain_map = np.round(255 * gain * vignette).astype(np.float32)
        self.noise_sigma = spec.sensor_noise * (spec.reference_lux / lux) ** (
            spec.sensor_noise_exponent
        )

    def _background(self, rng: np.random.Generator) -> np.ndarray:
        """The wall, the table and its front edge: BGR planes (3, size, size), uint8."""
        size = self.size
        low = raster.resize(rng.standard_normal((8, 8)).astype(np.float32), size, size, "cubic")
        wall = np.array([200, 196, 188], np.float32)[:, None, None] + 8.0 * low
        rows = np.arange(size, dtype=np.float32)[:, None]
        wall = wall * (0.9 + 0.1 * rows / size)
        streaks = rng.standard_normal((size, 6)).astype(np.float32)
        streaks = raster.resize(streaks, size, size, "linear")
        table = np.array([70, 110, 150], np.float32)[:, None, None] + 10.0 * streaks
        image = np.where(rows < self.table_y, wall, table)
        image = np.clip(image, 0, 255).astype(np.uint8)
        y = int(round(self.table_y))
        raster.line(image, (0, y), (size - 1, y), _line_width(1), (50, 80, 110))
        return image

    def draw_object(self, image: np.ndarray, surface: float, surface_x: float, fold: float):
        raise NotImplementedError

    def draw_rod(self, image: np.ndarray, tip: float) -> None:
        """The rod, moving along its tilted axis; `tip` mm below the rest contact point."""
        rod = self._rod_pixels(image.shape)
        # The centre of the hemispherical end, `along` px up the axis from its rest position.
        along = -tip * self.mm / math.cos(self.angle)
        first = int(np.searchsorted(rod.u, along - rod.reach))  # the pixels it can reach
        du = rod.u[first:] - along
        behind = du < 0.0  # beside the end: the distance to the end's centre
        du2 = du * du
        to_body = np.where(behind, np.sqrt(du2 + rod.v2[first:]), rod.abs_v[first:])
        to_light = np.where(behind, np.sqrt(du2 + rod.vh2[first:]), rod.abs_vh[first:])
        layers = [
            (to_body - rod.body, (150, 150, 156)),
            (to_light - rod.highlight, (215, 215, 220)),
        ]
        raster.blend_at(image, rod.index[:, first:], layers)
        # The clamp of the translation stage: 34 to 39 mm up the rod from its end's centre,
        # 2.2 rod radii either side of the axis; its signed distance is the largest of its
        # four sides' (a convex polygon's), grown by _AA_REACH.
        lo = int(np.searchsorted(rod.clamp_u, along + rod.clamp_from - rod.clamp_reach))
        hi = int(np.searchsorted(rod.clamp_u, along + rod.clamp_to + rod.clamp_reach))
        du = rod.clamp_u[lo:hi] - along
        sides = np.maximum(np.maximum(rod.clamp_from - du, du - rod.clamp_to), rod.clamp_v[lo:hi])
        raster.blend_at(image, rod.clamp_index[:, lo:hi], [(sides - _AA_REACH, (45, 45, 50))])

    def _rod_pixels(self, shape: tuple[int, ...]) -> _RodPixels:
        """The pixels that the rod can cover, whatever its travel, and their coordinates.

        The rod is a ray up its axis from the centre of its end, `body` px in radius (the
        round end is the hemisphere: its radius >= rod_radius + _AA_REACH), and a highlight
        ray beside the axis within it: the distance to a ray is the distance to the axis
        beyond the end's centre, to the centre before it. Its far end lies beyond the image
        (1.5 image sizes from the end, as version 2 drew it), so the ray is the rod."""
        if self._rod is None or self._rod.shape != shape:
            sin, cos = math.sin(self.angle), math.cos(self.angle)
            ox, oy = self.contact[0], self.contact[1] - self.rod_radius  # its end at rest
            thickness = max(2, int(round(2 * self.rod_radius)))
            body = _line_width(thickness) / 2
            highlight = _line_width(max(1, thickness // 4)) / 2
            reach = body + 0.5
            far = 3.0 * self.size  # beyond the image either way
            p, q = (ox - far * sin, oy + far * cos), (ox + far * sin, oy - far * cos)
            rows, cols, x, y = raster.band_pixels(shape[1:], p, q, reach)
            u = (x - ox) * sin - (y - oy) * cos  # up the axis
            v = (x - ox) * cos + (y - oy) * sin  # across it
            vh = v + 0.35 * self.rod_radius  # across the highlight's axis
            order = np.argsort(u, kind="stable")
            u, v, vh = u[order], v[order], vh[order]
            canvas = np.empty(shape, np.uint8)  # only its shape matters to pixel_index
            across = 2.2 * self.rod_radius  # the clamp's half width
            clamp_reach = across + _AA_REACH + 0.5
            rows_c, cols_c, xc, yc = raster.band_pixels(shape[1:], p, q, clamp_reach)
            clamp_u = (xc - ox) * sin - (yc - oy) * cos
            clamp_v = np.abs((xc - ox) * cos + (yc - oy) * sin) - across
            clamp_order = np.argsort(clamp_u, kind="stable")
            self._rod = _RodPixels(
                shape=shape,
                index=raster.pixel_index(canvas, rows[order], cols[order]),
                u=u,
                v2=v * v,
                abs_v=np.abs(v),
                vh2=vh * vh,
                abs_vh=np.abs(vh),
                ox=ox,
                oy=oy,
                body=body,
                highlight=highlight,
                reach=reach,
                clamp_index=raster.pixel_index(canvas, rows_c[clamp_order], cols_c[clamp_order]),
                clamp_u=clamp_u[clamp_order],
                clamp_v=clamp_v[clamp_order],
                clamp_from=34.0 * self.mm,
                clamp_to=39.0 * self.mm,
                clamp_reach=clamp_reach,
            )
        return self._rod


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
        self.patch = self._texture(rng)  # (4, h, w) float32 planes: B, G, R, alpha (0..1)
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
        scale = self.h / (self.h - dent)
        map_y = ((self.rows - dent) * scale).astype(np.float32)
        map_x = np.broadcast_to(np.arange(c0, c1, dtype=np.float32), map_y.shape)
        warped = raster.remap_bilinear(self.patch, map_x, map_y)  # 0 (transparent) outside
        shade = _power(1.0 / scale, 0.8)  # compressed material looks darker
        alpha = warped[3]
        rows = slice(self.y0, self.y0 + self.h)
        cols = slice(self.x0 + c0, self.x0 + c1)
        roi = self.wall[:, rows, cols].astype(np.float32)
        roi = roi * (1.0 - alpha) + warped[:3] * (alpha * shade[None, :])
        image[:, rows, cols] = roi.astype(np.uint8)

    def draw_object(self, image, surface, surface_x, fold):
        if surface * self.mm < 0.01:
            return
        u = (self.cols_mm - surface_x) / self.dent_half_width_mm
        inside = np.flatnonzero(np.abs(u) < 1)
        if len(inside) == 0:
            return
        c0, c1 = int(inside[0]), int(inside[-1]) + 1
        u = u[c0:c1]
        dent = surface * self.mm * (1 + _scalar_map(math.cos, np.pi * u)) / 2
        self._draw_columns(image, np.minimum(dent, self.h - 2).astype(np.float32), c0, c1)


class _SpongeScene(_BlockScene):
    width_mm, height_mm, dent_half_width_mm = 36.0, 18.0, 10.0

    def _texture(self, rng):
        h, w = self.h, self.w
        tex = np.empty((3, h, w), np.float32)
        tex[:] = np.array([60, 195, 235], np.float32)[:, None, None]
        tex += rng.normal(0, 6, size=(h, w)).astype(np.float32)
        for _ in range(int(h * w / 5)):
            x, y = rng.uniform(0, w), rng.uniform(0, h)
            r = rng.uniform(0.25, 0.7) * self.mm
            shade = float(rng.uniform(0.45, 0.8))
            color = (60 * shade, 195 * shade, 235 * shade)
            raster.circle(tex, (x, y), math.sqrt(r * r + _PORE_AREA), color, antialias=False)
        tex[:, :, :2] *= 0.75
        tex[:, :, -2:] *= 0.75
        tex[:, -1:] *= 0.7
        alpha = np.ones((1, h, w), np.float32)
        return np.concatenate([np.clip(tex, 0, 255), alpha], axis=0)


class _TubeScene(_BlockScene):
    width_mm, height_mm, dent_half_width_mm = 46.0, 14.0, 5.5

    def _texture(self, rng):
        h, w = self.h, self.w
        y = (np.arange(h, dtype=np.float32) + 0.5) / h
        shade = (
            0.45
            + 0.55 * _power(_scalar_map(math.sin, np.pi * y), 0.7)
            + 0.35 * _scalar_map(math.exp, -(((y - 0.28) / 0.08) ** 2))
        )
        tex = np.array([165, 140, 45], np.float32)[:, None, None] * shade[None, :, None]
        tex = np.broadcast_to(tex, (3, h, w)).copy()
        tex += rng.normal(0, 2.0, size=w).astype(np.float32)  # one value per column
        alpha = np.zeros((h, w), np.float32)
        radius = h / 2
        # The pixels x in radius..w - 1 - radius of every row, and the two round ends, hard-
        # edged: the mask version 2 drew (its float discs reached half a pixel further).
        x0, x1 = radius - 0.5, w - 0.5 - radius
        raster.convex_polygon(alpha, [(x0, -0.5), (x1, -0.5), (x1, h - 0.5), (x0, h - 0.5)], 1.0)
        for cx in (radius - 0.5, w - radius - 0.5):
            raster.circle(alpha, (cx, radius - 0.5), radius + 0.5, 1.0, antialias=False)
        return np.concatenate([np.clip(tex, 0, 255), alpha[None]], axis=0)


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
        mm, x, base = self.mm, self.center_x, self.table_y
        height = (self.height_mm - surface) * mm
        top_y = base - height
        crease_y = base - self.crease_at * height
        crease_half = (self.rim_mm + (self.top_mm - self.rim_mm) * self.crease_at) / 2 * mm
        bulge = fold * (self.law.fold + 0.4 * max(0.0, surface - self.law.buckle_deflection)) * mm
        rim, top = self.rim_mm / 2 * mm, self.top_mm / 2 * mm
        left = [(x - rim, base), (x - crease_half - bulge, crease_y), (x - top, top_y)]
        right = [(x + top, top_y), (x + crease_half + bulge, crease_y), (x + rim, base)]
        outline = left + right
        # The outline's line is drawn from the cup's own signed distance (|d| less half its
        # width: mitred corners), computed once for the fill and the line.
        cup = raster.convex_polygon_field(image, outline, _AA_REACH)
        if cup is not None:
            raster.blend(image, cup[0], cup[1] - _AA_REACH, (222, 228, 232))
        lower = [left[0], left[1], right[1], right[2]]
        dim = 1.0 - 0.25 * fold
        raster.convex_polygon(image, lower, (200 * dim, 208 * dim, 214 * dim), _AA_REACH)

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
        raster.convex_polygon(image, band, self.band, _AA_REACH)
        if cup is not None:
            raster.blend(image, cup[0], np.abs(cup[1]) - _line_width(1) / 2, (120, 125, 130))
        if fold > 0.02:
            c = 200 - 110 * fold
            crease = ((left[1][0], crease_y), (right[1][0], crease_y))
            raster.line(image, *crease, _line_width(1), (c, c, c))


class _StaplerScene(_Scene):
    """A stapler: the top arm rotates about its hinge as the probe pushes it down."""

    arm_mm, thickness_mm, rest_deg, contact_mm = 50.0, 7.0, 6.0, 34.0

    def __init__(self, spec: SynthSpec, index: int):
        super().__init__(spec, index)
        mm = self.mm
        self.hinge = (self.center_x - 23 * mm, self.table_y - 9 * mm)
        self.rest = math.radians(self.rest_deg)
        self.contact = self._arm_point(self.contact_mm, self.thickness_mm - 1, self.rest)
        base = [
            (self.center_x - 26 * mm, self.table_y),
            (self.center_x - 26 * mm, self.table_y - 6 * mm),
            (self.center_x + 26 * mm, self.table_y - 6 * mm),
            (self.center_x + 26 * mm, self.table_y),
        ]
        raster.convex_polygon(self.background, base, (55, 55, 60), _AA_REACH)
        raster.circle(self.background, self.hinge, 2.2 * mm + _AA_REACH, (90, 90, 95))

    def _arm_point(self, u: float, w: float, phi: float) -> tuple[float, float]:
        """Point `u` mm along the arm and `w` mm above its axis, arm raised by `phi`."""
        mm, (hx, hy) = self.mm, self.hinge
        return (
            hx + (u * math.cos(phi) - w * math.sin(phi)) * mm,
            hy + (-u * math.sin(phi) - w * math.cos(phi)) * mm,
        )

    def draw_object(self, image, surface, surface_x, fold):
        mm = self.mm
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
        raster.polyline(image, zig, False, _line_width(1), (170, 175, 180))
        arm = [
            self._arm_point(-3, -1, phi),
            self._arm_point(-3, self.thickness_mm - 1, phi),
            self._arm_point(self.arm_mm, self.thickness_mm - 1, phi),
            self._arm_point(self.arm_mm, -1, phi),
        ]
        raster.convex_polygon(image, arm, (40, 40, 165), _AA_REACH)
        cap = [
            self._arm_point(-3, self.thickness_mm - 1, phi),
            self._arm_point(-3, self.thickness_mm - 2.5, phi),
            self._arm_point(self.arm_mm, self.thickness_mm - 2.5, phi),
            self._arm_point(self.arm_mm, self.thickness_mm - 1, phi),
        ]
        raster.convex_polygon(image, cap, (175, 175, 180), _AA_REACH)
        raster.circle(image, self.hinge, 1.0 * mm + _AA_REACH, (30, 30, 30))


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
    """Yield the uint8 BGR frames (size, size, 3) of one group of condition `index` (sensor
    noise included).

    The sensor noise is drawn from a bank of noise images, each frame taking a random image
    and a random 2-D shift of it: as random as fresh noise to any model, at a fraction of the
    cost of drawing 3 * size^2 normals per frame.
    """
    scene = _scene(spec, index)
    rng = np.random.default_rng([spec.seed, index, 2, group])
    size = spec.image_size
    n_frames = len(motion.tip)
    noise = np.round(rng.standard_normal((8, size, size, 3)) * scene.noise_sigma)
    noise = np.clip(noise, -255, 255).astype(np.float32).transpose(0, 3, 1, 2)  # as planes
    noise = np.tile(noise, (1, 1, 2, 2))
    picks = rng.integers(0, [len(noise), size, size], size=(n_frames, 3))
    flicker = 1.0 + rng.normal(0.0, spec.flicker, size=n_frames)
    frame = np.empty((size, size, 3), np.uint8)
    for i in range(n_frames):
        image = scene.background.copy()
        scene.draw_object(
            image, float(motion.surface[i]), float(motion.surface_x[i]), float(motion.fold[i])
        )
        scene.draw_rod(image, float(motion.tip[i]))
        # Saturating uint8 arithmetic in float32 (whole numbers below 2**24, so exact but for
        # the one rounding of the product): the lit frame rounded half to even and held to
        # 255, then the signed noise added and held to 0..255.
        lit = image.astype(np.float32)
        lit *= scene.gain_map
        lit *= np.float32(float(flicker[i]) / 255.0)
        np.minimum(np.rint(lit, out=lit), np.float32(255.0), out=lit)
        k, dy, dx = picks[i]
        lit += noise[k, :, dy : dy + size, dx : dx + size]
        np.clip(lit, np.float32(0.0), np.float32(255.0), out=lit)
        for channel in range(3):  # planes to the interleaved layout of a BGR image
            frame[:, :, channel] = lit[channel]
        yield frame.copy()
