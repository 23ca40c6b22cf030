"""Procedural object assets as Gaussians: vehicles, trees, poles, cones, barriers, bins.

Every asset is built in its own box frame (origin at the centre of the footprint on the
ground, x forward, y left, z up; see `gsdrive_sim.core.scene`) and returned as a
`GaussianBuffer` with its box size. Randomness comes only from the generator passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gsdrive_sim.core.procedural.primitives import (
    OVERLAP,
    THIN_M,
    GaussianBuffer,
    blob,
    frame_quats,
    grid_1d,
    jitter_rgb,
)

VEHICLE_STYLES: tuple[str, ...] = ('sedan', 'hatchback', 'suv', 'van', 'truck', 'bus')
VEHICLE_CATEGORY = {
    'sedan': 'car',
    'hatchback': 'car',
    'suv': 'car',
    'van': 'car',
    'truck': 'truck',
    'bus': 'bus',
}
# Everyday car paint and how common it is.
BODY_COLOURS: tuple[tuple[tuple[float, float, float], float], ...] = (
    ((0.90, 0.90, 0.88), 0.22),
    ((0.05, 0.05, 0.06), 0.17),
    ((0.62, 0.63, 0.65), 0.15),
    ((0.35, 0.36, 0.38), 0.14),
    ((0.10, 0.20, 0.45), 0.09),
    ((0.60, 0.06, 0.05), 0.09),
    ((0.10, 0.24, 0.16), 0.04),
    ((0.68, 0.60, 0.46), 0.04),
    ((0.85, 0.68, 0.08), 0.02),
    ((0.85, 0.38, 0.08), 0.04),
)
GLASS = np.array([0.09, 0.12, 0.16])
TYRE = np.array([0.04, 0.04, 0.045])
RIM = np.array([0.55, 0.56, 0.58])
_Q_XZ = np.array([math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0])  # frame x -> x, y -> z


@dataclass(frozen=True)
class Asset:
    """Gaussians of one object in its box frame and the box size (l, w, h) [m]."""

    buffer: GaussianBuffer
    size: tuple[float, float, float]
    category: str


def pick_body_colour(rng: np.random.Generator) -> np.ndarray:
    cols = np.array([c for c, _ in BODY_COLOURS])
    p = np.array([w for _, w in BODY_COLOURS])
    return cols[rng.choice(len(cols), p=p / p.sum())]


def _add_quad(
    buf: GaussianBuffer,
    rng: np.random.Generator,
    corners: np.ndarray,
    step: float,
    colour_fn,
    opacity: float = 0.97,
) -> None:
    """Tile a (possibly trapezoidal) planar quad; corners [4, 3] = p00, p10, p01, p11.

    colour_fn(a, b) -> rgb [n, 3] with (a, b) in [0, 1]^2 (a along p00->p10, b along
    p00->p01).
    """
    p00, p10, p01, p11 = corners
    len_u = max(np.linalg.norm(p10 - p00), np.linalg.norm(p11 - p01))
    len_v = max(np.linalg.norm(p01 - p00), np.linalg.norm(p11 - p10))
    a = grid_1d(0.0, 1.0, step / max(len_u, 1e-6))
    b = grid_1d(0.0, 1.0, step / max(len_v, 1e-6))
    A, B = np.meshgrid(a, b, indexing='ij')
    A, B = A.reshape(-1, 1), B.reshape(-1, 1)
    bottom = p00 + A * (p10 - p00)
    top = p01 + A * (p11 - p01)
    means = bottom + B * (top - bottom)
    # One frame per quad (its centre's), exact for rectangles and close for trapezoids.
    du = 0.5 * ((p10 - p00) + (p11 - p01))
    dv = 0.5 * ((p01 - p00) + (p11 - p10))
    su = OVERLAP * len_u / len(a)
    sv = OVERLAP * len_v / len(b)
    rgb = jitter_rgb(rng, colour_fn(A[:, 0], B[:, 0]), 0.03)
    buf.add(
        means,
        np.broadcast_to([su, sv, THIN_M], (len(A), 3)),
        frame_quats(du[None], dv[None])[0],
        opacity,
        rgb,
    )


def _box_quads(
    x0: float, x1: float, y0: float, y1: float, z0: float, z1: float, faces: str
) -> dict[str, np.ndarray]:
    """Corner sets (p00, p10, p01, p11) of box faces; a runs along x (or y), b along z (or y).

    Faces: 'F' front x1, 'B' back x0, 'L' left y1, 'R' right y0, 'T' top z1.
    """
    P = {
        'F': [(x1, y0, z0), (x1, y1, z0), (x1, y0, z1), (x1, y1, z1)],
        'B': [(x0, y1, z0), (x0, y0, z0), (x0, y1, z1), (x0, y0, z1)],
        'L': [(x0, y1, z0), (x1, y1, z0), (x0, y1, z1), (x1, y1, z1)],
        'R': [(x1, y0, z0), (x0, y0, z0), (x1, y0, z1), (x0, y0, z1)],
        'T': [(x0, y0, z1), (x1, y0, z1), (x0, y1, z1), (x1, y1, z1)],
    }
    return {f: np.array(P[f], dtype=np.float64) for f in faces}


def _wheel(
    buf: GaussianBuffer, x: float, y_out: float, side: float, r: float, width: float, step: float
) -> None:
    """A wheel at (x, r) whose outer face is at y_out (side +1 left, -1 right)."""
    g = grid_1d(-r, r, max(step * 0.8, r / 5))
    X, Z = np.meshgrid(g, g, indexing='ij')
    X, Z = X.reshape(-1), Z.reshape(-1)
    rho = np.sqrt(X * X + Z * Z)
    keep = rho <= r
    X, Z, rho = X[keep], Z[keep], rho[keep]
    rgb = np.where((rho < 0.6 * r)[:, None], RIM, TYRE)
    rgb = np.where((rho < 0.18 * r)[:, None], RIM * 0.5, rgb)
    cell = 2 * r / len(g)
    means = np.stack([x + X, np.full_like(X, y_out), r + Z], 1)
    buf.add(means, [OVERLAP * cell, OVERLAP * cell, THIN_M], _Q_XZ, 0.98, rgb)
    n = max(10, int(2 * math.pi * r / max(step, 0.08)))
    th = np.arange(n) * 2 * math.pi / n
    means = np.stack(
        [x + r * np.cos(th), np.full(n, y_out - side * 0.5 * width), r + r * np.sin(th)], 1
    )
    tang = np.stack([-np.sin(th), np.zeros(n), np.cos(th)], 1)
    buf.add(
        means,
        [OVERLAP * 2 * math.pi * r / n, 0.45 * width, THIN_M],
        frame_quats(tang, np.broadcast_to([0.0, 1.0, 0.0], tang.shape)),
        0.98,
        TYRE,
    )


def _vehicle_shape(
    rng: np.random.Generator,
    style: str | None,
) -> tuple[str, float, float, float, float, float, tuple[float, ...]]:
    """The first draws of `vehicle_asset`: style, size (L, W, H), body heights, cabin."""
    if style is None:
        style = str(rng.choice(VEHICLE_STYLES, p=[0.36, 0.2, 0.24, 0.1, 0.05, 0.05]))
    if style not in VEHICLE_STYLES:
        raise ValueError(f'unknown vehicle style {style!r}; choose one of {VEHICLE_STYLES}')
    u = rng.uniform
    if style == 'sedan':
        L, W, H, c, zb = u(4.4, 4.9), u(1.76, 1.88), u(1.40, 1.50), 0.20, u(0.86, 0.94)
        cab = (-L / 2 + u(0.85, 1.05), L / 2 - u(1.2, 1.4), 0.55, 0.75)
    elif style == 'hatchback':
        L, W, H, c, zb = u(3.9, 4.3), u(1.70, 1.80), u(1.45, 1.55), 0.19, u(0.88, 0.95)
        cab = (-L / 2 + 0.12, L / 2 - u(1.0, 1.15), 0.3, 0.7)
    elif style == 'suv':
        L, W, H, c, zb = u(4.5, 4.9), u(1.86, 1.98), u(1.65, 1.80), 0.26, u(1.0, 1.08)
        cab = (-L / 2 + 0.15, L / 2 - u(1.0, 1.15), 0.22, 0.6)
    elif style == 'van':
        L, W, H, c, zb = u(4.9, 5.4), u(1.95, 2.05), u(1.95, 2.20), 0.22, u(1.0, 1.08)
        cab = (-L / 2 + 0.02, L / 2 - 0.75, 0.03, 0.75)
    elif style == 'truck':
        L, W, H, c, zb = u(6.5, 8.0), u(2.3, 2.5), u(3.0, 3.4), 0.45, 1.45
        cab = (L / 2 - 2.2, L / 2 - 0.08, 0.0, 0.25)
    else:
        L, W, H, c, zb = u(10.5, 12.0), 2.5, u(3.0, 3.2), 0.32, 1.05
        cab = (-L / 2 + 0.05, L / 2 - 0.05, 0.02, 0.12)
    return style, L, W, H, c, zb, cab


def vehicle_asset(
    rng: np.random.Generator, style: str | None = None, n_gaussians: int = 1200
) -> Asset:
    """A vehicle in its box frame: body paint, glass, lights, plates, wheels, shadow.

    Args:
        rng: Randomness (size, paint, details).
        style: One of VEHICLE_STYLES (default: drawn, cars most often).
        n_gaussians: About how many Gaussians to spend.

    Returns:
        The asset; its category is 'car', 'truck' or 'bus'.
    """
    style, L, W, H, c, zb, cab = _vehicle_shape(rng, style)
    u = rng.uniform
    paint = pick_body_colour(rng)
    if style == 'bus':
        paint = np.array(
            [(0.85, 0.1, 0.08), (0.92, 0.92, 0.9), (0.1, 0.3, 0.6), (0.9, 0.7, 0.1)][
                int(rng.integers(4))
            ]
        )
    x_cr, x_cf, slope_r, slope_f = cab
    x_rr, x_rf = x_cr + slope_r, x_cf - slope_f
    hw, hw_top = W / 2, W / 2 - (0.18 if H < 1.9 else 0.06)
    r_wheel = 0.5 if style in ('truck', 'bus') else u(0.30, 0.36)
    x_front_axle = L / 2 - (0.85 if style != 'bus' else 2.6)
    x_rear_axle = -L / 2 + (0.95 if style not in ('truck', 'bus') else 2.4)
    area = (
        2 * L * (zb - c)
        + 2 * W * (zb - c)
        + L * W
        + 2 * (x_cf - x_cr) * (H - zb)
        + W * (H - zb) * 2
    )
    step = float(np.clip(math.sqrt(area / max(n_gaussians * 0.85, 50)), 0.05, 0.6))
    dark = paint * 0.35 + 0.02

    buf = GaussianBuffer()

    def body_side(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        x = -L / 2 + a * L
        z = c + b * (zb - c)
        col = np.broadcast_to(paint, (len(a), 3)).copy()
        for xa in (x_front_axle, x_rear_axle):
            arch = np.hypot(x - xa, z - r_wheel) < r_wheel + 0.09
            col[arch] = (0.03, 0.03, 0.03)
        col[z < c + 0.08] = dark
        return col

    def front(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        y = -hw + a * W
        z = c + b * (zb - c)
        col = np.broadcast_to(paint, (len(a), 3)).copy()
        lamp = (
            (np.abs(y) > hw - 0.45) & (np.abs(y) < hw - 0.07) & (z > zb - 0.24) & (z < zb - 0.05)
        )
        grille = (np.abs(y) < 0.45) & (z > c + 0.18) & (z < zb - 0.1)
        plate = (np.abs(y) < 0.26) & (z > c + 0.06) & (z < c + 0.18)
        col[grille] = (0.06, 0.06, 0.07)
        col[lamp] = (0.95, 0.95, 0.88)
        col[plate] = (0.92, 0.92, 0.9)
        col[z < c + 0.05] = dark
        return col

    def back(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        y = hw - a * W
        z = c + b * (zb - c)
        col = np.broadcast_to(paint, (len(a), 3)).copy()
        lamp = (
            (np.abs(y) > hw - 0.42) & (np.abs(y) < hw - 0.05) & (z > zb - 0.22) & (z < zb - 0.04)
        )
        plate = (np.abs(y) < 0.26) & (z > c + 0.12) & (z < c + 0.26)
        col[lamp] = (0.78, 0.04, 0.04)
        col[plate] = (0.92, 0.92, 0.9)
        col[z < c + 0.05] = dark
        return col

    def plain(colour: np.ndarray):
        return lambda a, b: np.broadcast_to(colour, (len(a), 3)).copy()

    quads = _box_quads(-L / 2, L / 2, -hw, hw, c, zb, 'FBLRT')
    _add_quad(buf, rng, quads['L'], step, body_side)
    _add_quad(buf, rng, quads['R'], step, lambda a, b: body_side(1 - a, b))
    _add_quad(buf, rng, quads['F'], step, front)
    _add_quad(buf, rng, quads['B'], step, back)
    hood = np.array([(x_cf, -hw, zb), (L / 2, -hw, zb), (x_cf, hw, zb), (L / 2, hw, zb)])
    deck = np.array([(-L / 2, -hw, zb), (x_cr, -hw, zb), (-L / 2, hw, zb), (x_cr, hw, zb)])
    for q in (hood, deck):
        if q[1, 0] - q[0, 0] > 0.05:
            _add_quad(buf, rng, q, step, plain(paint))
    if style == 'truck':
        cargo = _box_quads(-L / 2, x_cr - 0.1, -hw, hw, c + 0.35, H, 'FBLRT')
        cargo_col = np.array([0.88, 0.88, 0.86]) if rng.random() < 0.6 else paint
        for f in 'BLRTF':
            _add_quad(buf, rng, cargo[f], step, plain(cargo_col))
        H_cab = H - 0.35
    else:
        H_cab = H
    # Greenhouse: a trapezoid prism from the belt line to the roof.
    bl, br = (x_cr, zb), (x_cf, zb)
    tl, tr = (x_rr, H_cab), (x_rf, H_cab)

    def side_glass(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        col = np.broadcast_to(paint, (len(a), 3)).copy()
        glass = (a > 0.05) & (a < 0.95) & (b > 0.1) & (b < 0.9)
        if style in ('sedan', 'hatchback', 'suv'):
            glass &= np.abs(a - 0.52) > 0.035
        elif style == 'van':
            glass &= a > 0.72
        elif style == 'bus':
            glass &= (b < 0.78) & (np.abs(((a * L) % 1.5) - 0.75) < 0.68)
        elif style == 'truck':
            glass &= (a > 0.35) & (b > 0.3)
        shade = GLASS + 0.18 * b[:, None] * np.array([0.8, 0.9, 1.0])
        col[glass] = shade[glass]
        return col

    for side in (1.0, -1.0):
        y_b, y_t = side * (hw - 0.04), side * hw_top
        q = np.array(
            [(bl[0], y_b, bl[1]), (br[0], y_b, br[1]), (tl[0], y_t, tl[1]), (tr[0], y_t, tr[1])]
        )
        _add_quad(buf, rng, q, step, side_glass)

    def windscreen(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        col = GLASS + 0.2 * b[:, None] * np.array([0.8, 0.9, 1.0])
        frame = (a < 0.04) | (a > 0.96) | (b > 0.93)
        col[frame] = paint
        return col

    ws = np.array(
        [
            (x_cf, -(hw - 0.04), zb),
            (x_cf, hw - 0.04, zb),
            (x_rf, -hw_top, H_cab),
            (x_rf, hw_top, H_cab),
        ]
    )
    _add_quad(buf, rng, ws, step, windscreen)
    rw = np.array(
        [
            (x_cr, hw - 0.04, zb),
            (x_cr, -(hw - 0.04), zb),
            (x_rr, hw_top, H_cab),
            (x_rr, -hw_top, H_cab),
        ]
    )
    rear_fn = windscreen if style in ('sedan', 'hatchback', 'suv', 'bus') else plain(paint)
    _add_quad(buf, rng, rw, step, rear_fn)
    roof = np.array(
        [
            (x_rr, -hw_top, H_cab),
            (x_rf, -hw_top, H_cab),
            (x_rr, hw_top, H_cab),
            (x_rf, hw_top, H_cab),
        ]
    )
    _add_quad(buf, rng, roof, step, plain(paint))
    for xa in (x_front_axle, x_rear_axle):
        for side in (1.0, -1.0):
            _wheel(
                buf, xa, side * (hw + 0.01), side, r_wheel, 0.22 if r_wheel < 0.4 else 0.3, step
            )
    # Contact shadow under the body.
    xs = grid_1d(-L / 2, L / 2, max(L / 4, 1.0))
    buf.add(
        np.stack([xs, np.zeros_like(xs), np.full_like(xs, 0.015)], 1),
        [0.5 * L / len(xs), 0.42 * W, 0.005],
        [1.0, 0.0, 0.0, 0.0],
        0.6,
        (0.02, 0.02, 0.02),
    )
    return Asset(buf, (L, W, H), VEHICLE_CATEGORY[style])


# --- street furniture and vegetation ---------------------------------------------------------


def _column(
    buf: GaussianBuffer,
    x: float,
    y: float,
    z0: float,
    z1: float,
    radius: float,
    rgb: np.ndarray | tuple,
    seg_m: float = 0.35,
) -> None:
    """A vertical cylinder as a stack of elongated Gaussians."""
    z = grid_1d(z0, z1, seg_m)
    n = len(z)
    seg = (z1 - z0) / n
    buf.add(
        np.stack([np.full(n, x), np.full(n, y), z], 1),
        [radius * 0.8, radius * 0.8, OVERLAP * seg * 1.1],
        [1.0, 0.0, 0.0, 0.0],
        0.98,
        rgb,
    )


def tree_asset(rng: np.random.Generator, n_gaussians: int = 250) -> Asset:
    """A street tree: trunk plus a round or conical canopy of greens."""
    trunk_h = rng.uniform(2.6, 3.8)
    conifer = rng.random() < 0.2
    r = rng.uniform(1.3, 2.2) * (0.75 if conifer else 1.0)
    crown_h = r * (2.6 if conifer else rng.uniform(1.3, 1.8))
    buf = GaussianBuffer()
    _column(
        buf,
        0.0,
        0.0,
        0.0,
        trunk_h + 0.4 * crown_h,
        rng.uniform(0.1, 0.16),
        np.array([0.24, 0.18, 0.12]) * rng.uniform(0.8, 1.2),
    )
    n = max(20, n_gaussians - 8)
    base = np.array([rng.uniform(0.12, 0.25), rng.uniform(0.30, 0.42), rng.uniform(0.08, 0.16)])
    if conifer:
        base = base * np.array([0.7, 0.8, 0.9])
        t = rng.uniform(0.0, 1.0, n)
        rad = r * (1 - t) + 0.1
        th = rng.uniform(0, 2 * math.pi, n)
        rr = rad * np.sqrt(rng.uniform(0.5, 1.0, n))
        means = np.stack([rr * np.cos(th), rr * np.sin(th), trunk_h * 0.6 + t * crown_h], 1)
        size = 0.9 * math.sqrt(2 * math.pi * r * crown_h * 0.5 / n)
        scales = size * rng.uniform(0.7, 1.3, (n, 3))
        q = rng.standard_normal((n, 4))
        quats = q / np.linalg.norm(q, axis=1, keepdims=True)
        light = t
    else:
        centre = np.array([0.0, 0.0, trunk_h + 0.5 * crown_h])
        radii = np.array([r, r, 0.5 * crown_h])
        surface = 4 * math.pi * (r * r * 0.5 * crown_h) ** (2 / 3)
        size = 0.85 * math.sqrt(surface / n)
        means, scales, quats = blob(rng, centre, radii, n, size)
        light = (means[:, 2] - trunk_h) / crown_h
    rgb = base * (0.7 + 0.5 * np.clip(light, 0, 1))[:, None]
    rgb = jitter_rgb(rng, rgb, 0.15)
    buf.add(means, scales, quats, rng.uniform(0.85, 0.99, n), rgb)
    return Asset(buf, (2 * r, 2 * r, trunk_h + crown_h), 'tree')


def lamp_asset(rng: np.random.Generator, arm_m: float = 1.6) -> Asset:
    """A street lamp: a grey pole, an arm towards +x and a lamp head."""
    h = rng.uniform(6.5, 8.5)
    grey = np.array([0.32, 0.33, 0.35]) * rng.uniform(0.8, 1.3)
    buf = GaussianBuffer()
    _column(buf, 0.0, 0.0, 0.0, h, 0.08, grey, seg_m=0.5)
    xs = grid_1d(0.0, arm_m, 0.3)
    buf.add(
        np.stack([xs, np.zeros_like(xs), np.full_like(xs, h)], 1),
        [OVERLAP * arm_m / len(xs) * 1.1, 0.05, 0.05],
        [1.0, 0, 0, 0],
        0.98,
        grey,
    )
    buf.add([[arm_m, 0.0, h - 0.08]], [0.35, 0.16, 0.07], [1.0, 0, 0, 0], 0.98, (0.85, 0.85, 0.8))
    return Asset(buf, (arm_m + 0.4, 0.4, h), 'pole')


def traffic_light_asset(rng: np.random.Generator) -> Asset:
    """A traffic light facing +x: pole and a dark head with one lit lamp."""
    buf = GaussianBuffer()
    _column(buf, 0.0, 0.0, 0.0, 3.2, 0.07, (0.2, 0.2, 0.21), seg_m=0.5)
    head = np.array([[0.0, 0.0, 3.6]])
    buf.add(head, [0.16, 0.16, 0.45], [1.0, 0, 0, 0], 0.99, (0.05, 0.05, 0.06))
    lit = int(rng.integers(3))
    for k, (z, col) in enumerate(
        ((3.9, (0.9, 0.1, 0.05)), (3.6, (0.95, 0.65, 0.05)), (3.3, (0.1, 0.85, 0.3)))
    ):
        rgb = np.array(col) * (1.0 if k == lit else 0.25)
        buf.add([[0.17, 0.0, z]], [0.01, 0.09, 0.09], [1.0, 0, 0, 0], 0.99, rgb)
    return Asset(buf, (0.4, 0.4, 4.1), 'pole')


def sign_asset(rng: np.random.Generator) -> Asset:
    """A road sign facing +x on a thin pole."""
    buf = GaussianBuffer()
    _column(buf, 0.0, 0.0, 0.0, 2.3, 0.04, (0.55, 0.56, 0.58), seg_m=0.4)
    kind = int(rng.integers(3))
    th = np.linspace(0, 2 * math.pi, 10, endpoint=False)
    if kind == 0:  # red ring, white centre
        ring = np.stack([np.full(10, 0.03), 0.26 * np.cos(th), 2.6 + 0.26 * np.sin(th)], 1)
        buf.add(ring, [0.01, 0.09, 0.09], [1.0, 0, 0, 0], 0.99, (0.8, 0.06, 0.05))
        buf.add([[0.04, 0.0, 2.6]], [0.01, 0.16, 0.16], [1.0, 0, 0, 0], 0.99, (0.93, 0.93, 0.93))
    else:  # blue disc or square
        col = (0.08, 0.25, 0.65)
        buf.add(
            [[0.03, -0.12, 2.48], [0.03, 0.12, 2.48], [0.03, -0.12, 2.72], [0.03, 0.12, 2.72]],
            [0.01, 0.14, 0.14],
            [1.0, 0, 0, 0],
            0.99,
            col,
        )
        buf.add([[0.04, 0.0, 2.6]], [0.01, 0.05, 0.1], [1.0, 0, 0, 0], 0.99, (0.9, 0.9, 0.9))
    return Asset(buf, (0.2, 0.6, 2.9), 'pole')


def _cone_height(rng: np.random.Generator) -> float:
    return rng.uniform(0.5, 0.75)


def _barrier_dims(rng: np.random.Generator) -> tuple[bool, float, float, float]:
    """(striped panel?, L, W, H): the first draws of `barrier_asset`."""
    if rng.random() < 0.5:
        return True, rng.uniform(1.4, 2.0), 0.5, 1.0
    return False, rng.uniform(2.0, 3.0), 0.6, 0.8


def _bin_dims(rng: np.random.Generator) -> tuple[float, float, float]:
    return rng.uniform(1.8, 3.0), rng.uniform(1.2, 1.6), rng.uniform(1.0, 1.4)


def cone_asset(rng: np.random.Generator) -> Asset:
    """A traffic cone (orange, white band)."""
    h = _cone_height(rng)
    buf = GaussianBuffer()
    buf.add([[0.0, 0.0, 0.02]], [0.16, 0.16, 0.015], [1.0, 0, 0, 0], 0.99, (0.55, 0.2, 0.04))
    z = grid_1d(0.04, h, 0.08)
    rad = 0.14 * (1 - z / h) + 0.025
    band = (z > 0.5 * h) & (z < 0.68 * h)
    rgb = np.where(band[:, None], [0.92, 0.92, 0.92], [0.95, 0.38, 0.04])
    buf.add(
        np.stack([np.zeros_like(z), np.zeros_like(z), z], 1),
        np.stack([rad, rad, np.full_like(z, 0.05)], 1),
        [1.0, 0, 0, 0],
        0.99,
        rgb,
    )
    return Asset(buf, (0.36, 0.36, h), 'cone')


def barrier_asset(rng: np.random.Generator, step: float = 0.15) -> Asset:
    """A road barrier: red/white striped panel on feet, or a concrete block."""
    buf = GaussianBuffer()
    panel, L, W, H = _barrier_dims(rng)
    if panel:
        for x in (-L / 2 + 0.1, L / 2 - 0.1):
            _column(buf, x, 0.0, 0.0, 0.6, 0.04, (0.3, 0.3, 0.3))
        q = np.array([(-L / 2, 0.0, 0.6), (L / 2, 0.0, 0.6), (-L / 2, 0.0, H), (L / 2, 0.0, H)])

        def stripes(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            red = ((a * L + b * 0.4) % 0.5) < 0.25
            return np.where(red[:, None], [0.85, 0.08, 0.06], [0.95, 0.95, 0.95])

        _add_quad(buf, rng, q, min(step, 0.1), stripes)
        q2 = q.copy()
        q2[[0, 1], 0], q2[[2, 3], 0] = q[[1, 0], 0], q[[3, 2], 0]
        _add_quad(buf, rng, q2, min(step, 0.1), stripes)
        return Asset(buf, (L, W, H), 'barrier')
    grey = np.array([0.72, 0.72, 0.7])
    for _f, q in _box_quads(-L / 2, L / 2, -W / 2, W / 2, 0.0, H, 'FBLRT').items():
        _add_quad(buf, rng, q, step, lambda a, b: np.broadcast_to(grey, (len(a), 3)).copy())
    return Asset(buf, (L, W, H), 'barrier')


def bin_asset(rng: np.random.Generator, step: float = 0.2) -> Asset:
    """A skip / large waste container."""
    L, W, H = _bin_dims(rng)
    col = np.array(
        [(0.15, 0.35, 0.2), (0.1, 0.2, 0.45), (0.75, 0.55, 0.1), (0.35, 0.35, 0.37)][
            int(rng.integers(4))
        ]
    )
    buf = GaussianBuffer()
    for _f, q in _box_quads(-L / 2, L / 2, -W / 2, W / 2, 0.05, H, 'FBLRT').items():
        _add_quad(buf, rng, q, step, lambda a, b, c=col: np.broadcast_to(c, (len(a), 3)).copy())
    buf.add(
        [[0.0, 0.0, 0.015]], [0.5 * L, 0.5 * W, 0.005], [1.0, 0, 0, 0], 0.5, (0.02, 0.02, 0.02)
    )
    return Asset(buf, (L, W, H), 'bin')


def asset_size(
    kind: str,
    rng: np.random.Generator,
) -> tuple[tuple[float, float, float], str]:
    """The box size (l, w, h) and category of the asset of `kind` built from `rng`, without
    building its Gaussians (the size comes from the generator's first draws).

    Args:
        kind: A vehicle style (VEHICLE_STYLES), 'cone', 'barrier' or 'bin'.
        rng: The generator the asset would be built from (it is advanced).
    """
    if kind in VEHICLE_STYLES:
        style, L, W, H = _vehicle_shape(rng, kind)[:4]
        return (L, W, H), VEHICLE_CATEGORY[style]
    if kind == 'cone':
        return (0.36, 0.36, _cone_height(rng)), 'cone'
    if kind == 'barrier':
        return _barrier_dims(rng)[1:], 'barrier'
    if kind == 'bin':
        return _bin_dims(rng), 'bin'
    raise ValueError(f'no size rule for asset kind {kind!r}')


def place(asset: Asset, x: float, y: float, yaw: float, z: float = 0.0) -> GaussianBuffer:
    """The asset's Gaussians moved to pose (x, y, z, yaw) in the world."""
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return asset.buffer.transformed(R, np.array([x, y, z]))
