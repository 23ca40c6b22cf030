"""Other vehicles: log replay, and reactive IDM car-following along their paths.

Every agent drives along a path (a polyline in the world frame, its lanes with any lane
change blended in) at arc length s. In log replay the state reads the scenario's log at
the step index; in reactive mode each agent runs the Intelligent Driver Model along its
path, with as leader the nearest vehicle (another agent, or the ego: agents yield to it)
whose footprint enters the agent's corridor ahead. The same IDM, with the ego as one more
path-following vehicle, generates the scenario logs (`gsdrive_sim.core.scenario`).

Corridor test: the path ahead of a vehicle is sampled every `lookahead_m / (samples - 1)`
metres; another vehicle is modelled as a capsule (its axis from rear to front, shortened
by half its width, radius half its width) and is in the corridor at the first sample
closer than half both widths plus `lateral_margin_m`. The gap is that sample's distance
ahead of the vehicle's box centre minus half its length. Leaders are found once per step;
within the step the gap shrinks at the closing speed (leader speed along the path held).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from gsdrive_msgs_py.core.checks import require_finite
from gsdrive_msgs_py.core.geometry import arc_length


@dataclass(frozen=True)
class IdmParams:
    """Intelligent Driver Model and corridor settings.

    Attributes:
        max_accel_mps2: IDM maximum acceleration a [m/s^2].
        comfort_decel_mps2: IDM comfortable deceleration b [m/s^2].
        max_decel_mps2: Hard braking limit [m/s^2].
        headway_s: Desired time headway T [s].
        min_gap_m: Jam distance s0 [m].
        exponent: Free-road exponent delta.
        lookahead_m: Corridor length ahead of the box centre [m].
        lookahead_samples: Corridor samples.
        lateral_margin_m: Extra lateral clearance of the corridor [m].
        substeps: Integration sub-steps per step.
    """

    max_accel_mps2: float = 1.5
    comfort_decel_mps2: float = 2.5
    max_decel_mps2: float = 8.0
    headway_s: float = 1.4
    min_gap_m: float = 2.5
    exponent: float = 4.0
    lookahead_m: float = 50.0
    lookahead_samples: int = 26
    lateral_margin_m: float = 0.4
    substeps: int = 5

    def __post_init__(self) -> None:
        require_finite(
            self,
            (
                'max_accel_mps2',
                'comfort_decel_mps2',
                'max_decel_mps2',
                'headway_s',
                'exponent',
                'lookahead_m',
            ),
            positive=True,
        )
        if not (self.min_gap_m >= 0 and self.lateral_margin_m >= 0):
            raise ValueError('min_gap_m and lateral_margin_m must be >= 0')
        if self.lookahead_samples < 2 or self.substeps < 1:
            raise ValueError(
                f'lookahead_samples must be >= 2 and substeps >= 1, got '
                f'{self.lookahead_samples}, {self.substeps}'
            )


class Paths(NamedTuple):
    """Vehicle paths on a device (N vehicles, P points, padded).

    Attributes:
        xy: [N, P, 2] polyline points [m] (padding repeats the last point).
        s: [N, P] strictly increasing arc length [m].
        length_m: [N] true path length [m].
        size: [N, 3] box (length, width, height) [m].
        desired_speed_mps: [N] IDM desired speed v0 [m/s].
        ref_offset_m: [N] from the path point to the box centre along the heading [m]
            (0 for agents, whose path is their box centre; the ego's rear-axle offset).
        curve_speed_mps: [N, P] speed at which the path's curvature gives the comfortable
            lateral acceleration at each point [m/s].
    """

    xy: Tensor
    s: Tensor
    length_m: Tensor
    size: Tensor
    desired_speed_mps: Tensor
    ref_offset_m: Tensor
    curve_speed_mps: Tensor


def polyline_curvature(p: np.ndarray, window_m: float = 4.0) -> np.ndarray:  # [P] [1/m]
    """Unsigned curvature at every point: heading change over +-window / 2 per metre."""
    d = np.diff(p, axis=0)
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    yaw = np.concatenate([yaw, yaw[-1:]])
    s = arc_length(p)
    lo = np.interp(s - 0.5 * window_m, s, yaw)
    hi = np.interp(s + 0.5 * window_m, s, yaw)
    span = np.clip(s + 0.5 * window_m, 0, s[-1]) - np.clip(s - 0.5 * window_m, 0, s[-1])
    return np.abs(hi - lo) / np.maximum(span, 1e-6)


def make_paths(
    polylines: list[np.ndarray],
    sizes: np.ndarray,
    desired_speed_mps: np.ndarray,
    ref_offset_m: np.ndarray | None = None,
    device: torch.device | str = 'cpu',
    lateral_accel_mps2: float = 2.0,
) -> Paths:
    """Pack polylines [P_i, 2] (P_i >= 2, no repeated points) into padded `Paths`.

    `lateral_accel_mps2` sets the curve speeds: v = sqrt(a_lat / curvature).
    """
    n = len(polylines)
    p_max = max((len(p) for p in polylines), default=2)
    xy = np.zeros((n, p_max, 2))
    s = np.zeros((n, p_max))
    length = np.zeros(n)
    vmax = np.full((n, p_max), 1e3)
    for i, p in enumerate(polylines):
        p = np.asarray(p, dtype=np.float64)
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        if len(p) < 2 or not (seg > 0).all():
            raise ValueError(f'path {i} needs >= 2 distinct consecutive points')
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        k = len(p)
        xy[i, :k], xy[i, k:] = p, p[-1]
        s[i, :k] = cum
        s[i, k:] = cum[-1] + 1e-3 * np.arange(1, p_max - k + 1)
        length[i] = cum[-1]
        kappa = polyline_curvature(p)
        vmax[i, :k] = np.sqrt(lateral_accel_mps2 / np.maximum(kappa, 1e-6))
        vmax[i, k:] = vmax[i, k - 1]
    off = np.zeros(n) if ref_offset_m is None else np.asarray(ref_offset_m, dtype=np.float64)

    def t(a: np.ndarray) -> Tensor:
        return torch.as_tensor(np.asarray(a, dtype=np.float64), device=device)

    return Paths(
        t(xy),
        t(s),
        t(length),
        t(np.asarray(sizes).reshape(n, 3)),
        t(np.asarray(desired_speed_mps).reshape(n)),
        t(off.reshape(n)),
        t(np.minimum(vmax, 1e3)),
    )


def path_pose(
    paths: Paths,
    s: Tensor,  # [B, N, ...] arc length [m]
    with_curve_speed: bool = False,
) -> tuple[Tensor, ...]:  # [B, N, ..., 2] point, [B, N, ...] heading (, speed)
    """Points and headings (and curve speeds) on each vehicle's path (clamped to its ends)."""
    b, n = s.shape[0], s.shape[1]
    rest = s.shape[2:]
    q = s.reshape(b, n, -1).permute(1, 0, 2).reshape(n, -1).contiguous()  # [N, B * M]
    p = paths.s.shape[1]
    k = (torch.searchsorted(paths.s, q, right=True) - 1).clamp(0, p - 2)  # [N, B * M]
    s0 = torch.gather(paths.s, 1, k)
    s1 = torch.gather(paths.s, 1, k + 1)
    u = ((q - s0) / (s1 - s0)).clamp(0.0, 1.0)
    x0 = torch.gather(paths.xy[..., 0], 1, k)
    y0 = torch.gather(paths.xy[..., 1], 1, k)
    x1 = torch.gather(paths.xy[..., 0], 1, k + 1)
    y1 = torch.gather(paths.xy[..., 1], 1, k + 1)
    xy = torch.stack([x0 + u * (x1 - x0), y0 + u * (y1 - y0)], dim=-1)  # [N, B * M, 2]
    yaw = torch.atan2(y1 - y0, x1 - x0)
    xy = xy.reshape(n, b, -1, 2).permute(1, 0, 2, 3).reshape(b, n, *rest, 2)
    yaw = yaw.reshape(n, b, -1).permute(1, 0, 2).reshape(b, n, *rest)
    if not with_curve_speed:
        return xy, yaw
    v0 = torch.gather(paths.curve_speed_mps, 1, k)
    v1 = torch.gather(paths.curve_speed_mps, 1, k + 1)
    v = (v0 + u * (v1 - v0)).reshape(n, b, -1).permute(1, 0, 2).reshape(b, n, *rest)
    return xy, yaw, v


def path_boxes(
    paths: Paths,
    s: Tensor,  # [B, N]
) -> Tensor:  # [B, N, 5] (cx, cy, length, width, yaw)
    """Footprint boxes of vehicles at arc lengths s on their paths."""
    xy, yaw = path_pose(paths, s)
    off = paths.ref_offset_m[None]
    cx = xy[..., 0] + off * torch.cos(yaw)
    cy = xy[..., 1] + off * torch.sin(yaw)
    size = paths.size[None].expand(s.shape[0], -1, -1)
    return torch.stack([cx, cy, size[..., 0], size[..., 1], yaw], dim=-1)


class Leaders(NamedTuple):
    """What lies ahead of each path vehicle, each [B, N].

    Attributes:
        gap_m: Bumper gap to the nearest vehicle in the corridor (inf: none) [m].
        speed_mps: That vehicle's speed along the path [m/s].
        speed_cap_mps: Highest speed from which every curve in the corridor can be reached
            at the comfortable deceleration, min over samples of sqrt(v_c^2 + 2 b sigma).
    """

    gap_m: Tensor
    speed_mps: Tensor
    speed_cap_mps: Tensor


def find_leaders(
    paths: Paths,
    s: Tensor,  # [B, N]
    valid: Tensor,  # [B, N] bool
    boxes: Tensor,  # [B, M, 5] every obstacle vehicle (the N first, then extra)
    speeds: Tensor,  # [B, M]
    obstacle_valid: Tensor,  # [B, M] bool
    params: IdmParams,
) -> Leaders:
    """Corridor leader of every path vehicle (see the module docstring)."""
    b, n = s.shape
    m = boxes.shape[1]
    dev, dt = s.device, s.dtype
    sigma = torch.linspace(
        0.0, params.lookahead_m, params.lookahead_samples, device=dev, dtype=dt
    )  # [S]
    centre_s = s + paths.ref_offset_m[None]
    pts, head, v_curve = path_pose(paths, centre_s[..., None] + sigma, True)  # [B, N, S, ..]
    cap = torch.sqrt(v_curve * v_curve + 2.0 * params.comfort_decel_mps2 * sigma).amin(-1)
    c, si = torch.cos(boxes[..., 4]), torch.sin(boxes[..., 4])
    half_axis = (0.5 * (boxes[..., 2] - boxes[..., 3])).clamp_min(0.0)  # [B, M]
    ax = (c * half_axis)[:, None, :, None]  # [B, 1, M, 1]
    ay = (si * half_axis)[:, None, :, None]
    bx, by = boxes[:, None, :, 0, None], boxes[:, None, :, 1, None]  # [B, 1, M, 1]
    # Capsule axis points at lambda = -1, 0, 1.
    axis_pts = ((bx - ax, by - ay), (bx, by), (bx + ax, by + ay))
    reach = (
        0.5 * (paths.size[None, :, 1, None] + boxes[:, None, :, 3]) + params.lateral_margin_m
    )  # [B, N, M]
    not_self = ~torch.eye(n, m, dtype=torch.bool, device=dev)
    ok = valid[:, :, None] & obstacle_valid[:, None, :] & not_self[None]  # [B, N, M]
    # Eagerly, the [B, N, M, S] pair tests run on chunks of path vehicles of under ATen's
    # parallel grain: each op stays on one thread, so a busy CPU cannot stall it on a
    # worker. Compiled, they fuse into one kernel (and chunk bounds would fix the shapes).
    if torch.compiler.is_compiling():
        chunks = [slice(None)]
    else:
        rows = max(1, _PAIR_CHUNK // max(b * m * sigma.shape[0], 1))
        chunks = [slice(n0, n0 + rows) for n0 in range(0, max(n, 1), rows)]
    gaps, leads, firsts_k = [], [], []
    for rs in chunks:
        px = pts[:, rs, None, :, 0]  # [B, r, 1, S]
        py = pts[:, rs, None, :, 1]
        d2 = None
        for cx, cy in axis_pts:
            dx, dy = px - cx, py - cy
            e2 = dx * dx + dy * dy  # [B, r, M, S]
            d2 = e2 if d2 is None else torch.minimum(d2, e2)
        # The nearest of the three: sqrt of the smallest square (sqrt is monotone, exact).
        hit = (torch.sqrt(d2) < reach[:, rs, :, None]) & ok[:, rs, :, None]
        first = torch.where(hit, sigma, math.inf).amin(-1)  # [B, r, M]
        j = first.argmin(-1)  # [B, r] (the first minimum)
        # The leader's first sample in the corridor (0 when none: argmax of all-False).
        hit_j = torch.gather(hit, 2, j[:, :, None, None].expand(-1, -1, 1, hit.shape[-1]))
        gaps.append(first.amin(-1))
        leads.append(j)
        firsts_k.append(hit_j[:, :, 0].to(torch.uint8).argmax(-1))
    gap, j, k_lead = (torch.cat(t, 1) if len(t) > 1 else t[0] for t in (gaps, leads, firsts_k))
    h_lead = torch.gather(head, 2, k_lead[..., None])[..., 0]
    yaw_j = torch.gather(boxes[..., 4], 1, j)
    v_j = torch.gather(speeds, 1, j)
    v_along = v_j * torch.cos(yaw_j - h_lead)
    gap = gap - 0.5 * paths.size[None, :, 0]
    return Leaders(gap, torch.where(torch.isfinite(gap), v_along, 0.0), cap)


# Elements of one [B, n, M, S] pair-test chunk in `find_leaders` (ATen's parallel grain).
_PAIR_CHUNK = 32_768


def idm_step(
    paths: Paths,
    s: Tensor,  # [B, N]
    speed: Tensor,  # [B, N]
    valid: Tensor,  # [B, N] bool
    leaders: Leaders,
    params: IdmParams,
    dt_s: float,
) -> tuple[Tensor, Tensor, Tensor]:  # s, speed, valid, each [B, N]
    """Integrate the IDM for one step; vehicles past their path's end become invalid."""
    h = dt_s / params.substeps
    v0 = torch.minimum(paths.desired_speed_mps[None], leaders.speed_cap_mps).clamp_min(0.1)
    root = 2.0 * math.sqrt(params.max_accel_mps2 * params.comfort_decel_mps2)
    gap, v_lead = leaders.gap_m, leaders.speed_mps
    has = torch.isfinite(gap)
    gap = torch.where(has, gap, 1e9)
    v, x = speed, s
    lead_dx = v_lead.clamp_min(0.0) * h  # the leader's advance per sub-step (held)
    for _ in range(params.substeps):
        s_star = params.min_gap_m + (v * params.headway_s + v * (v - v_lead) / root).clamp_min(0.0)
        inter = torch.where(has, (s_star / gap.clamp_min(0.1)) ** 2, 0.0)
        a = params.max_accel_mps2 * (1.0 - (v / v0) ** params.exponent - inter)
        a = a.clamp(-params.max_decel_mps2, params.max_accel_mps2)
        v_new = (v + a * h).clamp_min(0.0)
        dx = 0.5 * (v + v_new) * h
        gap = gap - dx + lead_dx
        x = x + dx
        v = v_new
    x = torch.where(valid, x, s)
    v = torch.where(valid, v, speed)
    still = valid & (x + paths.ref_offset_m[None] < paths.length_m[None] - 0.5)
    return x, v, still


def hidden_pose(n: int, like: Tensor) -> Tensor:  # [B, n, 3]
    """Where invalid agents are parked: far outside any map (never collides)."""
    out = torch.zeros(like.shape[0], n, 3, dtype=like.dtype, device=like.device)
    out[..., 0] = 1e6 + 100.0 * torch.arange(n, dtype=like.dtype, device=like.device)
    return out
