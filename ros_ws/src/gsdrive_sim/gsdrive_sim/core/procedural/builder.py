"""The procedural street builder: a seed in, a Gaussian street scene with its road map out.

Two stages. `plan_street` draws every discrete decision from the seed (layout, cross-
sections, building lots, trees, poles, parked cars, obstacles, paint); `build_street` turns
the plan into Gaussians at a density found by calibrating against the Gaussian budget
(`StreetConfig.n_gaussians`, which counts the background and every actor asset). Objects
draw their details from generators seeded by (seed, kind, index), so the density never
changes what is where. Nothing touches a global RNG.

The sky is left to the renderer (`gsdrive_sim.core.render_rig` paints a gradient where the
scene leaves alpha < 1); a coarse ground apron and a ring of hazy skyline panels close the
view beyond the street.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import cv2
import numpy as np
import torch

from gsdrive_sim.core.procedural import assets as A
from gsdrive_sim.core.procedural.layout import (
    LAYOUTS,
    CrossSection,
    Layout,
    arc_length,
    curve_layout,
    junction_layout,
    offset,
    sample_at,
    straight_layout,
)
from gsdrive_sim.core.procedural.primitives import (
    OVERLAP,
    THIN_M,
    GaussianBuffer,
    frame_quats,
    grid_1d,
    horizontal_ribbon,
    jitter_rgb,
    vertical_ribbon,
    yaw_quats,
)
from gsdrive_sim.core.road_map import RoadMap, box_corners, raster_lookup
from gsdrive_sim.core.scene import ActorNode, GaussianScene

logger = logging.getLogger(__name__)

WHITE_PAINT = np.array([0.90, 0.90, 0.87])
YELLOW_PAINT = np.array([0.88, 0.70, 0.16])
FACADE_COLOURS = np.array(
    [
        (0.62, 0.30, 0.22),
        (0.55, 0.27, 0.20),
        (0.80, 0.74, 0.62),
        (0.88, 0.85, 0.78),
        (0.70, 0.70, 0.68),
        (0.85, 0.78, 0.55),
        (0.45, 0.45, 0.47),
        (0.74, 0.60, 0.50),
        (0.60, 0.66, 0.70),
        (0.92, 0.92, 0.90),
    ]
)


@dataclass(frozen=True)
class StreetConfig:
    """Procedural street options.

    Attributes:
        n_gaussians: Gaussian budget: background plus all actor assets (met within ~5% from
            ~40k up; below that the minimum detail of each object dominates).
        layout: One of LAYOUTS, or None to draw it from the seed.
        length_m: Road length (straight, curve) or twice the arm length (junctions) [m].
        n_actors: Vehicle assets made as actor nodes for the driving simulation.
        sh_degree: SH degree of the Gaussians (coefficients above 0 are zero).
        parked_car_density: Probability that a parking slot holds a car.
        obstacle_density: Probability that a parking slot holds an obstacle (cones, a
            barrier or a skip) instead.
        raster_resolution_m: Cell size of the drivable-area raster [m].
        skyline: Add the far ground apron and skyline ring.
    """

    n_gaussians: int = 80_000
    layout: str | None = None
    length_m: float = 240.0
    n_actors: int = 6
    sh_degree: int = 0
    parked_car_density: float = 0.55
    obstacle_density: float = 0.08
    raster_resolution_m: float = 0.1
    skyline: bool = True

    def __post_init__(self) -> None:
        if not 5_000 <= self.n_gaussians <= 5_000_000:
            raise ValueError(f'n_gaussians must be in 5k..5M, got {self.n_gaussians}')
        if self.layout is not None and self.layout not in LAYOUTS:
            raise ValueError(f'layout must be None or one of {LAYOUTS}, got {self.layout!r}')
        if not 80.0 <= self.length_m <= 1000.0:
            raise ValueError(f'length_m must be in 80..1000, got {self.length_m}')
        if not 0 <= self.n_actors <= 64:
            raise ValueError(f'n_actors must be in 0..64, got {self.n_actors}')
        if not 0 <= self.sh_degree <= 3:
            raise ValueError(f'sh_degree must be in 0..3, got {self.sh_degree}')
        for name in ('parked_car_density', 'obstacle_density'):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f'{name} must be in [0, 1], got {getattr(self, name)}')
        if self.parked_car_density + self.obstacle_density > 1.0:
            raise ValueError('parked_car_density + obstacle_density must be <= 1')
        if not 0.02 <= self.raster_resolution_m <= 1.0:
            raise ValueError(
                f'raster_resolution_m must be in 0.02..1, got {self.raster_resolution_m}'
            )


@dataclass
class _Line:
    """A painted stripe: polyline [P, 2], width [m], colour, dash (on, off) [m] or None."""

    poly: np.ndarray
    width: float
    colour: np.ndarray
    dash: tuple[float, float] | None = None


@dataclass
class _Lot:
    """One building: a stretch of frontage and its facade style."""

    poly: np.ndarray  # [P, 2] frontage, street on the right
    floors: int
    ground_h: float
    floor_h: float
    bay_w: float
    wall: np.ndarray
    shop: bool
    seed: tuple[int, ...]
    side_walls: tuple[bool, bool]


@dataclass
class _Plan:
    layout: Layout
    kerb_h: float
    side_w: float
    verge_w: float
    asphalt: np.ndarray
    paving: np.ndarray
    lines: list[_Line] = field(default_factory=list)
    lots: list[_Lot] = field(default_factory=list)
    props: list[tuple[str, float, float, float, tuple[int, ...]]] = field(default_factory=list)
    parked: list[tuple[str, float, float, float, tuple[int, ...]]] = field(default_factory=list)
    actor_styles: list[str] = field(default_factory=list)


# --- planning ---------------------------------------------------------------------------------


def _cross_section(rng: np.random.Generator, max_lanes: int) -> CrossSection:
    n = int(
        rng.choice(
            [1, 2, 3][:max_lanes],
            p=[0.45, 0.45, 0.1][:max_lanes] / np.sum([0.45, 0.45, 0.1][:max_lanes]),
        )
    )
    w = float(rng.uniform(3.1, 3.6))
    park_r = float(rng.uniform(2.2, 2.5)) if rng.random() < 0.7 else 0.0
    park_l = float(rng.uniform(2.2, 2.5)) if rng.random() < 0.6 else 0.0
    if n == 1:
        style = str(
            rng.choice(['dashed_white', 'double_yellow', 'solid_white'], p=[0.5, 0.25, 0.25])
        )
    else:
        style = str(rng.choice(['double_yellow', 'solid_white'], p=[0.5, 0.5]))
    speed = float(rng.choice([8.33, 13.89, 16.67], p=[0.2, 0.6, 0.2]))
    return CrossSection(n, n, w, park_r, park_l, float(rng.uniform(0.3, 0.6)), style, speed)


def plan_street(seed: int, config: StreetConfig) -> _Plan:
    """Every discrete decision of the street, drawn from the seed."""
    rng = np.random.default_rng([seed, 0])
    kind = config.layout or str(rng.choice(LAYOUTS, p=[0.3, 0.25, 0.25, 0.2]))
    if kind == 'straight':
        layout = straight_layout(_cross_section(rng, 3), config.length_m)
    elif kind == 'curve':
        radius = float(rng.uniform(40.0, 110.0))
        angle = float(rng.uniform(0.6, 1.6)) * (1 if rng.random() < 0.5 else -1)
        angle = math.copysign(min(abs(angle), 0.8 * config.length_m / radius), angle)
        layout = curve_layout(
            _cross_section(rng, 2), config.length_m, radius, angle, float(rng.uniform(0.3, 0.6))
        )
    else:
        layout = junction_layout(
            _cross_section(rng, 2),
            _cross_section(rng, 2),
            0.5 * config.length_m,
            float(rng.uniform(4.0, 8.0)),
            three_way=kind == 't_junction',
        )
    tone = float(rng.uniform(0.26, 0.36))
    plan = _Plan(
        layout,
        float(rng.uniform(0.12, 0.16)),
        float(rng.uniform(2.8, 4.5)),
        float(rng.uniform(1.0, 1.6)) if rng.random() < 0.35 else 0.0,
        np.array([tone, tone, tone * 1.02]),
        np.array([0.60, 0.59, 0.56]) * rng.uniform(0.85, 1.1),
    )
    _plan_markings(plan)
    _plan_roadside(plan, rng, seed)
    _plan_parking(plan, rng, seed, config)
    plan.actor_styles = [
        str(
            rng.choice(
                ['sedan', 'hatchback', 'suv', 'van', 'truck', 'bus'],
                p=[0.36, 0.2, 0.26, 0.1, 0.05, 0.03],
            )
        )
        for _ in range(config.n_actors)
    ]
    return plan


def _sub(poly: np.ndarray, s0: float, s1: float, step: float = 1.0) -> np.ndarray:
    s = np.linspace(s0, s1, max(2, int(math.ceil((s1 - s0) / step)) + 1))
    return sample_at(poly, s)[0]


def _plan_markings(plan: _Plan) -> None:
    for piece in plan.layout.pieces:
        xs, w, ref = piece.xs, piece.xs.lane_width_m, piece.ref
        length = piece.length_m
        s0 = 6.5 if piece.junction_at_start else 0.0
        body = _sub(ref, s0, length)
        if xs.n_left and xs.n_right:
            if xs.centre_style == 'double_yellow':
                for d in (-0.11, 0.11):
                    plan.lines.append(_Line(offset(body, d), 0.12, YELLOW_PAINT))
            elif xs.centre_style == 'solid_white':
                plan.lines.append(_Line(body, 0.14, WHITE_PAINT))
            elif xs.centre_style == 'dashed_white':
                plan.lines.append(_Line(body, 0.12, WHITE_PAINT, (3.0, 5.0)))
        for k in range(1, xs.n_right):
            plan.lines.append(_Line(offset(body, -k * w), 0.12, WHITE_PAINT, (3.0, 6.0)))
        for k in range(1, xs.n_left):
            plan.lines.append(_Line(offset(body, k * w), 0.12, WHITE_PAINT, (3.0, 6.0)))
        edge_r, edge_l = -xs.n_right * w - 0.1, xs.n_left * w + 0.1
        plan.lines.append(_Line(offset(body, edge_r), 0.12, WHITE_PAINT))
        plan.lines.append(_Line(offset(body, edge_l), 0.12, WHITE_PAINT))
        if piece.junction_at_start:
            # Stop line across the incoming (left) lanes, zebra crossing nearer the box.
            if xs.n_left:
                p, t = sample_at(ref, np.array([5.2]))
                nrm = np.array([-t[0, 1], t[0, 0]])
                plan.lines.append(
                    _Line(
                        np.stack([p[0] + 0.05 * nrm, p[0] + (xs.n_left * w) * nrm]),
                        0.4,
                        WHITE_PAINT,
                    )
                )
            d = -xs.right_extent_m + 0.4
            while d + 0.5 < xs.left_extent_m - 0.4:
                plan.lines.append(
                    _Line(offset(_sub(ref, 1.0, 4.0, 0.5), d + 0.25), 0.5, WHITE_PAINT)
                )
                d += 1.0


def _plan_roadside(plan: _Plan, rng: np.random.Generator, seed: int) -> None:
    """Building lots along every frontage; trees, lamps, signs and lights on sidewalks."""
    clear = plan.layout.keep_clear
    for ki, kerb in enumerate(plan.layout.kerbs):
        front = offset(kerb, plan.side_w + 0.05)
        length = float(arc_length(front)[-1])
        s = float(rng.uniform(0.0, 4.0))
        floors_street = int(rng.integers(2, 6))
        while s < length - 4.0:
            width = float(min(rng.uniform(8.0, 22.0), length - s))
            if width < 4.0:
                break
            gap = float(rng.uniform(2.0, 6.0)) if rng.random() < 0.25 else 0.0
            floors = int(np.clip(floors_street + rng.integers(-1, 3), 1, 8))
            lot = _Lot(
                _sub(front, s, s + width, 0.5),
                floors,
                float(rng.uniform(3.6, 4.3)),
                float(rng.uniform(2.9, 3.3)),
                float(rng.uniform(2.6, 3.6)),
                FACADE_COLOURS[int(rng.integers(len(FACADE_COLOURS)))] * rng.uniform(0.88, 1.08),
                bool(rng.random() < 0.45),
                (seed, 10, ki, len(plan.lots)),
                (True, True),
            )
            plan.lots.append(lot)
            s += width + gap
        side_has_trees = rng.random() < 0.7
        d_tree = 0.3 + (0.5 * plan.verge_w if plan.verge_w else 0.8)
        kl = float(arc_length(kerb)[-1])
        if side_has_trees:
            for st in np.arange(rng.uniform(3, 9), kl - 2, rng.uniform(7.0, 12.0)):
                st = st + rng.uniform(-1.0, 1.0)
                p, t = sample_at(kerb, np.array([st]))
                xy = p[0] + d_tree * np.array([-t[0, 1], t[0, 0]])
                if not _in_clear(xy, clear):
                    plan.props.append(
                        ('tree', float(xy[0]), float(xy[1]), 0.0, (seed, 11, ki, len(plan.props)))
                    )
        lamp_step = float(rng.uniform(22.0, 32.0))
        for st in np.arange(rng.uniform(5, 15), kl - 2, lamp_step):
            p, t = sample_at(kerb, np.array([st + 0.5 * lamp_step * side_has_trees]))
            xy = p[0] + 0.45 * np.array([-t[0, 1], t[0, 0]])
            yaw = math.atan2(-t[0, 0], t[0, 1])  # the right normal: towards the road
            if not _in_clear(xy, clear):
                plan.props.append(
                    ('lamp', float(xy[0]), float(xy[1]), yaw, (seed, 12, ki, len(plan.props)))
                )
        if rng.random() < 0.6:
            st = float(rng.uniform(10, max(kl - 10, 11)))
            p, t = sample_at(kerb, np.array([st]))
            xy = p[0] + 0.35 * np.array([-t[0, 1], t[0, 0]])
            if not _in_clear(xy, clear):
                plan.props.append(
                    (
                        'sign',
                        float(xy[0]),
                        float(xy[1]),
                        math.atan2(-t[0, 1], -t[0, 0]),
                        (seed, 13, ki, len(plan.props)),
                    )
                )
    # Traffic lights at the junction: right of each incoming arm, facing arriving traffic.
    for piece in plan.layout.pieces:
        if piece.junction_at_start and piece.xs.n_left:
            p, t = sample_at(piece.ref, np.array([6.0]))
            nrm = np.array([-t[0, 1], t[0, 0]])
            xy = p[0] + (piece.xs.left_extent_m + 0.6) * nrm
            plan.props.append(
                (
                    'light',
                    float(xy[0]),
                    float(xy[1]),
                    math.atan2(t[0, 1], t[0, 0]),
                    (seed, 14, piece.road_id, len(plan.props)),
                )
            )


def _in_clear(xy: np.ndarray, clear: list[tuple[float, float, float]]) -> bool:
    return any(math.hypot(xy[0] - x, xy[1] - y) < r for x, y, r in clear)


def _plan_parking(plan: _Plan, rng: np.random.Generator, seed: int, config: StreetConfig) -> None:
    """Parked cars and out-of-lane obstacles in the parking strips."""
    for piece in plan.layout.pieces:
        xs, w = piece.xs, piece.xs.lane_width_m
        curv = _max_curvature(piece.ref)
        for side, width in ((-1, xs.park_right_m), (1, xs.park_left_m)):
            if width <= 0.0:
                continue
            lanes_w = (xs.n_right if side < 0 else xs.n_left) * w
            d_mid = side * (lanes_w + 0.5 * width)
            s_lo = 14.0 if piece.junction_at_start else 3.0
            pitch = float(rng.uniform(6.0, 6.8))
            for s in np.arange(s_lo + 0.5 * pitch, piece.length_m - 3.5, pitch):
                u = rng.random()
                p, t = sample_at(piece.ref, np.array([s]))
                nrm = np.array([-t[0, 1], t[0, 0]])
                yaw = math.atan2(t[0, 1], t[0, 0]) + (math.pi if side > 0 else 0.0)
                idx = (seed, 20, piece.road_id, side + 1, int(s * 10))
                if u < config.parked_car_density:
                    style = str(
                        rng.choice(['sedan', 'hatchback', 'suv', 'van'], p=[0.4, 0.25, 0.25, 0.1])
                    )
                    # Sizes are drawn later; bound them here: length <= 5.4, width <= 2.05.
                    sag = 5.4**2 * curv / 8.0
                    margin = 0.5 * width - 1.03 - sag - 0.04
                    if margin < 0.0:
                        continue
                    lat = float(rng.uniform(-margin, margin) * 0.8)
                    yaw_j = float(rng.uniform(-1, 1)) * min(0.02, 0.2 * margin / 2.7)
                    xy = p[0] + (d_mid + lat) * nrm
                    plan.parked.append((style, float(xy[0]), float(xy[1]), yaw + yaw_j, idx))
                elif u < config.parked_car_density + config.obstacle_density:
                    kind = str(rng.choice(['cones', 'barrier', 'bin'], p=[0.5, 0.3, 0.2]))
                    if kind == 'cones':
                        for ci, k in enumerate((-1.5, 0.0, 1.5)):
                            q = p[0] + k * t[0] + d_mid * nrm
                            plan.parked.append(
                                ('cone', float(q[0]), float(q[1]), yaw, idx + (ci,))
                            )
                    else:
                        xy = p[0] + d_mid * nrm
                        plan.parked.append((kind, float(xy[0]), float(xy[1]), yaw, idx))


def _max_curvature(c: np.ndarray) -> float:
    d = np.diff(c, axis=0)
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    seg = np.linalg.norm(d, axis=1)
    if len(yaw) < 2:
        return 0.0
    return float(np.max(np.abs(np.diff(yaw)) / np.maximum(seg[1:], 1e-6)))


# --- Gaussians ---------------------------------------------------------------------------------


# Shares of the Gaussian budget per part of the scene (the rest is fixed small props).
_SHARES = {
    'road': 0.24,
    'facade': 0.27,
    'sidewalk': 0.11,
    'paint': 0.05,
    'tree': 0.07,
    'parked': 0.11,
    'actor': 0.07,
    'apron': 0.03,
}


@dataclass(frozen=True)
class _Density:
    """Grid steps [m] and per-object Gaussian counts of every part of the scene."""

    road: float
    sidewalk: float
    facade: float
    paint: float
    apron: float
    tree: int
    vehicle: int
    actor: int

    def scaled(self, factor: float) -> _Density:
        """Surface steps multiplied by factor (object counts unchanged)."""
        return dataclasses.replace(
            self,
            road=min(self.road * factor, 1.5),
            sidewalk=min(self.sidewalk * factor, 1.5),
            facade=min(self.facade * factor, 1.8),
            paint=min(self.paint * factor, 0.8),
            apron=min(self.apron * factor, 12.0),
        )

    @staticmethod
    def for_budget(plan: _Plan, road_map: RoadMap, n: float) -> _Density:
        """Spend `_SHARES` of n Gaussians on each part, from the plan's areas and counts."""
        grid, _, res = road_map.drivable_raster()
        a_road = float(grid.sum()) * res * res
        kerb_len = sum(float(arc_length(k)[-1]) for k in plan.layout.kerbs)
        a_side = kerb_len * (plan.side_w + 0.4)
        a_facade = sum(
            float(arc_length(lot.poly)[-1])
            * (lot.ground_h + lot.floor_h * (lot.floors - 1) + 0.6)
            * 1.15
            for lot in plan.lots
        )
        paint_len = sum(
            float(arc_length(ln.poly)[-1])
            * max(1, round(ln.width / 0.22))
            * (1.0 if ln.dash is None else ln.dash[0] / sum(ln.dash))
            for ln in plan.lines
        )
        n_trees = max(1, sum(p[0] == 'tree' for p in plan.props))
        n_cars = max(1, sum(p[0] in A.VEHICLE_STYLES for p in plan.parked))
        x0, y0, x1, y1 = road_map.bounds()
        a_apron = math.pi * (0.5 * math.hypot(x1 - x0, y1 - y0) + 30.0) ** 2

        def step(area: float, share: float, lo: float, hi: float) -> float:
            return float(np.clip(math.sqrt(area / max(share * n, 1.0)), lo, hi))

        return _Density(
            road=step(a_road, _SHARES['road'], 0.08, 2.0),
            sidewalk=step(a_side * 1.3, _SHARES['sidewalk'], 0.08, 2.0),
            facade=step(a_facade, _SHARES['facade'], 0.08, 2.0),
            paint=float(np.clip(paint_len / max(_SHARES['paint'] * n, 1.0), 0.1, 0.8)),
            apron=step(a_apron, _SHARES['apron'], 1.5, 10.0),
            tree=int(np.clip(_SHARES['tree'] * n / n_trees, 20, 900)),
            vehicle=int(np.clip(_SHARES['parked'] * n / n_cars, 80, 8000)),
            actor=int(np.clip(_SHARES['actor'] * n / max(1, len(plan.actor_styles)), 150, 8000)),
        )


def _value_noise(
    rng: np.random.Generator,
    xy: np.ndarray,
    cell_m: float,
    bounds: tuple[float, float, float, float],
) -> np.ndarray:
    """Smooth noise in [-1, 1] at points xy [N, 2] (bilinear over a random lattice)."""
    x0, y0, x1, y1 = bounds
    nx, ny = int((x1 - x0) / cell_m) + 3, int((y1 - y0) / cell_m) + 3
    lat = rng.uniform(-1, 1, (ny, nx)).astype(np.float32)
    fx = np.clip((xy[:, 0] - x0) / cell_m, 0, nx - 1.001)
    fy = np.clip((xy[:, 1] - y0) / cell_m, 0, ny - 1.001)
    ix, iy = fx.astype(int), fy.astype(int)
    tx, ty = fx - ix, fy - iy
    return (
        lat[iy, ix] * (1 - tx) * (1 - ty)
        + lat[iy, ix + 1] * tx * (1 - ty)
        + lat[iy + 1, ix] * (1 - tx) * ty
        + lat[iy + 1, ix + 1] * tx * ty
    )


def _road_surface(
    buf: GaussianBuffer, plan: _Plan, road_map: RoadMap, dens: _Density, rng: np.random.Generator
) -> None:
    grid, origin, res = road_map.drivable_raster()
    x_min, y_min, x_max, y_max = road_map.bounds()
    g = dens.road
    xs = np.arange(x_min + 0.5 * g, x_max, g)
    ys = np.arange(y_min + 0.5 * g, y_max, g)
    X, Y = np.meshgrid(xs, ys, indexing='ij')
    xy = np.stack([X.reshape(-1), Y.reshape(-1)], 1)
    xy = xy + rng.uniform(-0.2 * g, 0.2 * g, xy.shape)
    xy = xy[raster_lookup(grid, origin, res, xy)]
    n = xy.shape[0]
    bounds = (x_min, y_min, x_max, y_max)
    shade = (
        1.0 + 0.10 * _value_noise(rng, xy, 9.0, bounds) + 0.05 * _value_noise(rng, xy, 2.5, bounds)
    )
    rgb = jitter_rgb(rng, plan.asphalt[None] * shade[:, None], 0.06)
    # A few darker repair patches.
    for _ in range(int(rng.integers(2, 7))):
        c = xy[int(rng.integers(n))]
        half = rng.uniform(0.6, 2.5, 2)
        inside = (np.abs(xy - c) < half).all(1)
        rgb[inside] *= rng.uniform(0.75, 0.9)
    scales = np.stack(
        [
            OVERLAP * g * rng.uniform(1.0, 1.25, n),
            OVERLAP * g * rng.uniform(1.0, 1.25, n),
            np.full(n, THIN_M),
        ],
        1,
    )
    means = np.concatenate([xy, np.zeros((n, 1))], 1)
    buf.add(means, scales, yaw_quats(rng.uniform(0, math.pi, n)), 0.99, rgb)


def _lines(buf: GaussianBuffer, plan: _Plan, dens: _Density, rng: np.random.Generator) -> None:
    ds = dens.paint
    for line in plan.lines:
        rows = max(1, int(round(line.width / 0.22)))
        length = float(arc_length(line.poly)[-1])
        s = grid_1d(0.0, length, ds)
        if line.dash is not None:
            on, off = line.dash
            s = s[(s % (on + off)) < on]
        if len(s) == 0:
            continue
        p, t = sample_at(line.poly, s)
        nrm = np.stack([-t[:, 1], t[:, 0]], 1)
        yaw = np.arctan2(t[:, 1], t[:, 0])
        step = length / max(1, int(round(length / ds)))
        for r in range(rows):
            d = (r + 0.5) * line.width / rows - 0.5 * line.width
            xy = p + d * nrm
            n = len(s)
            rgb = jitter_rgb(rng, np.broadcast_to(line.colour, (n, 3)), 0.04)
            buf.add(
                np.concatenate([xy, np.full((n, 1), 0.012)], 1),
                np.stack(
                    [
                        np.full(n, OVERLAP * step * 1.15),
                        np.full(n, 0.5 * line.width / rows),
                        np.full(n, 0.004),
                    ],
                    1,
                ),
                yaw_quats(yaw),
                rng.uniform(0.8, 0.97, n),
                rgb,
            )


def _sidewalks(buf: GaussianBuffer, plan: _Plan, dens: _Density, rng: np.random.Generator) -> None:
    kerb_grey = np.array([0.66, 0.66, 0.64])
    for kerb in plan.layout.kerbs:
        g = dens.sidewalk
        m, s, q, _, _ = vertical_ribbon(kerb, 0.0, plan.kerb_h, min(g, 0.6), plan.kerb_h)
        buf.add(
            m, s, q, 0.99, jitter_rgb(rng, np.broadcast_to(kerb_grey * 0.9, (len(m), 3)), 0.05)
        )
        m, s, q, _, _ = horizontal_ribbon(kerb, 0.0, 0.22, plan.kerb_h, min(g, 0.6), 0.22)
        buf.add(m, s, q, 0.99, jitter_rgb(rng, np.broadcast_to(kerb_grey, (len(m), 3)), 0.05))
        d0 = 0.22
        if plan.verge_w:
            m, s, q, _, _ = horizontal_ribbon(
                kerb, d0, d0 + plan.verge_w, plan.kerb_h - 0.01, g, g
            )
            grass = np.array([0.24, 0.36, 0.14]) * (1 + 0.15 * rng.standard_normal((len(m), 1)))
            buf.add(m, s * 1.2, q, 0.99, jitter_rgb(rng, grass, 0.1))
            d0 += plan.verge_w
        m, s, q, ss, dd = horizontal_ribbon(kerb, d0, plan.side_w + 0.4, plan.kerb_h, g, g)
        slab = ((np.floor(ss / 1.0) + np.floor(dd / 1.0)) % 2)[:, None]
        col = plan.paving[None] * (0.96 + 0.05 * slab)
        buf.add(m, s, q, 0.99, jitter_rgb(rng, np.broadcast_to(col, (len(m), 3)), 0.05))


def _facades(buf: GaussianBuffer, plan: _Plan, dens: _Density) -> None:
    for lot in plan.lots:
        rng = np.random.default_rng(lot.seed)
        length = float(arc_length(lot.poly)[-1])
        n_bays = max(1, int(round(length / lot.bay_w)))
        bay = length / n_bays
        cells_bay = max(3, int(round(bay / dens.facade)))
        n_s = n_bays * cells_bay
        s = (np.arange(n_s) + 0.5) * length / n_s
        heights = [lot.ground_h] + [lot.floor_h] * (lot.floors - 1) + [0.6]
        z_c, z_floor, z_local, floor_idx = [], [], [], []
        base = plan.kerb_h
        for fi, h in enumerate(heights):
            m = max(2, int(round(h / dens.facade))) if fi < len(heights) - 1 else 1
            zz = (np.arange(m) + 0.5) * h / m
            z_c.append(base + zz)
            z_local.append(zz)
            z_floor.append(np.full(m, h / m))
            floor_idx.append(np.full(m, fi))
            base += h
        top = base
        z_c, z_local = np.concatenate(z_c), np.concatenate(z_local)
        dz, floor_idx = np.concatenate(z_floor), np.concatenate(floor_idx)
        p, t = sample_at(lot.poly, s)
        S, Z = np.meshgrid(np.arange(n_s), np.arange(len(z_c)), indexing='ij')
        S, Z = S.reshape(-1), Z.reshape(-1)
        means = np.concatenate([p[S], z_c[Z][:, None]], 1)
        u = np.concatenate([t[S], np.zeros((len(S), 1))], 1)
        up = np.broadcast_to([0.0, 0.0, 1.0], u.shape)
        ds = length / n_s
        scales = np.stack(
            [
                np.full(len(S), OVERLAP * ds * 1.05),
                OVERLAP * dz[Z] * 1.05,
                np.full(len(S), THIN_M),
            ],
            1,
        )
        # Window pattern in bay coordinates.
        a = (s[S] % bay) / bay
        zl, fi = z_local[Z], floor_idx[Z]
        n_floors = len(heights) - 1
        upper = (fi >= 1) & (fi < n_floors)
        win_w = 0.5 if bay < 3.0 else 0.45
        window = upper & (np.abs(a - 0.5) < 0.5 * win_w) & (zl > 0.85) & (zl < 2.45)
        ground = fi == 0
        bay_idx = (s[S] // bay).astype(int)
        door_bay = int(rng.integers(n_bays))
        if lot.shop:
            shop_glass = ground & (np.abs(a - 0.5) < 0.42) & (zl > 0.45) & (zl < 2.9)
            sign = ground & (zl >= 3.05) & (zl < lot.ground_h - 0.15)
        else:
            shop_glass = ground & (np.abs(a - 0.5) < 0.5 * win_w) & (zl > 0.9) & (zl < 2.5)
            sign = np.zeros_like(ground)
        door = ground & (bay_idx == door_bay) & (np.abs(a - 0.5) < 0.22) & (zl < 2.3)
        cornice = fi == n_floors
        wall = lot.wall
        rgb = np.broadcast_to(wall, (len(S), 3)).copy()
        rgb *= (1.0 - 0.05 * (fi % 2 == 1))[:, None]
        rgb[cornice] = wall * 0.75
        rgb[ground & ~shop_glass] = wall * 0.9
        lit = rng.random(n_bays * max(n_floors, 1)).reshape(n_bays, -1)
        win_key = lit[np.clip(bay_idx, 0, n_bays - 1), np.clip(fi, 0, lit.shape[1] - 1)]
        glass = np.array([0.10, 0.13, 0.17])[None] * (1 + 0.8 * win_key[:, None]) + np.array(
            [0.05, 0.08, 0.12]
        )[None] * (zl[:, None] / 2.5)
        is_glass = window | shop_glass
        rgb[is_glass] = glass[is_glass]
        sill = upper & (np.abs(a - 0.5) < 0.5 * win_w + 0.05) & (zl > 0.65) & (zl <= 0.85)
        rgb[sill] = np.clip(wall * 1.25, 0, 0.95)
        sign_col = np.array(
            [
                (0.7, 0.1, 0.1),
                (0.1, 0.3, 0.6),
                (0.15, 0.15, 0.15),
                (0.1, 0.45, 0.25),
                (0.85, 0.6, 0.1),
            ][int(rng.integers(5))]
        )
        rgb[sign] = sign_col
        rgb[door] = np.array([0.22, 0.14, 0.09]) * rng.uniform(0.7, 1.4)
        rgb = jitter_rgb(rng, rgb, 0.035)
        buf.add(means, scales, frame_quats(u, up), 0.99, rgb)
        # Side walls going back from both ends of the facade.
        depth = float(rng.uniform(6.0, 10.0))
        for end in (0, -1):
            left = np.array([-t[end, 1], t[end, 0]])
            start = lot.poly[end]
            side = np.stack([start, start + depth * left])
            m, sc, q, _, _ = vertical_ribbon(
                side, plan.kerb_h, top, dens.facade * 1.6, dens.facade * 1.6
            )
            buf.add(
                m, sc, q, 0.99, jitter_rgb(rng, np.broadcast_to(wall * 0.8, (len(m), 3)), 0.03)
            )


def _skyline(
    buf: GaussianBuffer, road_map: RoadMap, plan: _Plan, dens: _Density, rng: np.random.Generator
) -> None:
    """Coarse ground apron beyond the sidewalks and a ring of hazy far buildings/trees."""
    x0, y0, x1, y1 = road_map.bounds()
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    radius = 0.5 * math.hypot(x1 - x0, y1 - y0) + 30.0
    step = dens.apron
    xs = np.arange(cx - radius, cx + radius, step)
    X, Y = np.meshgrid(xs, np.arange(cy - radius, cy + radius, step), indexing='ij')
    xy = np.stack([X.reshape(-1), Y.reshape(-1)], 1)
    xy = xy[np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) < radius]
    # Distance to the drivable area on a coarse raster.
    res = 0.5
    gx0, gy0 = cx - radius - 5, cy - radius - 5
    size = int(2 * (radius + 5) / res) + 1
    mask = np.ones((size, size), np.uint8)
    for poly in road_map.drivable_polygons:
        pts = np.round((poly - (gx0, gy0)) / res).astype(np.int32)
        cv2.fillPoly(mask, [pts], 0)
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, 5) * res
    ix = np.clip(((xy[:, 0] - gx0) / res).astype(int), 0, size - 1)
    iy = np.clip(((xy[:, 1] - gy0) / res).astype(int), 0, size - 1)
    xy = xy[dist[iy, ix] > plan.side_w + 4.5]
    n = xy.shape[0]
    col = np.array([0.36, 0.37, 0.31]) * (1 + 0.12 * rng.standard_normal((n, 1)))
    buf.add(
        np.concatenate([xy, np.full((n, 1), 0.05)], 1),
        [OVERLAP * step * 1.2, OVERLAP * step * 1.2, 0.02],
        [1.0, 0, 0, 0],
        0.99,
        col,
    )
    ring = radius + 25.0
    n_panels = int(2 * math.pi * ring / 9.0)
    for k in range(n_panels):
        th = 2 * math.pi * (k + rng.uniform(-0.3, 0.3)) / n_panels
        c = np.array([cx + ring * math.cos(th), cy + ring * math.sin(th)])
        tan = np.array([-math.sin(th), math.cos(th)])
        w = rng.uniform(9.0, 16.0)
        tree = rng.random() < 0.3
        h = rng.uniform(5.0, 10.0) if tree else rng.uniform(8.0, 32.0)
        line = np.stack([c - 0.5 * w * tan, c + 0.5 * w * tan])
        m, s, q, _, zz = vertical_ribbon(line, 0.0, h, 3.5, 3.5)
        base = np.array([0.30, 0.38, 0.33]) if tree else np.array([0.56, 0.60, 0.66])
        rgb = base * rng.uniform(0.85, 1.1) * (1 + 0.05 * rng.standard_normal((len(m), 1)))
        buf.add(m, s * 1.1, q, 0.99, rgb)


def _place_props(buf: GaussianBuffer, plan: _Plan, dens: _Density) -> None:
    for kind, x, y, yaw, seed in plan.props:
        rng = np.random.default_rng(seed)
        if kind == 'tree':
            asset = A.tree_asset(rng, dens.tree)
        elif kind == 'lamp':
            asset = A.lamp_asset(rng, float(rng.uniform(1.2, 1.8)))
        elif kind == 'sign':
            asset = A.sign_asset(rng)
        else:
            asset = A.traffic_light_asset(rng)
        buf.extend(A.place(asset, x, y, yaw, plan.kerb_h))


def _parked_assets(plan: _Plan, dens: _Density) -> list[tuple[A.Asset, str, float, float, float]]:
    out = []
    for kind, x, y, yaw, seed in plan.parked:
        rng = np.random.default_rng(seed)
        if kind == 'cone':
            asset, cat = A.cone_asset(rng), 'cone'
        elif kind == 'barrier':
            asset, cat = A.barrier_asset(rng), 'barrier'
        elif kind == 'bin':
            asset, cat = A.bin_asset(rng), 'bin'
        else:
            asset, cat = A.vehicle_asset(rng, kind, dens.vehicle), 'parked_car'
        out.append((asset, cat, x, y, yaw))
    return out


def _parked_boxes(
    plan: _Plan,
) -> list[tuple[tuple[float, float, float], str, float, float, float]]:
    """(size, category, x, y, yaw) of every parked car and obstacle, as `_parked_assets`
    would make them, without their Gaussians."""
    out = []
    for kind, x, y, yaw, seed in plan.parked:
        size, cat = A.asset_size(kind, np.random.default_rng(seed))
        out.append((size, 'parked_car' if kind in A.VEHICLE_STYLES else cat, x, y, yaw))
    return out


def _road_map(plan: _Plan, parked: list, config: StreetConfig) -> RoadMap:
    """The map of a plan whose parked objects are `_parked_assets` entries."""
    return _road_map_of_boxes(plan, [(a.size, c, x, y, yaw) for a, c, x, y, yaw in parked], config)


def _road_map_of_boxes(plan: _Plan, parked: list, config: StreetConfig) -> RoadMap:
    """The map of a plan whose parked objects are `_parked_boxes` entries."""
    lanes = plan.layout.lanes
    boxes = [(x, y, 0.0, size[0], size[1], size[2], yaw) for size, _, x, y, yaw in parked]
    cats = [c for _, c, _, _, _ in parked]
    spawn, spawn_lane, spawn_s = [], [], []
    for lane in lanes:
        if lane.in_junction:
            continue
        c = lane.centreline
        s_all = arc_length(c)
        for s in np.arange(4.0, s_all[-1] - 4.0, 10.0):
            p, t = sample_at(c, np.array([s]))
            spawn.append((p[0, 0], p[0, 1], math.atan2(t[0, 1], t[0, 0])))
            spawn_lane.append(lane.lane_id)
            spawn_s.append(s)
    return RoadMap(
        tuple(plan.layout.drivable_polygons),
        tuple(lanes),
        np.array(boxes, dtype=np.float64).reshape(-1, 7),
        tuple(cats),
        np.array(spawn).reshape(-1, 3),
        np.array(spawn_lane, dtype=np.int64),
        np.array(spawn_s),
        config.raster_resolution_m,
    )


def _surfaces(
    plan: _Plan, road_map: RoadMap, dens: _Density, seed: int, config: StreetConfig
) -> GaussianBuffer:
    """Road, paint, kerbs, sidewalks, facades and the far apron/skyline."""
    rng = np.random.default_rng([seed, 1])
    buf = GaussianBuffer()
    _road_surface(buf, plan, road_map, dens, rng)
    _lines(buf, plan, dens, rng)
    _sidewalks(buf, plan, dens, rng)
    _facades(buf, plan, dens)
    if config.skyline:
        _skyline(buf, road_map, plan, dens, np.random.default_rng([seed, 3]))
    return buf


def _objects(
    plan: _Plan,
    dens: _Density,
    seed: int,
) -> tuple[GaussianBuffer, list[A.Asset], list]:
    """Street furniture, trees, parked cars and obstacles (placed), and the actor assets."""
    buf = GaussianBuffer()
    _place_props(buf, plan, dens)
    parked = _parked_assets(plan, dens)
    for asset, _, x, y, yaw in parked:
        buf.extend(A.place(asset, x, y, yaw))
    actors = [
        A.vehicle_asset(np.random.default_rng([seed, 4, i]), style, dens.actor)
        for i, style in enumerate(plan.actor_styles)
    ]
    return buf, actors, parked


def build_street(
    seed: int, config: StreetConfig = StreetConfig(), device: torch.device | str = 'cpu'
) -> GaussianScene:
    """Build a procedural street scene.

    Args:
        seed: Any non-negative int; the same seed and config give the same scene.
        config: Street options (budget, layout, actors, ...).
        device: Device of the returned Gaussians.

    Returns:
        A GaussianScene: background Gaussians (road, paint, kerbs, sidewalks, facades, trees,
        poles, parked cars and obstacles, far apron and skyline), `config.n_actors` vehicle
        actor nodes ('actor_<i>'), the RoadMap (drivable area, lanes, obstacles, spawn
        points) and metadata {'generator', 'seed', 'layout', 'config', ...}.
    """
    if seed < 0:
        raise ValueError(f'seed must be >= 0, got {seed}')
    plan = plan_street(seed, config)
    # The map does not depend on the density (object sizes are drawn before any detail).
    road_map = _road_map_of_boxes(plan, _parked_boxes(plan), config)
    dens = _Density.for_budget(plan, road_map, float(config.n_gaussians))
    obj_buf, actors, parked = _objects(plan, dens, seed)
    n_obj = len(obj_buf) + sum(len(a.buffer) for a in actors)
    # Calibrate the surface steps on what is left of the budget (counts ~ 1 / step^2).
    target = max(config.n_gaussians - n_obj, 0.2 * config.n_gaussians)
    factor = 1.0
    for _ in range(6):
        surf = _surfaces(plan, road_map, dens.scaled(factor), seed, config)
        ratio = len(surf) / target
        if abs(ratio - 1.0) < 0.02:
            break
        factor *= ratio ** (0.5 if ratio > 1 else 0.6)
    buf = GaussianBuffer()
    buf.extend(surf)
    buf.extend(obj_buf)
    total = len(buf) + sum(len(a.buffer) for a in actors)
    road_map = _road_map(plan, parked, config)
    background = buf.to_gaussian_set(config.sh_degree, device)
    nodes = tuple(
        ActorNode(
            f'actor_{i}', a.category, a.size, a.buffer.to_gaussian_set(config.sh_degree, device)
        )
        for i, a in enumerate(actors)
    )
    meta = {
        'generator': 'gsdrive_sim.core.procedural',
        'seed': int(seed),
        'layout': plan.layout.kind,
        'config': dataclasses.asdict(config),
        'road_step_m': round(dens.scaled(factor).road, 4),
        'n_gaussians': total,
    }
    logger.debug('built %s street seed %d: %d Gaussians', plan.layout.kind, seed, total)
    return GaussianScene(background, nodes, road_map, meta)


class StreetMap(NamedTuple):
    """What the driving simulation needs of a street, without its Gaussians.

    Attributes:
        road_map: The map `build_street` puts on its scene (drivable area, lanes,
            obstacles, spawn points).
        actor_sizes: [A, 3] box (length, width, height) of every actor [m].
        actor_categories: Their categories ('car', 'truck', 'bus').
    """

    road_map: RoadMap
    actor_sizes: np.ndarray
    actor_categories: tuple[str, ...]


def street_map(seed: int, config: StreetConfig = StreetConfig()) -> StreetMap:
    """The road map and actor boxes of `build_street(seed, config)`, cheaply.

    Builds no Gaussian: object and actor sizes come from the first draws of their assets'
    generators (`assets.asset_size`), so they equal the built scene's exactly.
    """
    if seed < 0:
        raise ValueError(f'seed must be >= 0, got {seed}')
    plan = plan_street(seed, config)
    road_map = _road_map_of_boxes(plan, _parked_boxes(plan), config)
    sizes, cats = [], []
    for i, style in enumerate(plan.actor_styles):
        size, cat = A.asset_size(style, np.random.default_rng([seed, 4, i]))
        sizes.append(size)
        cats.append(cat)
    return StreetMap(road_map, np.asarray(sizes, dtype=np.float64).reshape(-1, 3), tuple(cats))


def obstacle_footprints(road_map: RoadMap) -> np.ndarray:  # [O, 4, 2]
    """Footprint corners of the map's obstacles (a convenience for tests and plots)."""
    o = road_map.obstacles
    return box_corners(o[:, :2], o[:, 3], o[:, 4], o[:, 6])
