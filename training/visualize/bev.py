"""The bird's-eye view: north up, isotropic, fitted to the ego path and the route ahead.

`bev_image` draws, bottom to top, the drivable area and its road edge, dashed lane
centrelines, static obstacles, the route, the agents' trails and boxes, the ego path
coloured by speed, the ego box and the failure marker, between a title bar and a footer
(speed colour bar, legend, scale bar). The package docstring (`training.visualize`) has
the details of the look.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from gsdrive_msgs_py.core.geometry import arc_length
from gsdrive_sim.core.drive import EpisodeTrace
from gsdrive_sim.core.road_map import box_corners
from gsdrive_sim.core.scenario import Scenario
from training.visualize.draw import (
    AGENT,
    AGENT_TRAIL,
    BACKGROUND,
    BAR,
    EGO_EDGE,
    EGO_FILL,
    FAILURE,
    FONT,
    GOAL,
    LANE_LINE,
    OBSTACLE,
    ONE,
    ROAD,
    ROAD_EDGE,
    ROUTE,
    SHIFT,
    TEXT,
    TEXT_DIM,
    Color,
    fixed_px,
    polyline,
    put_label,
    put_text,
    text_width,
    title_bar,
)
from training.visualize.episode import (
    BevEvent,
    EpisodeArrays,
    MapArrays,
    episode_arrays_from_trace,
    map_arrays,
)

_NICE_M = (1, 2, 5, 10, 20, 25, 50, 100, 200, 500, 1000)


@dataclass(frozen=True)
class BevConfig:
    """How a bird's-eye view looks.

    Attributes:
        max_size_px: Largest (width, height) of the map area [px]; the scale is the largest
            that fits the view's extent into it.
        min_size_px: Smallest (width, height) of the map area [px] (the view's extent grows
            to fill it).
        margin_m: Space around the fitted points [m].
        speed_range_mps: Speeds mapped to the two ends of the colour map [m/s].
        path_width_px: Thickness of the ego path [px].
        route_width_m: Width of the route band [m] (at least `path_width_px + 4` px).
        trails: Draw the agents' past centres as faint lines.
    """

    max_size_px: tuple[int, int] = (1200, 1000)
    min_size_px: tuple[int, int] = (720, 360)
    margin_m: float = 12.0
    speed_range_mps: tuple[float, float] = (0.0, 15.0)
    path_width_px: int = 3
    route_width_m: float = 1.6
    trails: bool = True

    def __post_init__(self) -> None:
        if not all(
            0 < lo <= hi for lo, hi in zip(self.min_size_px, self.max_size_px, strict=True)
        ):
            raise ValueError(
                f'need 0 < min_size_px <= max_size_px, got {self.min_size_px} '
                f'and {self.max_size_px}'
            )
        lo, hi = self.speed_range_mps
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(
                f'speed_range_mps must be finite with lo < hi, got {self.speed_range_mps}'
            )
        if not (self.margin_m >= 0 and self.route_width_m > 0 and self.path_width_px >= 1):
            raise ValueError('margin_m must be >= 0, route_width_m > 0, path_width_px >= 1')


# --- the world-to-pixel transform -------------------------------------------------------------


@dataclass(frozen=True)
class BevView:
    """North-up isotropic map from the world (x right, y up) to pixels (column, row).

    Pixel (c, r) is centred on the continuous coordinate (c, r) of `to_px`.

    Attributes:
        x0_m: World x at column 0.
        y0_m: World y at row 0 (the top edge).
        px_per_m: Scale [px/m].
        width_px, height_px: Size of the map area [px].
    """

    x0_m: float
    y0_m: float
    px_per_m: float
    width_px: int
    height_px: int

    def to_px(self, xy: np.ndarray) -> np.ndarray:  # [..., 2] world [m] -> [..., 2] (col, row)
        """Continuous pixel coordinates (column, row) of world points."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack(
            [(xy[..., 0] - self.x0_m) * self.px_per_m, (self.y0_m - xy[..., 1]) * self.px_per_m],
            axis=-1,
        )

    def to_pixel(self, xy: np.ndarray) -> np.ndarray:  # [..., 2] world [m] -> [..., 2] int
        """The pixel (column, row) each world point falls in."""
        return np.round(self.to_px(xy)).astype(np.int64)


def fit_view(
    points_xy: np.ndarray,  # [N, 2] world [m]
    max_size_px: tuple[int, int],
    min_size_px: tuple[int, int],
    margin_m: float,
) -> BevView:
    """The view that shows every point with a margin at the largest scale that fits.

    The map area is at most `max_size_px` (width, height) and at least `min_size_px`; the
    points' box is centred in it.
    """
    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(1)]
    if pts.shape[0] == 0:
        raise ValueError('fit_view needs at least one finite point')
    lo, hi = pts.min(0) - margin_m, pts.max(0) + margin_m
    span = np.maximum(hi - lo, 1.0)
    scale = float(min(max_size_px[0] / span[0], max_size_px[1] / span[1]))
    w = int(min(max(math.ceil(span[0] * scale), min_size_px[0]), max_size_px[0]))
    h = int(min(max(math.ceil(span[1] * scale), min_size_px[1]), max_size_px[1]))
    centre = 0.5 * (lo + hi)
    return BevView(
        float(centre[0] - 0.5 * (w - 1) / scale),
        float(centre[1] + 0.5 * (h - 1) / scale),
        scale,
        w,
        h,
    )


def follow_view(
    centre_xy: np.ndarray,  # [2] world [m]
    width_m: float,
    size_px: tuple[int, int],
) -> BevView:
    """A view of `width_m` metres across, centred on a point (the video's ego window)."""
    w, h = size_px
    scale = (w - 1) / width_m
    return BevView(
        float(centre_xy[0] - 0.5 * (w - 1) / scale),
        float(centre_xy[1] + 0.5 * (h - 1) / scale),
        scale,
        w,
        h,
    )


def episode_view(episode: EpisodeArrays, config: BevConfig = BevConfig()) -> BevView:
    """`fit_view` of the ego path and the route from the ego's start on."""
    route = episode.route_xy
    start = int(np.argmin(np.linalg.norm(route - episode.ego_xy_m[0], axis=1)))
    pts = np.concatenate([episode.ego_xy_m, route[start:]])
    return fit_view(pts, config.max_size_px, config.min_size_px, config.margin_m)


# --- colours ----------------------------------------------------------------------------------


def _turbo_lut() -> np.ndarray:  # [256, 3] uint8 BGR
    return cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0]


_LUT = _turbo_lut()


def speed_colors(
    speed_mps: np.ndarray,  # [N]
    speed_range_mps: tuple[float, float],
) -> np.ndarray:  # [N, 3] uint8 BGR
    """Turbo colour map of speeds clipped to the range (blue slow, red fast)."""
    lo, hi = speed_range_mps
    u = np.clip((np.asarray(speed_mps, dtype=np.float64) - lo) / (hi - lo), 0.0, 1.0)
    return _LUT[np.round(u * 255.0).astype(np.int64)]


# --- drawing primitives of the map ----------------------------------------------------------


def _boxes(
    img: np.ndarray,
    view: BevView,
    boxes: np.ndarray,  # [N, 5]
    fill: Color,
    edge: Color | None = None,
    heading: bool = True,
) -> None:
    """Filled oriented boxes, an outline and a tick from the centre to the front edge."""
    if boxes.shape[0] == 0:
        return
    corners = view.to_px(box_corners(boxes[:, :2], boxes[:, 2], boxes[:, 3], boxes[:, 4]))
    for quad, box in zip(corners, boxes, strict=True):
        cv2.fillPoly(img, [fixed_px(quad)], fill, cv2.LINE_AA, SHIFT)
        if edge is not None:
            polyline(img, quad, edge, 1, closed=True)
        if heading:
            front = 0.5 * (quad[0] + quad[3])
            centre = view.to_px(box[:2])
            polyline(img, np.stack([centre, front]), edge or BACKGROUND, 1)


def _dashes(
    c: np.ndarray,  # [P, 2] px
    dash_px: float,
    gap_px: float,
) -> list[np.ndarray]:  # pieces [k, 2]
    """Cut a polyline into dashes of `dash_px` with `gap_px` between."""
    s = arc_length(c)
    pieces = []
    for start in np.arange(0.0, s[-1], dash_px + gap_px):
        inner = (s > start) & (s < start + dash_px)
        at = np.concatenate([[start], s[inner], [min(start + dash_px, s[-1])]])
        pieces.append(np.stack([np.interp(at, s, c[:, 0]), np.interp(at, s, c[:, 1])], 1))
    return pieces


# --- the bird's-eye view: layers --------------------------------------------------------------


def draw_map(img: np.ndarray, view: BevView, map_: MapArrays) -> None:
    """Drivable area, its outline, dashed lane centrelines and static obstacles, in place."""
    mask = np.zeros(img.shape[:2], dtype=np.uint8)
    for poly in map_.drivable_polygons:
        cv2.fillPoly(mask, [fixed_px(view.to_px(poly))], 255, cv2.LINE_8, SHIFT)
    # Closing fills the hairline seams between polygons that share an edge.
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    img[mask > 0] = ROAD
    contours, _ = cv2.findContours(mask, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, contours, -1, ROAD_EDGE, 1, cv2.LINE_AA)
    dash, gap = max(4.0, 3.0 * view.px_per_m), max(4.0, 4.0 * view.px_per_m)
    pieces = []
    for c, junction in zip(map_.lane_centrelines, map_.lane_in_junction, strict=True):
        if not junction:
            pieces += _dashes(view.to_px(c), dash, gap)
    if pieces:
        cv2.polylines(img, [fixed_px(p) for p in pieces], False, LANE_LINE, 1, cv2.LINE_AA, SHIFT)
    _boxes(img, view, map_.obstacle_boxes, OBSTACLE, heading=False)


def draw_route(
    img: np.ndarray,
    view: BevView,
    route_xy: np.ndarray,  # [R, 2]
    config: BevConfig = BevConfig(),
    goal_xy_m: tuple[float, float] | None = None,
) -> None:
    """The route as a thick band of `ROUTE`, and a goal flag, in place."""
    width = max(config.path_width_px + 4, int(round(config.route_width_m * view.px_per_m)))
    polyline(img, view.to_px(route_xy), ROUTE, width)
    if goal_xy_m is not None:
        c, r = view.to_px(np.asarray(goal_xy_m))
        pole = (int(round(c)), int(round(r)))
        cv2.line(img, pole, (pole[0], pole[1] - 18), TEXT, 2, cv2.LINE_AA)
        flag = np.array(
            [[pole[0], pole[1] - 18], [pole[0] + 12, pole[1] - 14], [pole[0], pole[1] - 10]],
            dtype=np.int32,
        )
        cv2.fillPoly(img, [flag], GOAL, cv2.LINE_AA)
        put_label(img, 'goal', (pole[0] + 14, pole[1] - 26), 0.45, GOAL)


def draw_agents(
    img: np.ndarray, view: BevView, episode: EpisodeArrays, t_index: int, trails: bool = True
) -> None:
    """Agent boxes at `t_index` and (optionally) their centres over 0..t_index, in place."""
    if episode.agent_boxes is None:
        return
    boxes, valid = episode.agent_boxes, episode.agent_valid
    assert valid is not None
    if trails and t_index > 0:
        for a in range(boxes.shape[1]):
            ok = valid[: t_index + 1, a]
            if ok.sum() >= 2:
                polyline(img, view.to_px(boxes[: t_index + 1, a, :2][ok]), AGENT_TRAIL, 1)
    now = valid[t_index]
    _boxes(img, view, boxes[t_index, now], AGENT, BACKGROUND)


def draw_ego(
    img: np.ndarray,
    view: BevView,
    episode: EpisodeArrays,
    t_index: int,
    config: BevConfig = BevConfig(),
) -> None:
    """The ego path over 0..t_index coloured by speed, and the ego box at t_index, in place."""
    px = view.to_px(episode.ego_xy_m[: t_index + 1])
    colors = speed_colors(episode.speed_mps[: t_index + 1], config.speed_range_mps)
    for k in range(px.shape[0] - 1):
        color = tuple(
            int(v) for v in (0.5 * (colors[k].astype(np.float64) + colors[k + 1])).round()
        )
        polyline(img, px[k : k + 2], color, config.path_width_px)
    if px.shape[0] == 1:
        c = tuple(int(v) for v in colors[0])
        cv2.circle(
            img,
            tuple(int(v) for v in np.round(px[0] * ONE)),
            config.path_width_px * ONE,
            c,
            -1,
            cv2.LINE_AA,
            SHIFT,
        )
    _boxes(img, view, episode.ego_box(t_index)[None], EGO_FILL, EGO_EDGE)


def draw_event(img: np.ndarray, view: BevView, event: BevEvent) -> None:
    """A red X with a white outline at the event, and its label, in place."""
    c, r = (int(v) for v in view.to_pixel(np.asarray(event.xy_m)))
    arm = 9
    for color, thick in ((TEXT, 6), (FAILURE, 3)):
        cv2.line(img, (c - arm, r - arm), (c + arm, r + arm), color, thick, cv2.LINE_AA)
        cv2.line(img, (c - arm, r + arm), (c + arm, r - arm), color, thick, cv2.LINE_AA)
    scale, pad = 0.6, 3
    (tw, th), base = cv2.getTextSize(event.label, FONT, scale, 2)
    box_w, box_h = tw + 2 * pad, th + base + 2 * pad
    x = c + arm + 6 if c + arm + 6 + box_w < img.shape[1] else c - arm - 6 - box_w
    y = r - arm - box_h if r - arm - box_h >= 0 else r + arm
    put_label(img, event.label, (x, y), scale, FAILURE, 2, pad)


# --- the bird's-eye view: bars ----------------------------------------------------------------


def _scale_bar_m(px_per_m: float, max_px: float) -> float:
    fits = [m for m in _NICE_M if m * px_per_m <= max_px]
    return float(fits[-1] if fits else _NICE_M[0])


def footer_bar(
    view: BevView,
    width_px: int,
    config: BevConfig = BevConfig(),
) -> np.ndarray:  # [44, W, 3]
    """Speed colour bar [m/s], legend swatches and a metres scale bar."""
    bar = np.full((44, width_px, 3), BAR, dtype=np.uint8)
    lo, hi = config.speed_range_mps
    x0, cb_w = 10, min(200, max(100, width_px // 5))
    ramp = speed_colors(np.linspace(lo, hi, cb_w), config.speed_range_mps)
    bar[8:20, x0 : x0 + cb_w] = ramp[None]
    step = _scale_bar_m(1.0, (hi - lo) / 2.0)
    for v in np.arange(lo, hi + 1e-9, step):
        c = x0 + int(round((v - lo) / (hi - lo) * (cb_w - 1)))
        cv2.line(bar, (c, 20), (c, 24), TEXT_DIM, 1)
        label = f'{v:g}'
        put_text(
            bar, label, (min(c - text_width(label, 0.4) // 2, width_px - 10), 37), 0.4, TEXT_DIM
        )
    x = x0 + cb_w + 14
    put_text(bar, 'ego speed [m/s]', (x, 20), 0.42, TEXT)
    x += text_width('ego speed [m/s]', 0.42) + 18
    legend = (('route', ROUTE, 'line'), ('agents', AGENT, 'box'), ('ego', EGO_FILL, 'ego'))
    for name, color, kind in legend:
        if x + 70 > width_px - 140:
            break
        if kind == 'line':
            cv2.line(bar, (x, 16), (x + 22, 16), color, 5, cv2.LINE_AA)
        else:
            cv2.rectangle(bar, (x, 10), (x + 22, 22), color, -1)
            if kind == 'ego':
                cv2.rectangle(bar, (x, 10), (x + 22, 22), EGO_EDGE, 2)
        put_text(bar, name, (x + 28, 21), 0.42, TEXT)
        x += 28 + text_width(name, 0.42) + 16
    length_m = _scale_bar_m(view.px_per_m, min(120.0, 0.2 * width_px))
    length_px = int(round(length_m * view.px_per_m))
    right = width_px - 12
    cv2.line(bar, (right - length_px, 16), (right, 16), TEXT, 2)
    for c in (right - length_px, right):
        cv2.line(bar, (c, 11), (c, 21), TEXT, 2)
    label = f'{length_m:g} m'
    put_text(bar, label, (right - length_px // 2 - text_width(label, 0.42) // 2, 37), 0.42, TEXT)
    return bar


# --- the bird's-eye view ----------------------------------------------------------------------


def render_bev(
    episode: EpisodeArrays,
    map_: MapArrays | None,
    view: BevView,
    t_index: int,
    agents_t_index: int | None = None,
    config: BevConfig = BevConfig(),
    background: np.ndarray | None = None,
) -> np.ndarray:  # [h, w, 3] BGR
    """The map area of a bird's-eye view (no bars) at one sample.

    Args:
        episode: What to draw.
        map_: The static layer (None: a plain background).
        view: The world-to-pixel transform (`episode_view`, `follow_view`).
        t_index: The ego path is drawn over 0..t_index, the ego box at t_index.
        agents_t_index: When the agent boxes are drawn (default t_index).
        config: Looks.
        background: `render_background(episode, map_, view)` if already made (it is copied).

    Returns:
        [view.height_px, view.width_px, 3] uint8 BGR.
    """
    if not 0 <= t_index < episode.num_steps:
        raise ValueError(f't_index {t_index} outside 0..{episode.num_steps - 1}')
    agents_t = t_index if agents_t_index is None else agents_t_index
    if not 0 <= agents_t < episode.num_steps:
        raise ValueError(f'agents_t_index {agents_t} outside 0..{episode.num_steps - 1}')
    img = (
        render_background(episode, map_, view, config) if background is None else background.copy()
    )
    draw_agents(img, view, episode, agents_t, config.trails)
    draw_ego(img, view, episode, t_index, config)
    if episode.event is not None and episode.event.t_index <= t_index:
        draw_event(img, view, episode.event)
    return img


def render_background(
    episode: EpisodeArrays, map_: MapArrays | None, view: BevView, config: BevConfig = BevConfig()
) -> np.ndarray:  # [h, w, 3] BGR
    """What does not change over an episode: the map, the route and the goal."""
    img = np.empty((view.height_px, view.width_px, 3), dtype=np.uint8)
    img[:] = BACKGROUND
    if map_ is not None:
        draw_map(img, view, map_)
    draw_route(img, view, episode.route_xy, config, episode.goal_xy_m)
    return img


def bev_image(
    episode: EpisodeArrays,
    map_: MapArrays | None,
    title: str,
    config: BevConfig = BevConfig(),
    t_index: int | None = None,
    agents_t_index: int | None = None,
) -> np.ndarray:  # [H, W, 3] uint8 BGR
    """A bird's-eye view of one episode with a title bar and a footer (legend, scale).

    Args:
        episode: The ego path, route, agents and failure marker.
        map_: The road map's layer (`map_arrays`), or None.
        title: Text of the title bar (scene, method, outcome, stats; newlines allowed).
        config: Looks and size.
        t_index: Draw the ego up to this sample (default: the last).
        agents_t_index: When the agent boxes are drawn (default: the failure event's sample,
            else t_index).

    Returns:
        [H, W, 3] uint8 BGR (write it with cv2.imwrite). The map area lies below the title
        bar: `bev_layout` gives its view and row offset.
    """
    view, top = bev_layout(episode, title, config)
    t = episode.num_steps - 1 if t_index is None else t_index
    if agents_t_index is None:
        agents_t_index = (
            episode.event.t_index
            if episode.event is not None and episode.event.t_index <= t
            else t
        )
    body = render_bev(episode, map_, view, t, agents_t_index, config)
    return np.concatenate(
        [title_bar(title, view.width_px), body, footer_bar(view, view.width_px, config)]
    )


def bev_layout(
    episode: EpisodeArrays,
    title: str,
    config: BevConfig = BevConfig(),
) -> tuple[BevView, int]:
    """The view of `bev_image`'s map area and its first row in the image."""
    view = episode_view(episode, config)
    return view, title_bar(title, view.width_px).shape[0]


def bev_from_trace(
    scenario: Scenario, trace: EpisodeTrace, title: str, config: BevConfig = BevConfig()
) -> np.ndarray:  # [H, W, 3] uint8 BGR
    """`bev_image` of a simulated episode (`episode_arrays_from_trace`: agents from the log)."""
    return bev_image(
        episode_arrays_from_trace(scenario, trace), map_arrays(scenario.road_map), title, config
    )
