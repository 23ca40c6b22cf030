"""Route geometry of the simulator: the route polyline as tensors, the ego's projection on it
(arc length, segment), its lateral and heading offsets, and points and headings at arc
lengths.

The projection follows the ego along the route: it searches only the segments near the
previous arc length ([s - window / 4, s + window], `SimConfig.route_window_m`), so a route
that passes near itself does not make the progress jump. The arithmetic is the contract's
(`gsdrive_msgs_py.core.geometry_torch`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from gsdrive_msgs_py.core.geometry_torch import (
    polyline_point,
    project_to_polyline,
    segment_at,
    wrap_angle,
)

_DTYPE = torch.float64


@dataclass(frozen=True, eq=False)
class RouteLine:
    """A route polyline of R vertices as tensors (world frame).

    Attributes:
        xy: [R, 2] vertices [m].
        a: [R - 1, 2] segment starts.
        d: [R - 1, 2] segment vectors.
        len2: [R - 1] squared segment lengths (>= 1e-12).
        len: [R - 1] segment lengths.
        seg_s: [R - 1] arc length of each segment's start.
        s: [R] arc length of each vertex.
    """

    xy: Tensor
    a: Tensor
    d: Tensor
    len2: Tensor
    len: Tensor
    seg_s: Tensor
    s: Tensor

    @staticmethod
    def from_polyline(
        route_xy: np.ndarray,  # [R, 2]
        route_s_m: np.ndarray,  # [R]
        device: torch.device,
    ) -> RouteLine:
        def t(a: np.ndarray) -> Tensor:
            return torch.as_tensor(np.ascontiguousarray(a), dtype=_DTYPE, device=device)

        d = np.diff(route_xy, axis=0)
        len2 = t(np.maximum((d * d).sum(1), 1e-12))
        return RouteLine(
            xy=t(route_xy),
            a=t(route_xy[:-1]),
            d=t(d),
            len2=len2,
            len=torch.sqrt(len2),
            seg_s=t(route_s_m[:-1]),
            s=t(route_s_m),
        )


def project_route_segment(
    line: RouteLine,
    xy: Tensor,  # [B, 2] world [m]
    prev_s: Tensor,  # [B] the previous arc length [m]
    window_m: float,
) -> tuple[Tensor, Tensor]:  # s [B] [m], segment [B] long
    """Nearest route point among segments near the previous arc length, with the index of
    the segment it lies on."""
    return project_to_polyline(
        xy, line.a, line.d, line.len2, line.len, line.seg_s, prev_s, 0.25 * window_m, window_m
    )


def route_offsets(
    line: RouteLine,
    xy: Tensor,  # [B, 2] world [m]
    yaw: Tensor,  # [B]
    route_s: Tensor,  # [B] the ego's route arc length
    seg: Tensor,  # [B] long, the route segment it projects on
) -> tuple[Tensor, Tensor]:  # lateral [B] [m], heading error [B]
    """Signed lateral offset (left positive) from the route at `route_s`, and the ego
    heading minus the route's there, wrapped to [-pi, pi)."""
    d = line.d[seg]  # [B, 2]
    t = d / line.len[seg][:, None]
    rel = xy - (line.a[seg] + (route_s - line.seg_s[seg])[:, None] * t)
    lateral = t[:, 0] * rel[:, 1] - t[:, 1] * rel[:, 0]
    return lateral, wrap_angle(yaw - torch.atan2(d[:, 1], d[:, 0]))


def route_point(
    line: RouteLine,
    s: Tensor,  # [...] route arc length [m]
) -> Tensor:  # [..., 2] world [m]
    """The route point at arc length s (clamped to the route's ends)."""
    return polyline_point(s, line.s, line.xy)


def route_heading(
    line: RouteLine,
    s: Tensor,  # [B] route arc length [m]
) -> Tensor:  # [B] [rad]
    """The heading of the route segment at arc length s (the end segments beyond the ends)."""
    d = line.d[segment_at(s, line.s)]  # [B, 2]
    return torch.atan2(d[:, 1], d[:, 0])
