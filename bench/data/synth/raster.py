"""Anti-aliased drawing, resizing and remapping in numpy, fixed by their own arithmetic.

The synthetic frames once came from OpenCV's drawing, `resize` and `remap`, whose results
change between OpenCV releases (docs/architecture.md "Synthetic data"). Everything here is
numpy elementwise arithmetic (+, -, *, /, sqrt, floor, rint, min, max, comparisons,
indexing), each IEEE-exact, evaluated in a fixed order: the same bytes for every numpy
version and CPU. No matmul, dot or einsum (their summation order depends on the SIMD width)
and no array transcendental (numpy's AVX-512 kernels round them differently); weights and
geometry that need one come from Python's `math` on scalars.

Images are channel planes, (C, H, W), or one plane (H, W), C-contiguous: the layout in which
numpy indexes and masks pixels fast (a trailing axis of 3 channels is its slow path).
Coordinates are OpenCV's: pixel (row i, column j) has its centre at x = j, y = i. A shape
covers a pixel by `coverage(d) = clip(0.5 - d, 0, 1)`, with `d` the signed distance in pixels
from the pixel's centre to the shape's outline (negative inside): 1 from half a pixel inside
on, 1/2 with the centre on the outline, 0 from half a pixel outside on. Only the pixels near
a shape are computed, and its colour is laid on as `image + (colour - image) * a` in float64,
rounded half to even on an integer image: a pixel that a shape does not reach is left as it
was, one that it covers whole takes the colour.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Point = tuple[float, float]
Box = tuple[int, int, int, int]  # rows y0:y1, columns x0:x1

CUBIC_A = -0.75  # OpenCV's INTER_CUBIC kernel parameter

_COORDS = np.arange(1 << 14, dtype=np.float64)  # pixel centres, sliced by _grid


# --- where a shape can reach, and how its colour is laid on ------------------------------


def _planes(image: np.ndarray) -> np.ndarray:
    """`image` as (C, H, W), a view."""
    if image.ndim not in (2, 3):
        raise ValueError(f"an image is (C, H, W) or (H, W), got shape {image.shape}")
    return image if image.ndim == 3 else image[None]


def _span(lo: float, hi: float, n: int) -> tuple[int, int]:
    """Pixel indices a:b whose centres lie less than half a pixel from [lo, hi], in 0..n."""
    return max(0, math.floor(lo - 0.5)), min(n, math.floor(hi + 0.5) + 1)


def _box(image: np.ndarray, xs: Sequence[float], ys: Sequence[float], pad: float) -> Box | None:
    """The box of pixels that a shape within `pad` of the points (xs, ys) can cover."""
    x0, x1 = _span(min(xs) - pad, max(xs) + pad, image.shape[-1])
    y0, y1 = _span(min(ys) - pad, max(ys) + pad, image.shape[-2])
    return (y0, y1, x0, x1) if x0 < x1 and y0 < y1 else None


def _grid(box: Box) -> tuple[np.ndarray, np.ndarray]:
    """The pixel centres of `box`: x as a row (1, W), y as a column (H, 1)."""
    y0, y1, x0, x1 = box
    return _COORDS[None, x0:x1], _COORDS[y0:y1, None]


def coverage(distance: np.ndarray) -> np.ndarray:
    """How much of a pixel a shape covers, from the signed distance of its centre (pixels)."""
    return np.minimum(np.maximum(0.5 - distance, 0.0), 1.0)


def _colour(planes: np.ndarray, colour) -> np.ndarray:
    values = np.asarray(colour, dtype=np.float64).reshape(-1)
    if len(values) != len(planes):
        raise ValueError(f"colour {colour!r}: expected {len(planes)} values, one per channel")
    return values


def _integer(image: np.ndarray) -> bool:
    return image.dtype.kind in "iu"


def blend(
    image: np.ndarray, box: Box, distance: np.ndarray, colour, antialias: bool = True
) -> None:
    """Lay `colour` on `image[..., box]` in place, by the coverage of the signed `distance`
    (without `antialias`: whole, on the pixels whose centre is inside or on the outline).
    The pixels covered whole take the colour (rounded half to even on an integer image), the
    pixels covered in part are mixed (`blend_pixels`), the others are not touched."""
    planes = _planes(image)
    values = _colour(planes, colour)
    y0, y1, x0, x1 = box
    whole = distance <= (-0.5 if antialias else 0.0)
    fill = np.rint(values) if _integer(image) else values
    np.copyto(planes[:, y0:y1, x0:x1], fill.astype(image.dtype)[:, None, None], where=whole)
    if not antialias:
        return
    part = np.flatnonzero((distance < 0.5) ^ whole)  # whole is within distance < 0.5
    if len(part):
        _, height, width = planes.shape
        box_width = x1 - x0
        pixel = (y0 * width + x0) + part + (part // box_width) * (width - box_width)
        index = pixel + (np.arange(len(planes)) * (height * width))[:, None]
        blend_at(image, index, [(distance.reshape(-1)[part], values)])


def pixel_index(image: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """The indices (C, N) of the values of the pixels (rows, cols) in `image` flattened."""
    planes = _planes(image)
    channels, height, width = planes.shape
    return (rows * width + cols) + (np.arange(channels) * (height * width))[:, None]


def blend_pixels(
    image: np.ndarray, rows: np.ndarray, cols: np.ndarray, layers: Sequence[tuple]
) -> None:
    """Lay each (distance, colour) of `layers` in turn on the distinct pixels (rows, cols) of
    `image`: every pixel becomes `pixel + (colour - pixel) * a` with `a = coverage(distance)`
    (float64, rounded half to even on an integer image), which is the pixel itself where
    a = 0 and the colour where a = 1 (exactly, for whole-number pixels and colours below
    2**44)."""
    blend_at(image, pixel_index(image, rows, cols), layers)


def blend_at(image: np.ndarray, index: np.ndarray, layers: Sequence[tuple]) -> None:
    """`blend_pixels` on the pixels whose values are at `index` (`pixel_index`)."""
    planes = _planes(image)
    if not planes.flags.c_contiguous:
        raise ValueError("raster draws on C-contiguous images only")
    flat = planes.reshape(-1)  # one index per value: the fast path of numpy's indexing
    pixels = flat[index].astype(np.float64)
    integer = _integer(image)
    for distance, colour in layers:
        change = _colour(planes, colour)[:, None] - pixels
        change *= coverage(distance)
        pixels += change
        if integer:
            np.rint(pixels, out=pixels)
    flat[index] = pixels.astype(image.dtype)


# --- signed distances ----------------------------------------------------------------------


def segments_distance(x: np.ndarray, y: np.ndarray, segments: Sequence[tuple]) -> np.ndarray:
    """Distance from the points (x, y) (broadcast together) to the nearest of the segments
    ((px, py), (qx, qy)): all segments at once along a new first axis, then the minimum."""
    if len(segments) == 1:
        return _segment_distance(x, y, *segments[0])
    p = np.array([seg[0] for seg in segments], dtype=np.float64)
    d = np.array([seg[1] for seg in segments], dtype=np.float64) - p
    length2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
    shape = (len(segments),) + (1,) * max(np.ndim(x), np.ndim(y))
    px, py, dx, dy = (v.reshape(shape) for v in (p[:, 0], p[:, 1], d[:, 0], d[:, 1]))
    inverse = np.where(length2 > 0.0, 1.0 / np.where(length2 > 0.0, length2, 1.0), 0.0)
    ux, uy = x - px, y - py
    t = np.minimum(np.maximum((ux * dx + uy * dy) * inverse.reshape(shape), 0.0), 1.0)
    ex, ey = ux - t * dx, uy - t * dy
    return np.sqrt(ex * ex + ey * ey).min(axis=0)  # a minimum: the same in any order


def _segment_distance(x: np.ndarray, y: np.ndarray, p: Point, q: Point) -> np.ndarray:
    """`segments_distance` of one segment, the same operations on scalars."""
    px, py = float(p[0]), float(p[1])
    dx, dy = float(q[0]) - px, float(q[1]) - py
    length2 = dx * dx + dy * dy
    inverse = 1.0 / length2 if length2 > 0.0 else 0.0
    ux, uy = x - px, y - py
    t = np.minimum(np.maximum((ux * dx + uy * dy) * inverse, 0.0), 1.0)
    ex, ey = ux - t * dx, uy - t * dy
    return np.sqrt(ex * ex + ey * ey)


def segment_distance(x: np.ndarray, y: np.ndarray, p: Point, q: Point) -> np.ndarray:
    """Distance from the points (x, y) (broadcast together) to the segment p-q."""
    return _segment_distance(x, y, p, q)


def convex_polygon_distance(x: np.ndarray, y: np.ndarray, points: Sequence[Point]) -> np.ndarray:
    """Signed distance to a convex polygon (either orientation): the largest signed distance
    to the lines of its edges, exact along the edges, a sharp bevel outside the corners."""
    pts = [(float(px), float(py)) for px, py in points]
    area2 = sum(a[0] * b[1] - b[0] * a[1] for a, b in zip(pts, pts[1:] + pts[:1]))
    sign = 1.0 if area2 >= 0 else -1.0
    for a, b, c in zip(pts, pts[1:] + pts[:1], pts[2:] + pts[:2]):
        turn = (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0])
        if sign * turn < -1e-9 * (1.0 + abs(area2)):
            raise ValueError(f"not a convex polygon: {points!r}")
    edges = []  # (ax, ay, nx, ny): a point of the edge and its outward normal
    for (ax, ay), (bx, by) in zip(pts, pts[1:] + pts[:1]):
        ex, ey = bx - ax, by - ay
        length = math.hypot(ex, ey)
        if length > 0.0:  # the interior is to the left of every edge of a positive area
            edges.append((ax, ay, sign * ey / length, -sign * ex / length))
    if not edges:
        raise ValueError("a polygon needs at least two distinct points")
    ax, ay, nx, ny = np.array(edges, dtype=np.float64).T.reshape(4, -1, 1, 1)
    return ((x - ax) * nx + (y - ay) * ny).max(axis=0)  # a maximum: the same in any order


# --- shapes -------------------------------------------------------------------------------


def circle(image: np.ndarray, centre: Point, radius: float, colour, antialias: bool = True) -> None:
    """A filled disc, anti-aliased unless not `antialias`."""
    cx, cy = float(centre[0]), float(centre[1])
    box = _box(image, (cx,), (cy,), radius)
    if box is None:
        return
    x, y = _grid(box)
    dx, dy = x - cx, y - cy
    blend(image, box, np.sqrt(dx * dx + dy * dy) - radius, colour, antialias)


def band_pixels(
    size: tuple[int, int], p: Point, q: Point, reach: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pixels of an image of `size` (H, W) whose centres may lie within `reach` of the
    segment p-q: distinct (rows, cols) and their centres (x, y) as floats, 1-D each.

    Not the segment's whole bounding box: along the segment's main direction, each row (or
    column) takes the run of pixels within `reach` of its line, so a long tilted line costs
    its length times its width. Which pixels are listed changes no pixel's distance."""
    (px, py), (qx, qy) = (float(p[0]), float(p[1])), (float(q[0]), float(q[1]))
    height, width = size
    steep = abs(qy - py) >= abs(qx - px)
    if not steep:  # runs along columns: swap the roles of x and y
        px, py, qx, qy, height, width = py, px, qy, qx, width, height
    r0, r1 = _span(min(py, qy) - reach, max(py, qy) + reach, height)
    lines = np.arange(max(r0, 0), max(r1, r0), dtype=np.intp)
    if qy == py:  # a point
        c0, c1 = _span(px - reach, px + reach, width)
        start = np.full(len(lines), c0, dtype=np.intp)
        run = max(0, c1 - c0)
    else:
        slope = (qx - px) / (qy - py)  # x along the line, per row
        half_run = reach * math.sqrt(1.0 + slope * slope)  # reach / |cos| along a row
        start = np.floor(px + (lines - py) * slope - half_run).astype(np.intp)
        run = math.ceil(2 * half_run) + 2
    across = (start[:, None] + np.arange(run, dtype=np.intp)).ravel()
    along = np.repeat(lines, run)
    if len(lines) and (start[0] < 0 or start[-1] < 0 or max(start[0], start[-1]) + run > width):
        inside = (across >= 0) & (across < width)
        along, across = along[inside], across[inside]
    rows, cols = (along, across) if steep else (across, along)
    return rows, cols, _COORDS[cols], _COORDS[rows]


def line(image: np.ndarray, p: Point, q: Point, thickness: float, colour) -> None:
    """An anti-aliased segment `thickness` pixels wide with round ends."""
    half = thickness / 2
    rows, cols, x, y = band_pixels(image.shape[-2:], p, q, half + 0.5)
    blend_pixels(image, rows, cols, [(segment_distance(x, y, p, q) - half, colour)])


def polyline(
    image: np.ndarray, points: Sequence[Point], closed: bool, thickness: float, colour
) -> None:
    """Anti-aliased segments through `points` (and back to the first if `closed`), laid on
    as one shape: the distance to the nearest segment, less half the thickness."""
    pts = [(float(px), float(py)) for px, py in points]
    half = thickness / 2
    box = _box(image, [p[0] for p in pts], [p[1] for p in pts], half)
    if box is None:
        return
    x, y = _grid(box)
    pairs = list(zip(pts, pts[1:] + pts[:1])) if closed else list(zip(pts, pts[1:]))
    blend(image, box, segments_distance(x, y, pairs) - half, colour)


def convex_polygon_field(
    image: np.ndarray, points: Sequence[Point], reach: float
) -> tuple[Box, np.ndarray] | None:
    """The box of pixels within `reach` of a convex polygon, and their signed distances to
    it (`convex_polygon_distance`); None if no pixel is."""
    box = _box(image, [p[0] for p in points], [p[1] for p in points], reach)
    if box is None:
        return None
    x, y = _grid(box)
    return box, convex_polygon_distance(x, y, points)


def convex_polygon(image: np.ndarray, points: Sequence[Point], colour, grow: float = 0.0) -> None:
    """A filled, anti-aliased convex polygon, its edges moved out by `grow` pixels."""
    field = convex_polygon_field(image, points, grow)
    if field is not None:
        blend(image, field[0], field[1] - grow, colour)


# --- interpolation ------------------------------------------------------------------------


def _taps(n_in: int, n_out: int, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Source indices and weights, (taps, n_out) each, of OpenCV's resize geometry: output
    index j samples the input at (j + 0.5) * n_in / n_out - 0.5, the border replicated."""
    scale = n_in / n_out
    index, weight = [], []
    for j in range(n_out):
        s = (j + 0.5) * scale - 0.5
        i = math.floor(s)
        f = s - i
        if kind == "linear":
            if i < 0:
                i, f = 0, 0.0
            elif i >= n_in - 1:
                i, f = n_in - 1, 0.0
            index.append([i, i + 1])
            weight.append([1.0 - f, f])
        elif kind == "cubic":
            a = CUBIC_A
            w0 = ((a * (f + 1) - 5 * a) * (f + 1) + 8 * a) * (f + 1) - 4 * a
            w1 = ((a + 2) * f - (a + 3)) * f * f + 1
            w2 = ((a + 2) * (1 - f) - (a + 3)) * (1 - f) * (1 - f) + 1
            index.append([i - 1, i, i + 1, i + 2])
            weight.append([w0, w1, w2, 1.0 - w0 - w1 - w2])
        else:
            raise ValueError(f"interpolation {kind!r}: expected 'linear' or 'cubic'")
    index_array = np.clip(np.array(index, dtype=np.intp), 0, n_in - 1).T
    return index_array, np.array(weight, dtype=np.float64).T


def _resize_axis(values: np.ndarray, axis: int, n_out: int, kind: str) -> np.ndarray:
    n_in = values.shape[axis]
    if n_in == n_out:  # the same geometry: every weight but one is 0
        return values
    index, weight = _taps(n_in, n_out, kind)
    shape = [1] * values.ndim
    shape[axis] = n_out
    out = None
    for k in range(len(index)):  # a weighted sum of the taps, always in this order
        term = np.take(values, index[k], axis=axis) * weight[k].reshape(shape)
        out = term if out is None else out + term
    return out


def resize(src: np.ndarray, height: int, width: int, kind: str) -> np.ndarray:
    """`src` ([C,] H, W) resized to (height, width) by separable 'linear' (2-tap) or 'cubic'
    (4-tap, a = -0.75) interpolation, horizontally first, in float64, returned in src's dtype."""
    values = np.asarray(src, dtype=np.float64)
    out = _resize_axis(_resize_axis(values, -1, width, kind), -2, height, kind)
    return out.astype(src.dtype)


def remap_bilinear(src: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    """`src` ([C,] H, W) sampled at (map_x, map_y) by bilinear interpolation, a constant 0
    outside the image (each of the four taps on its own), in float64, returned in src's
    dtype and layout: out[..., i, j] interpolates src at x = map_x[i, j], y = map_y[i, j]."""
    planes = _planes(np.asarray(src))
    h, w = planes.shape[1:]
    values = planes.astype(np.float64).reshape(len(planes), h * w)
    mx = np.asarray(map_x, dtype=np.float64)
    my = np.asarray(map_y, dtype=np.float64)
    x0, y0 = np.floor(mx), np.floor(my)
    fx, fy = mx - x0, my - y0
    x0, y0 = x0.astype(np.intp), y0.astype(np.intp)

    def tap(yi: np.ndarray, xi: np.ndarray) -> np.ndarray:
        inside = (yi >= 0) & (yi < h) & (xi >= 0) & (xi < w)
        flat = np.minimum(np.maximum(yi, 0), h - 1) * w + np.minimum(np.maximum(xi, 0), w - 1)
        return np.take(values, flat, axis=1) * inside  # 0 outside

    top = tap(y0, x0) * (1.0 - fx) + tap(y0, x0 + 1) * fx
    bottom = tap(y0 + 1, x0) * (1.0 - fx) + tap(y0 + 1, x0 + 1) * fx
    out = (top * (1.0 - fy) + bottom * fy).astype(src.dtype)
    return out if np.ndim(src) == 3 else out[0]
