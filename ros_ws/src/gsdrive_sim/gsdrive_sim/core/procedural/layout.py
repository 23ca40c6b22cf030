"""Road layouts: reference lines, cross-sections, lanes, kerbs and the drivable area.

Conventions (right-hand traffic): a road piece has a reference polyline; lateral offsets d
are positive to its left. Lanes along the reference direction lie right of it (d < 0),
lanes against it left of it (d > 0); beyond the lanes come an optional parking strip and a
shoulder, then the kerb. Every kerb polyline runs with the drivable area on its right, so
the sidewalk is on its left. Junction arms have their reference line pointing away from
the junction: their right lanes leave it, their left lanes enter it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gsdrive_msgs_py.core.geometry import arc_length
from gsdrive_sim.core.road_map import Lane, polyline_normals

LAYOUTS: tuple[str, ...] = ('straight', 'curve', 'junction', 't_junction')


@dataclass(frozen=True)
class CrossSection:
    """Lanes and strips across one road piece.

    Attributes:
        n_right: Lanes along the reference direction (right of it).
        n_left: Lanes against the reference direction (left of it).
        lane_width_m: Width of every lane [m].
        park_right_m: Parking strip right of the right lanes (0: none) [m].
        park_left_m: Parking strip left of the left lanes (0: none) [m].
        shoulder_m: Asphalt between the outer lane (or parking strip) and the kerb [m].
        centre_style: 'double_yellow', 'solid_white', 'dashed_white' or 'none'.
        speed_limit_mps: Legal speed [m/s].
    """

    n_right: int
    n_left: int
    lane_width_m: float
    park_right_m: float = 0.0
    park_left_m: float = 0.0
    shoulder_m: float = 0.3
    centre_style: str = 'dashed_white'
    speed_limit_mps: float = 13.9

    @property
    def right_extent_m(self) -> float:
        return self.n_right * self.lane_width_m + self.park_right_m + self.shoulder_m

    @property
    def left_extent_m(self) -> float:
        return self.n_left * self.lane_width_m + self.park_left_m + self.shoulder_m

    def flipped(self) -> CrossSection:
        """The same road seen with the reference line reversed."""
        return CrossSection(
            self.n_left,
            self.n_right,
            self.lane_width_m,
            self.park_left_m,
            self.park_right_m,
            self.shoulder_m,
            self.centre_style,
            self.speed_limit_mps,
        )


@dataclass
class RoadPiece:
    """One road piece: a dense reference polyline and its cross-section.

    Attributes:
        road_id: Id carried by the piece's lanes.
        ref: [P, 2] reference polyline, ~1 m spacing [m].
        xs: Cross-section.
        junction_at_start: True for junction arms (s = 0 touches the junction box).
        right_lane_ids / left_lane_ids: Lane ids, innermost first.
    """

    road_id: int
    ref: np.ndarray
    xs: CrossSection
    junction_at_start: bool = False
    right_lane_ids: list[int] = field(default_factory=list)
    left_lane_ids: list[int] = field(default_factory=list)

    @property
    def length_m(self) -> float:
        return float(arc_length(self.ref)[-1])


@dataclass
class Layout:
    """A street layout before any Gaussian is placed.

    Attributes:
        kind: One of LAYOUTS.
        pieces: Road pieces (junction arms for the junction layouts).
        lanes: Every lane, `lanes[i].lane_id == i`.
        drivable_polygons: Union = the drivable area.
        kerbs: Kerb polylines [P, 2] with the drivable area on their right.
        junction_box: [4, 2] the junction square (None without a junction).
        keep_clear: (x, y, radius) discs kept free of trees, poles and parked cars.
    """

    kind: str
    pieces: list[RoadPiece]
    lanes: list[Lane]
    drivable_polygons: list[np.ndarray]
    kerbs: list[np.ndarray]
    junction_box: np.ndarray | None = None
    keep_clear: list[tuple[float, float, float]] = field(default_factory=list)


# --- polyline helpers ----------------------------------------------------------------------


def resample(c: np.ndarray, spacing_m: float) -> np.ndarray:  # [P, 2] -> [Q, 2]
    """Resample a polyline at (about) uniform arc-length spacing, keeping both ends."""
    s = arc_length(c)
    n = max(2, int(math.ceil(s[-1] / spacing_m)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, c[:, 0]), np.interp(t, s, c[:, 1])], axis=1)


def offset(c: np.ndarray, d: float) -> np.ndarray:  # [P, 2] -> [P, 2]
    """The polyline shifted by d to its left (a negative d shifts right)."""
    return c + d * polyline_normals(c)


def sample_at(c: np.ndarray, s_query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points [Q, 2] and unit tangents [Q, 2] of a polyline at arc lengths s_query [Q]."""
    s = arc_length(c)
    sq = np.clip(s_query, 0.0, s[-1])
    p = np.stack([np.interp(sq, s, c[:, 0]), np.interp(sq, s, c[:, 1])], axis=1)
    k = np.clip(np.searchsorted(s, sq, side='right') - 1, 0, len(c) - 2)
    d = c[k + 1] - c[k]
    return p, d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def _line(p0: np.ndarray, p1: np.ndarray, spacing_m: float = 1.0) -> np.ndarray:
    return resample(np.stack([p0, p1]), spacing_m)


def _bezier(p0: np.ndarray, h0: np.ndarray, p3: np.ndarray, h3: np.ndarray) -> np.ndarray:
    """Cubic Bezier from p0 (heading h0) to p3 (heading h3), ~1 m spacing."""
    chord = float(np.linalg.norm(p3 - p0))
    k = 0.39 * chord if abs(float(h0 @ h3)) < 0.9 else chord / 3.0
    p1, p2 = p0 + k * h0, p3 - k * h3
    t = np.linspace(0.0, 1.0, max(8, int(chord * 2)))[:, None]
    c = ((1 - t) ** 3) * p0 + 3 * ((1 - t) ** 2) * t * p1 + 3 * (1 - t) * t * t * p2 + (t**3) * p3
    return resample(c, 1.0)


def _rot(theta: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit heading and left normal of angle theta."""
    u = np.array([math.cos(theta), math.sin(theta)])
    return u, np.array([-u[1], u[0]])


# --- lanes of a piece ----------------------------------------------------------------------


def _piece_lanes(piece: RoadPiece, lanes: list[Lane]) -> None:
    """Append the lanes of a piece (with same-direction neighbours) and record their ids."""
    xs, w = piece.xs, piece.xs.lane_width_m
    base = len(lanes)
    ids_r = list(range(base, base + xs.n_right))
    ids_l = list(range(base + xs.n_right, base + xs.n_right + xs.n_left))
    for i, lid in enumerate(ids_r):
        c = offset(piece.ref, -(i + 0.5) * w)
        lanes.append(
            Lane(
                lid,
                piece.road_id,
                c,
                w,
                ids_r[i - 1] if i > 0 else -1,
                ids_r[i + 1] if i + 1 < len(ids_r) else -1,
                speed_limit_mps=xs.speed_limit_mps,
            )
        )
    for j, lid in enumerate(ids_l):
        c = offset(piece.ref, (j + 0.5) * w)[::-1]
        lanes.append(
            Lane(
                lid,
                piece.road_id,
                c,
                w,
                ids_l[j - 1] if j > 0 else -1,
                ids_l[j + 1] if j + 1 < len(ids_l) else -1,
                speed_limit_mps=xs.speed_limit_mps,
            )
        )
    piece.right_lane_ids, piece.left_lane_ids = ids_r, ids_l


def _piece_polygon(piece: RoadPiece) -> np.ndarray:
    left = offset(piece.ref, piece.xs.left_extent_m)
    right = offset(piece.ref, -piece.xs.right_extent_m)
    return np.concatenate([left, right[::-1]])


# --- the layouts ---------------------------------------------------------------------------


def straight_layout(xs: CrossSection, length_m: float) -> Layout:
    """One straight road along x, centred on the origin."""
    ref = _line(np.array([-0.5 * length_m, 0.0]), np.array([0.5 * length_m, 0.0]))
    return _single_piece_layout('straight', ref, xs)


def curve_layout(
    xs: CrossSection, length_m: float, radius_m: float, angle_rad: float, lead_fraction: float
) -> Layout:
    """Straight, arc (signed angle: positive turns left), straight; centred on the origin."""
    arc_len = radius_m * abs(angle_rad)
    rest = max(length_m - arc_len, 20.0)
    a, b = lead_fraction * rest, (1.0 - lead_fraction) * rest
    pts = [np.array([0.0, 0.0]), np.array([a, 0.0])]
    sign = 1.0 if angle_rad > 0 else -1.0
    centre = np.array([a, sign * radius_m])
    n_arc = max(8, int(arc_len))
    for k in range(1, n_arc + 1):
        th = -sign * math.pi / 2 + sign * abs(angle_rad) * k / n_arc
        pts.append(centre + radius_m * np.array([math.cos(th), math.sin(th)]))
    end_dir = np.array([math.cos(angle_rad), math.sin(angle_rad)])
    pts.append(pts[-1] + b * end_dir)
    ref = resample(np.stack(pts), 1.0)
    lo, hi = ref.min(0), ref.max(0)
    return _single_piece_layout('curve', ref - 0.5 * (lo + hi), xs)


def _single_piece_layout(kind: str, ref: np.ndarray, xs: CrossSection) -> Layout:
    piece = RoadPiece(0, ref, xs)
    lanes: list[Lane] = []
    _piece_lanes(piece, lanes)
    kerbs = [offset(ref, xs.left_extent_m), offset(ref, -xs.right_extent_m)[::-1]]
    return Layout(kind, [piece], lanes, [_piece_polygon(piece)], kerbs)


def junction_layout(
    xs_a: CrossSection,
    xs_b: CrossSection,
    arm_length_m: float,
    corner_radius_m: float,
    three_way: bool,
) -> Layout:
    """A cross (or T without the south arm) of road A (along x) and road B (along y).

    Arms k = 0..3 point east, north, west, south; road B's reference runs north.
    """
    arm_xs = [xs_a, xs_b, xs_a.flipped(), xs_b.flipped()]
    present = [True, True, True, not three_way]
    # Arm k starts where the CCW-next arm's right edge is (the junction box side).
    starts = [arm_xs[(k + 1) % 4].right_extent_m for k in range(4)]
    frames = [_rot(k * math.pi / 2) for k in range(4)]
    pieces, lanes, polys = [], [], []
    arm_piece: dict[int, RoadPiece] = {}
    for k in range(4):
        if not present[k]:
            continue
        u, _ = frames[k]
        ref = _line(starts[k] * u, (starts[k] + arm_length_m) * u)
        piece = RoadPiece(len(pieces), ref, arm_xs[k], junction_at_start=True)
        _piece_lanes(piece, lanes)
        pieces.append(piece)
        arm_piece[k] = piece
        polys.append(_piece_polygon(piece))
    x_max, y_max, x_min, y_min = starts[0], starts[1], -starts[2], -starts[3]
    box = np.array([[x_min, y_min], [x_max, y_min], [x_max, y_max], [x_min, y_max]])
    polys.append(box)
    junction_id = len(pieces)
    # Kerbs and corner fillets between consecutive present arms.
    kerbs = []
    for k in range(4):
        k1 = (k + 1) % 4
        if not (present[k] and present[k1]):
            continue
        u_k, n_k = frames[k]
        u_k1, _ = frames[k1]
        corner = starts[k] * u_k + arm_xs[k].left_extent_m * n_k
        kerb, fillet = _corner_kerb(corner, -u_k1, u_k, corner_radius_m, arm_length_m)
        kerbs.append(kerb)
        polys.append(fillet)
    if three_way:
        y = -arm_xs[0].right_extent_m
        kerbs.append(
            _line(
                np.array([starts[0] + arm_length_m, y]), np.array([-(starts[2] + arm_length_m), y])
            )
        )
    # Connector lanes through the box.
    connectors: list[tuple[int, int, np.ndarray, float]] = []
    for a in range(4):
        if not present[a]:
            continue
        pa = arm_piece[a]
        u_a, n_a = frames[a]
        w_a = pa.xs.lane_width_m
        for turn, b in (('straight', (a + 2) % 4), ('right', (a + 1) % 4), ('left', (a + 3) % 4)):
            if not present[b]:
                continue
            pb = arm_piece[b]
            u_b, n_b = frames[b]
            n_in, n_out = len(pa.left_lane_ids), len(pb.right_lane_ids)
            if n_in == 0 or n_out == 0:
                continue
            if turn == 'straight':
                pairs = [(i, i) for i in range(min(n_in, n_out))]
            elif turn == 'right':
                pairs = [(n_in - 1, n_out - 1)]
            else:
                pairs = [(0, 0)]
            for i, j in pairs:
                p0 = starts[a] * u_a + (i + 0.5) * w_a * n_a
                p3 = starts[b] * u_b - (j + 0.5) * pb.xs.lane_width_m * n_b
                c = _bezier(p0, -u_a, p3, u_b)
                width = min(w_a, pb.xs.lane_width_m)
                connectors.append((pa.left_lane_ids[i], pb.right_lane_ids[j], c, width))
    succ: dict[int, list[int]] = {}
    pred: dict[int, list[int]] = {}
    speed = min(xs_a.speed_limit_mps, xs_b.speed_limit_mps)
    for lane_in, lane_out, c, width in connectors:
        lid = len(lanes)
        lanes.append(
            Lane(
                lid,
                junction_id,
                c,
                width,
                successors=(lane_out,),
                predecessors=(lane_in,),
                in_junction=True,
                speed_limit_mps=speed,
            )
        )
        succ.setdefault(lane_in, []).append(lid)
        pred.setdefault(lane_out, []).append(lid)
    lanes = [
        _with_topology(ln, succ.get(ln.lane_id, []), pred.get(ln.lane_id, [])) for ln in lanes
    ]
    keep = [(0.0, 0.0, float(np.linalg.norm(box[2] - box[0])) * 0.5 + corner_radius_m + 4.0)]
    kind = 't_junction' if three_way else 'junction'
    return Layout(kind, pieces, lanes, polys, kerbs, box, keep)


def _with_topology(lane: Lane, succ: list[int], pred: list[int]) -> Lane:
    if not succ and not pred:
        return lane
    return Lane(
        lane.lane_id,
        lane.road_id,
        lane.centreline,
        lane.width_m,
        lane.left_id,
        lane.right_id,
        tuple(lane.successors) + tuple(succ),
        tuple(lane.predecessors) + tuple(pred),
        lane.in_junction,
        lane.speed_limit_mps,
    )


def _corner_kerb(
    corner: np.ndarray, dir_in: np.ndarray, dir_out: np.ndarray, radius_m: float, length_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Kerb coming along dir_in to a corner and leaving along dir_out, with a fillet.

    Returns:
        (kerb polyline [P, 2], fillet polygon [Q, 2] between the corner and the arc).
    """
    centre = corner - dir_in * radius_m + dir_out * radius_m
    a0 = corner - dir_in * radius_m - centre
    a1 = corner + dir_out * radius_m - centre
    t0, t1 = math.atan2(a0[1], a0[0]), math.atan2(a1[1], a1[0])
    # A Python float wrap, not `geometry.wrap_angle` (atan2, which rounds differently in the
    # last bit): every street, so every scenario seed, stays as it was drawn.
    dt = (t1 - t0 + math.pi) % (2 * math.pi) - math.pi
    th = t0 + dt * np.linspace(0.0, 1.0, 12)
    arc = centre + radius_m * np.stack([np.cos(th), np.sin(th)], axis=1)
    lead = _line(corner - dir_in * length_m, arc[0])
    tail = _line(arc[-1], corner + dir_out * length_m)
    kerb = np.concatenate([lead[:-1], arc, tail[1:]])
    return kerb, np.concatenate([corner[None], arc])
