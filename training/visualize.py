"""Pictures of an episode: a bird's-eye view, the six-camera grid and an MP4 of both.

    python -m training.visualize --seed 3 --out artifacts/vis/seed3  # the expert on scene 3:
                                                # bev.png, cameras.png, episode.mp4
    episode = episode_arrays_from_trace(scenario, trace)   # or EpisodeArrays(...) by hand
    bev = bev_image(episode, map_arrays(scenario.road_map), 'seed 3  expert  route_complete')
    grid = camera_grid(sim.render_rgb8(state, rig), rig.names, 'step 12')
    with EpisodeVideo('episode.mp4', episode, map_arrays(scenario.road_map), 'seed 3') as v:
        v.add_frame(images, t_index)                        # once per step, in order

Every drawing function takes plain numpy arrays in the world frame (the map frame, x east,
y north, metres), so an episode recorded over ROS (ego odometry, detections per frame and
the route of an MCAP; `episode_arrays_from_log`, `track_boxes`, `boxes_ego_to_world`) is
drawn exactly like one driven in-process (`episode_arrays_from_trace`).

Colours: every image returned here is H x W x 3 uint8 in OpenCV's BGR order, ready for
`cv2.imwrite` and `cv2.VideoWriter`; camera images come in as RGB (what
`Simulator.render_rgb8` returns) and are converted.

The bird's-eye view is north up (world x to the right, y up), isotropic, fitted to the ego
path and the route ahead of the ego start with a margin (`fit_view`). It draws, bottom to
top: the drivable area (its union's outline as the road edge), dashed lane centrelines
(junction connectors are not dashed), static obstacles, the route (a thick magenta band,
a colour the speed map never takes), the agents' faint trails and their boxes at one time,
the ego path coloured by speed (`cv2.COLORMAP_TURBO` over `BevConfig.speed_range_mps`,
shown as a colour bar in m/s in the footer, with a scale bar and a legend), the ego box
(white with a magenta outline), and a red X with a label where the episode failed. A title
bar on top carries the caller's text (scene, method, outcome, stats).

The video (`EpisodeVideo`): each frame is the camera grid with the bird's-eye view at that
step below it (path so far, agents and ego now), by default in a window that follows the
ego (`VideoConfig.follow_m`). The sim steps at 0.5 s, so real time is 2 steps per second;
each step is written `frames_per_step` (2) times at 4 fps, since some players handle 2 fps
streams badly. The codec is 'mp4v' (MPEG-4 part 2), which this OpenCV build (FFmpeg
backend) writes and reads back; 'avc1' (H.264) is not available in it, and 'vp09' in an MP4
also works and plays in web browsers.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

from gsdrive_msgs_py.core import CAMERA_NAMES, nuscenes_rig
from gsdrive_msgs_py.core.geometry import arc_length
from gsdrive_sim.core.drive import EpisodeTrace, expert_driver, run_episodes
from gsdrive_sim.core.dynamics import VehicleParams
from gsdrive_sim.core.road_map import RoadMap, box_corners
from gsdrive_sim.core.scenario import Scenario, make_scenario
from gsdrive_sim.core.sim import SimConfig, Simulator
from training.driving_metrics import EpisodeLog

logger = logging.getLogger(__name__)

Color = tuple[int, int, int]  # BGR

# The 2 x 3 camera grid: front row left to right, then the back row as seen facing forward.
GRID_LAYOUT: tuple[tuple[str, ...], ...] = (('front_left', 'front', 'front_right'),
                                            ('back_left', 'back', 'back_right'))

# Colours (BGR).
BACKGROUND: Color = (38, 34, 32)
ROAD: Color = (78, 74, 72)
ROAD_EDGE: Color = (170, 170, 170)
LANE_LINE: Color = (120, 150, 160)
OBSTACLE: Color = (105, 95, 90)
ROUTE: Color = (220, 60, 220)
AGENT: Color = (215, 205, 190)
AGENT_TRAIL: Color = (170, 160, 150)
EGO_FILL: Color = (255, 255, 255)
EGO_EDGE: Color = ROUTE
FAILURE: Color = (0, 0, 255)
GOAL: Color = (80, 200, 80)
BAR: Color = (24, 22, 20)
TEXT: Color = (235, 235, 235)
TEXT_DIM: Color = (170, 170, 170)

# The events that fail an episode (`gsdrive_sim.core.sim.EPISODE_EVENTS`) -> marker label.
FAILURE_LABELS: dict[str, str] = {
    'collided_dynamic': 'collision', 'collided_static': 'collision (static)',
    'off_road': 'off road', 'deviated': 'off route', 'wrong_way': 'wrong way',
}

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_SHIFT = 4  # sub-pixel bits of the cv2 drawing calls
_ONE = 1 << _SHIFT
_NICE_M = (1, 2, 5, 10, 20, 25, 50, 100, 200, 500, 1000)


# --- inputs -----------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class MapArrays:
    """The static layer of a bird's-eye view (world frame, metres).

    Attributes:
        drivable_polygons: Simple polygons [V_i, 2] whose union is the drivable area.
        lane_centrelines: Lane centrelines [P_i, 2] (driving direction).
        lane_in_junction: [L] bool, True for connector lanes inside junctions (not dashed).
        obstacle_boxes: [O, 5] static obstacles (cx, cy, length, width, yaw).
    """

    drivable_polygons: tuple[np.ndarray, ...]
    lane_centrelines: tuple[np.ndarray, ...] = ()
    lane_in_junction: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    obstacle_boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))

    def __post_init__(self) -> None:
        polys = tuple(np.asarray(p, dtype=np.float64) for p in self.drivable_polygons)
        for i, p in enumerate(polys):
            if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
                raise ValueError(f'drivable polygon {i} must be [V >= 3, 2], got {list(p.shape)}')
        lanes = tuple(np.asarray(c, dtype=np.float64) for c in self.lane_centrelines)
        for i, c in enumerate(lanes):
            if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 2:
                raise ValueError(f'lane centreline {i} must be [P >= 2, 2], got '
                                 f'{list(c.shape)}')
        junction = np.asarray(self.lane_in_junction, dtype=bool).reshape(-1)
        if junction.size == 0:
            junction = np.zeros(len(lanes), dtype=bool)
        if junction.shape != (len(lanes),):
            raise ValueError(f'lane_in_junction must be [{len(lanes)}], got '
                             f'{list(junction.shape)}')
        obs = np.asarray(self.obstacle_boxes, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] != 5:
            raise ValueError(f'obstacle_boxes must be [O, 5], got {list(obs.shape)}')
        object.__setattr__(self, 'drivable_polygons', polys)
        object.__setattr__(self, 'lane_centrelines', lanes)
        object.__setattr__(self, 'lane_in_junction', junction)
        object.__setattr__(self, 'obstacle_boxes', obs)


@dataclass(frozen=True)
class BevEvent:
    """Where an episode failed, for a marker.

    Attributes:
        label: Text next to the marker ('collision', 'off road', ...).
        xy_m: World position of the marker [m].
        t_index: Sample index at which it happened (agents are drawn then by default).
    """

    label: str
    xy_m: tuple[float, float]
    t_index: int


@dataclass(frozen=True, eq=False)
class EpisodeArrays:
    """One episode for drawing: T samples at the step rate, world frame.

    Attributes:
        ego_xy_m: [T, 2] rear-axle position (what odometry and `EpisodeTrace` hold).
        ego_yaw_rad: [T] heading.
        speed_mps: [T] signed speed (the path's colour).
        route_xy: [R, 2] the route polyline, R >= 2.
        agent_boxes: [T, A, 5] agent footprints (cx, cy, length, width, yaw) per sample, or
            None (no agents drawn).
        agent_valid: [T, A] bool, which boxes exist (None: all of them).
        event: The failure marker, or None.
        goal_xy_m: Where the route counts as complete (a green flag), or None.
        ego_size_m: (length, width) of the ego box [m].
        ego_box_offset_m: Rear axle to the box centre along the heading [m].
        dt_s: Sample spacing [s] (for the video's clock).
    """

    ego_xy_m: np.ndarray  # [T, 2]
    ego_yaw_rad: np.ndarray  # [T]
    speed_mps: np.ndarray  # [T]
    route_xy: np.ndarray  # [R, 2]
    agent_boxes: np.ndarray | None = None  # [T, A, 5]
    agent_valid: np.ndarray | None = None  # [T, A]
    event: BevEvent | None = None
    goal_xy_m: tuple[float, float] | None = None
    ego_size_m: tuple[float, float] = (VehicleParams().length_m, VehicleParams().width_m)
    ego_box_offset_m: float = VehicleParams().box_offset_m
    dt_s: float = 0.5

    def __post_init__(self) -> None:
        xy = np.asarray(self.ego_xy_m, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 1:
            raise ValueError(f'ego_xy_m must be [T >= 1, 2], got {list(xy.shape)}')
        n = xy.shape[0]
        yaw = np.asarray(self.ego_yaw_rad, dtype=np.float64).reshape(-1)
        speed = np.asarray(self.speed_mps, dtype=np.float64).reshape(-1)
        if yaw.shape != (n,) or speed.shape != (n,):
            raise ValueError(f'ego_yaw_rad and speed_mps must be [{n}], got '
                             f'{list(yaw.shape)} and {list(speed.shape)}')
        if not (np.isfinite(xy).all() and np.isfinite(yaw).all() and np.isfinite(speed).all()):
            raise ValueError('the ego path has NaN/inf')
        route = np.asarray(self.route_xy, dtype=np.float64)
        if route.ndim != 2 or route.shape[1] != 2 or route.shape[0] < 2:
            raise ValueError(f'route_xy must be [R >= 2, 2], got {list(route.shape)}')
        set_ = object.__setattr__
        set_(self, 'ego_xy_m', xy)
        set_(self, 'ego_yaw_rad', yaw)
        set_(self, 'speed_mps', speed)
        set_(self, 'route_xy', route)
        if self.agent_boxes is not None:
            boxes = np.asarray(self.agent_boxes, dtype=np.float64)
            if boxes.ndim != 3 or boxes.shape[0] != n or boxes.shape[2] != 5:
                raise ValueError(f'agent_boxes must be [{n}, A, 5], got {list(boxes.shape)}')
            valid = (np.ones(boxes.shape[:2], dtype=bool) if self.agent_valid is None
                     else np.asarray(self.agent_valid, dtype=bool))
            if valid.shape != boxes.shape[:2]:
                raise ValueError(f'agent_valid must be {list(boxes.shape[:2])}, got '
                                 f'{list(valid.shape)}')
            set_(self, 'agent_boxes', boxes)
            set_(self, 'agent_valid', valid & np.isfinite(boxes).all(-1))
        if self.event is not None and not 0 <= self.event.t_index < n:
            raise ValueError(f'event t_index {self.event.t_index} outside 0..{n - 1}')

    @property
    def num_steps(self) -> int:
        """Samples T."""
        return self.ego_xy_m.shape[0]

    def ego_box(self, t_index: int) -> np.ndarray:  # [5]
        """The ego footprint (cx, cy, length, width, yaw) at a sample."""
        x, y = self.ego_xy_m[t_index]
        yaw = float(self.ego_yaw_rad[t_index])
        off = self.ego_box_offset_m
        return np.array([x + off * math.cos(yaw), y + off * math.sin(yaw),
                         self.ego_size_m[0], self.ego_size_m[1], yaw])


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
        if not all(0 < lo <= hi for lo, hi in zip(self.min_size_px, self.max_size_px,
                                                  strict=True)):
            raise ValueError(f'need 0 < min_size_px <= max_size_px, got {self.min_size_px} '
                             f'and {self.max_size_px}')
        lo, hi = self.speed_range_mps
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f'speed_range_mps must be finite with lo < hi, got '
                             f'{self.speed_range_mps}')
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
        return np.stack([(xy[..., 0] - self.x0_m) * self.px_per_m,
                         (self.y0_m - xy[..., 1]) * self.px_per_m], axis=-1)

    def to_pixel(self, xy: np.ndarray) -> np.ndarray:  # [..., 2] world [m] -> [..., 2] int
        """The pixel (column, row) each world point falls in."""
        return np.round(self.to_px(xy)).astype(np.int64)


def fit_view(points_xy: np.ndarray,  # [N, 2] world [m]
             max_size_px: tuple[int, int], min_size_px: tuple[int, int],
             margin_m: float) -> BevView:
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
    return BevView(float(centre[0] - 0.5 * (w - 1) / scale),
                   float(centre[1] + 0.5 * (h - 1) / scale), scale, w, h)


def follow_view(centre_xy: np.ndarray,  # [2] world [m]
                width_m: float, size_px: tuple[int, int]) -> BevView:
    """A view of `width_m` metres across, centred on a point (the video's ego window)."""
    w, h = size_px
    scale = (w - 1) / width_m
    return BevView(float(centre_xy[0] - 0.5 * (w - 1) / scale),
                   float(centre_xy[1] + 0.5 * (h - 1) / scale), scale, w, h)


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


def speed_colors(speed_mps: np.ndarray,  # [N]
                 speed_range_mps: tuple[float, float]) -> np.ndarray:  # [N, 3] uint8 BGR
    """Turbo colour map of speeds clipped to the range (blue slow, red fast)."""
    lo, hi = speed_range_mps
    u = np.clip((np.asarray(speed_mps, dtype=np.float64) - lo) / (hi - lo), 0.0, 1.0)
    return _LUT[np.round(u * 255.0).astype(np.int64)]


# --- drawing primitives -----------------------------------------------------------------------


def _fixed(px: np.ndarray) -> np.ndarray:  # [..., 2] float -> int32 with _SHIFT bits
    return np.round(np.asarray(px) * _ONE).astype(np.int32)


def _polyline(img: np.ndarray, px: np.ndarray, color: Color, thickness: int,
              closed: bool = False) -> None:
    cv2.polylines(img, [_fixed(px)], closed, color, thickness, cv2.LINE_AA, _SHIFT)


def _boxes(img: np.ndarray, view: BevView, boxes: np.ndarray,  # [N, 5]
           fill: Color, edge: Color | None = None, heading: bool = True) -> None:
    """Filled oriented boxes, an outline and a tick from the centre to the front edge."""
    if boxes.shape[0] == 0:
        return
    corners = view.to_px(box_corners(boxes[:, :2], boxes[:, 2], boxes[:, 3], boxes[:, 4]))
    for quad, box in zip(corners, boxes, strict=True):
        cv2.fillPoly(img, [_fixed(quad)], fill, cv2.LINE_AA, _SHIFT)
        if edge is not None:
            _polyline(img, quad, edge, 1, closed=True)
        if heading:
            front = 0.5 * (quad[0] + quad[3])
            centre = view.to_px(box[:2])
            _polyline(img, np.stack([centre, front]), edge or BACKGROUND, 1)


def _dashes(c: np.ndarray,  # [P, 2] px
            dash_px: float, gap_px: float) -> list[np.ndarray]:  # pieces [k, 2]
    """Cut a polyline into dashes of `dash_px` with `gap_px` between."""
    s = arc_length(c)
    pieces = []
    for start in np.arange(0.0, s[-1], dash_px + gap_px):
        inner = (s > start) & (s < start + dash_px)
        at = np.concatenate([[start], s[inner], [min(start + dash_px, s[-1])]])
        pieces.append(np.stack([np.interp(at, s, c[:, 0]), np.interp(at, s, c[:, 1])], 1))
    return pieces


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float, color: Color,
          thickness: int = 1) -> None:
    cv2.putText(img, text, org, _FONT, scale, color, thickness, cv2.LINE_AA)


def _label(img: np.ndarray, text: str, org: tuple[int, int], scale: float, color: Color,
           thickness: int = 1, pad: int = 3) -> None:
    """Text on a filled dark box; `org` is the box's top-left corner."""
    (tw, th), base = cv2.getTextSize(text, _FONT, scale, thickness)
    x, y = org
    cv2.rectangle(img, (x, y), (x + tw + 2 * pad, y + th + base + 2 * pad), BAR, -1)
    _text(img, text, (x + pad, y + pad + th), scale, color, thickness)


def _text_width(text: str, scale: float, thickness: int = 1) -> int:
    return cv2.getTextSize(text, _FONT, scale, thickness)[0][0]


def _wrap(text: str, width_px: int, scale: float) -> list[str]:
    """Lines of `text` (split at newlines, then at spaces) that fit `width_px`."""
    lines = []
    for para in text.split('\n'):
        line = ''
        for word in para.split(' '):
            trial = word if not line else f'{line} {word}'
            if line and _text_width(trial, scale) > width_px:
                lines.append(line)
                line = word
            else:
                line = trial
        lines.append(line)
    return lines


def _even(img: np.ndarray) -> np.ndarray:
    """Pad the bottom / right edge by a row / column so both sizes are even (codecs)."""
    h, w = img.shape[:2]
    return np.pad(img, ((0, h % 2), (0, w % 2), (0, 0)), mode='edge')


# --- the bird's-eye view: layers --------------------------------------------------------------


def draw_map(img: np.ndarray, view: BevView, map_: MapArrays) -> None:
    """Drivable area, its outline, dashed lane centrelines and static obstacles, in place."""
    mask = np.zeros(img.shape[:2], dtype=np.uint8)
    for poly in map_.drivable_polygons:
        cv2.fillPoly(mask, [_fixed(view.to_px(poly))], 255, cv2.LINE_8, _SHIFT)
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
        cv2.polylines(img, [_fixed(p) for p in pieces], False, LANE_LINE, 1, cv2.LINE_AA,
                      _SHIFT)
    _boxes(img, view, map_.obstacle_boxes, OBSTACLE, heading=False)


def draw_route(img: np.ndarray, view: BevView, route_xy: np.ndarray,  # [R, 2]
               config: BevConfig = BevConfig(), goal_xy_m: tuple[float, float] | None = None,
               ) -> None:
    """The route as a thick band of `ROUTE`, and a goal flag, in place."""
    width = max(config.path_width_px + 4, int(round(config.route_width_m * view.px_per_m)))
    _polyline(img, view.to_px(route_xy), ROUTE, width)
    if goal_xy_m is not None:
        c, r = view.to_px(np.asarray(goal_xy_m))
        pole = (int(round(c)), int(round(r)))
        cv2.line(img, pole, (pole[0], pole[1] - 18), TEXT, 2, cv2.LINE_AA)
        flag = np.array([[pole[0], pole[1] - 18], [pole[0] + 12, pole[1] - 14],
                         [pole[0], pole[1] - 10]], dtype=np.int32)
        cv2.fillPoly(img, [flag], GOAL, cv2.LINE_AA)
        _label(img, 'goal', (pole[0] + 14, pole[1] - 26), 0.45, GOAL)


def draw_agents(img: np.ndarray, view: BevView, episode: EpisodeArrays, t_index: int,
                trails: bool = True) -> None:
    """Agent boxes at `t_index` and (optionally) their centres over 0..t_index, in place."""
    if episode.agent_boxes is None:
        return
    boxes, valid = episode.agent_boxes, episode.agent_valid
    assert valid is not None
    if trails and t_index > 0:
        for a in range(boxes.shape[1]):
            ok = valid[:t_index + 1, a]
            if ok.sum() >= 2:
                _polyline(img, view.to_px(boxes[:t_index + 1, a, :2][ok]), AGENT_TRAIL, 1)
    now = valid[t_index]
    _boxes(img, view, boxes[t_index, now], AGENT, BACKGROUND)


def draw_ego(img: np.ndarray, view: BevView, episode: EpisodeArrays, t_index: int,
             config: BevConfig = BevConfig()) -> None:
    """The ego path over 0..t_index coloured by speed, and the ego box at t_index, in place."""
    px = view.to_px(episode.ego_xy_m[:t_index + 1])
    colors = speed_colors(episode.speed_mps[:t_index + 1], config.speed_range_mps)
    for k in range(px.shape[0] - 1):
        color = tuple(int(v) for v in (0.5 * (colors[k].astype(np.float64)
                                              + colors[k + 1])).round())
        _polyline(img, px[k:k + 2], color, config.path_width_px)
    if px.shape[0] == 1:
        c = tuple(int(v) for v in colors[0])
        cv2.circle(img, tuple(int(v) for v in np.round(px[0] * _ONE)),
                   config.path_width_px * _ONE, c, -1, cv2.LINE_AA, _SHIFT)
    _boxes(img, view, episode.ego_box(t_index)[None], EGO_FILL, EGO_EDGE)


def draw_event(img: np.ndarray, view: BevView, event: BevEvent) -> None:
    """A red X with a white outline at the event, and its label, in place."""
    c, r = (int(v) for v in view.to_pixel(np.asarray(event.xy_m)))
    arm = 9
    for color, thick in ((TEXT, 6), (FAILURE, 3)):
        cv2.line(img, (c - arm, r - arm), (c + arm, r + arm), color, thick, cv2.LINE_AA)
        cv2.line(img, (c - arm, r + arm), (c + arm, r - arm), color, thick, cv2.LINE_AA)
    scale, pad = 0.6, 3
    (tw, th), base = cv2.getTextSize(event.label, _FONT, scale, 2)
    box_w, box_h = tw + 2 * pad, th + base + 2 * pad
    x = c + arm + 6 if c + arm + 6 + box_w < img.shape[1] else c - arm - 6 - box_w
    y = r - arm - box_h if r - arm - box_h >= 0 else r + arm
    _label(img, event.label, (x, y), scale, FAILURE, 2, pad)


# --- the bird's-eye view: bars ----------------------------------------------------------------


def title_bar(text: str, width_px: int, scale: float = 0.55) -> np.ndarray:  # [h, W, 3]
    """A dark bar with `text` in lines that fit (newlines and word wrap)."""
    lines = _wrap(text, width_px - 16, scale)
    step = int(round(34 * scale)) + 4
    bar = np.full((step * len(lines) + 10, width_px, 3), BAR, dtype=np.uint8)
    for i, line in enumerate(lines):
        _text(bar, line, (8, 6 + step * (i + 1) - 6), scale, TEXT)
    return bar


def _scale_bar_m(px_per_m: float, max_px: float) -> float:
    fits = [m for m in _NICE_M if m * px_per_m <= max_px]
    return float(fits[-1] if fits else _NICE_M[0])


def footer_bar(view: BevView, width_px: int, config: BevConfig = BevConfig(),
               ) -> np.ndarray:  # [44, W, 3]
    """Speed colour bar [m/s], legend swatches and a metres scale bar."""
    bar = np.full((44, width_px, 3), BAR, dtype=np.uint8)
    lo, hi = config.speed_range_mps
    x0, cb_w = 10, min(200, max(100, width_px // 5))
    ramp = speed_colors(np.linspace(lo, hi, cb_w), config.speed_range_mps)
    bar[8:20, x0:x0 + cb_w] = ramp[None]
    step = _scale_bar_m(1.0, (hi - lo) / 2.0)
    for v in np.arange(lo, hi + 1e-9, step):
        c = x0 + int(round((v - lo) / (hi - lo) * (cb_w - 1)))
        cv2.line(bar, (c, 20), (c, 24), TEXT_DIM, 1)
        label = f'{v:g}'
        _text(bar, label, (min(c - _text_width(label, 0.4) // 2, width_px - 10), 37), 0.4,
              TEXT_DIM)
    x = x0 + cb_w + 14
    _text(bar, 'ego speed [m/s]', (x, 20), 0.42, TEXT)
    x += _text_width('ego speed [m/s]', 0.42) + 18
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
        _text(bar, name, (x + 28, 21), 0.42, TEXT)
        x += 28 + _text_width(name, 0.42) + 16
    length_m = _scale_bar_m(view.px_per_m, min(120.0, 0.2 * width_px))
    length_px = int(round(length_m * view.px_per_m))
    right = width_px - 12
    cv2.line(bar, (right - length_px, 16), (right, 16), TEXT, 2)
    for c in (right - length_px, right):
        cv2.line(bar, (c, 11), (c, 21), TEXT, 2)
    label = f'{length_m:g} m'
    _text(bar, label, (right - length_px // 2 - _text_width(label, 0.42) // 2, 37), 0.42,
          TEXT)
    return bar


# --- the bird's-eye view ----------------------------------------------------------------------


def render_bev(episode: EpisodeArrays, map_: MapArrays | None, view: BevView, t_index: int,
               agents_t_index: int | None = None, config: BevConfig = BevConfig(),
               background: np.ndarray | None = None) -> np.ndarray:  # [h, w, 3] BGR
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
    img = (render_background(episode, map_, view, config) if background is None
           else background.copy())
    draw_agents(img, view, episode, agents_t, config.trails)
    draw_ego(img, view, episode, t_index, config)
    if episode.event is not None and episode.event.t_index <= t_index:
        draw_event(img, view, episode.event)
    return img


def render_background(episode: EpisodeArrays, map_: MapArrays | None, view: BevView,
                      config: BevConfig = BevConfig()) -> np.ndarray:  # [h, w, 3] BGR
    """What does not change over an episode: the map, the route and the goal."""
    img = np.empty((view.height_px, view.width_px, 3), dtype=np.uint8)
    img[:] = BACKGROUND
    if map_ is not None:
        draw_map(img, view, map_)
    draw_route(img, view, episode.route_xy, config, episode.goal_xy_m)
    return img


def bev_image(episode: EpisodeArrays, map_: MapArrays | None, title: str,
              config: BevConfig = BevConfig(), t_index: int | None = None,
              agents_t_index: int | None = None) -> np.ndarray:  # [H, W, 3] uint8 BGR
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
        agents_t_index = (episode.event.t_index if episode.event is not None
                          and episode.event.t_index <= t else t)
    body = render_bev(episode, map_, view, t, agents_t_index, config)
    return np.concatenate([title_bar(title, view.width_px), body,
                           footer_bar(view, view.width_px, config)])


def bev_layout(episode: EpisodeArrays, title: str, config: BevConfig = BevConfig(),
               ) -> tuple[BevView, int]:
    """The view of `bev_image`'s map area and its first row in the image."""
    view = episode_view(episode, config)
    return view, title_bar(title, view.width_px).shape[0]


# --- the camera grid --------------------------------------------------------------------------


def camera_grid(images: Mapping[str, np.ndarray] | Sequence[np.ndarray] | np.ndarray,
                names: Sequence[str] = CAMERA_NAMES, caption: str = '',
                tile_size: tuple[int, int] | None = None) -> np.ndarray:  # [H, W, 3] BGR
    """The six cameras in a 2 x 3 grid (`GRID_LAYOUT`), each labelled, over a caption bar.

    Args:
        images: [H, W, 3] uint8 RGB images: a dict by camera name, or a sequence / [N, H, W,
            3] array in the order of `names` (`Simulator.render_rgb8` gives [N_cam, H, W, 3]
            in the rig's order). A camera of the layout that is missing gets a dark tile.
        names: Camera names of a sequence's images (default `CAMERA_NAMES`).
        caption: Text of the bar below the grid ('' : no bar).
        tile_size: Resize every image to (width, height) [px] (default: the first image's
            size; images of different sizes are resized to it).

    Returns:
        [2 * (h + 2) (+ caption bar), 3 * (w + 2), 3] uint8 BGR, one pixel of border around
        every tile.
    """
    if isinstance(images, Mapping):
        by_name = {str(k): np.asarray(v) for k, v in images.items()}
    else:
        seq = list(images)
        if len(seq) != len(names):
            raise ValueError(f'{len(seq)} images but {len(names)} names')
        by_name = {str(n): np.asarray(im) for n, im in zip(names, seq, strict=True)}
    for name, im in by_name.items():
        if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
            raise ValueError(f'camera {name!r}: expected [H, W, 3] uint8, got '
                             f'{list(im.shape)} {im.dtype}')
    if not by_name:
        raise ValueError('camera_grid needs at least one image')
    first = next(iter(by_name.values()))
    w, h = tile_size if tile_size is not None else (first.shape[1], first.shape[0])
    scale = max(0.4, min(1.0, h / 360.0))
    rows = []
    for row in GRID_LAYOUT:
        tiles = []
        for name in row:
            if name in by_name:
                tile = cv2.cvtColor(by_name[name], cv2.COLOR_RGB2BGR)
                if tile.shape[:2] != (h, w):
                    tile = cv2.resize(tile, (w, h), interpolation=cv2.INTER_AREA)
                label = name
            else:
                tile = np.full((h, w, 3), BAR, dtype=np.uint8)
                label = f'{name} (no image)'
            _label(tile, label, (0, 0), scale, TEXT, 1, 4)
            tiles.append(np.pad(tile, ((1, 1), (1, 1), (0, 0))))
        rows.append(np.concatenate(tiles, axis=1))
    grid = np.concatenate(rows, axis=0)
    if caption:
        grid = np.concatenate([grid, title_bar(caption, grid.shape[1], 0.5)])
    return grid


def grid_cell(index: int, names: Sequence[str], tile_size: tuple[int, int],
              ) -> tuple[int, int, int, int]:
    """Where camera `names[index]` lands in `camera_grid`: (row0, col0, row1, col1) [px]."""
    name = names[index]
    w, h = tile_size
    for r, row in enumerate(GRID_LAYOUT):
        if name in row:
            c = row.index(name)
            return r * (h + 2) + 1, c * (w + 2) + 1, r * (h + 2) + 1 + h, c * (w + 2) + 1 + w
    raise ValueError(f'camera {name!r} is not in the grid layout {GRID_LAYOUT}')


# --- the video --------------------------------------------------------------------------------


@dataclass(frozen=True)
class VideoConfig:
    """How an episode video is written.

    Attributes:
        steps_per_s: Sim steps shown per second of playback (2: real time at 0.5 s a step).
        frames_per_step: Frames written per step (container rate steps_per_s x this: 4 fps
            by default, which players handle better than 2).
        fourcc: OpenCV codec tag ('mp4v' works in this build; see the module docstring).
        follow_m: Width of a bird's-eye window that follows the ego [m] (None: the whole
            episode's fitted view, fixed).
        bev_aspect: Height / width of the bird's-eye panel (its width is the grid's).
        bev: Looks of the bird's-eye panel.
    """

    steps_per_s: float = 2.0
    frames_per_step: int = 2
    fourcc: str = 'mp4v'
    follow_m: float | None = 80.0
    bev_aspect: float = 0.5
    bev: BevConfig = field(default_factory=lambda: BevConfig(margin_m=15.0))

    def __post_init__(self) -> None:
        if not (self.steps_per_s > 0 and self.frames_per_step >= 1):
            raise ValueError('steps_per_s must be > 0 and frames_per_step >= 1')
        if len(self.fourcc) != 4:
            raise ValueError(f'fourcc must be 4 characters, got {self.fourcc!r}')
        if self.follow_m is not None and not self.follow_m > 0:
            raise ValueError(f'follow_m must be > 0 or None, got {self.follow_m}')
        if not 0.1 <= self.bev_aspect <= 2.0:
            raise ValueError(f'bev_aspect must be in [0.1, 2], got {self.bev_aspect}')

    @property
    def fps(self) -> float:
        """Frame rate of the container."""
        return self.steps_per_s * self.frames_per_step


class EpisodeVideo:
    """An MP4 of one episode, written a frame at a time (`add_frame(images, t_index)`).

    Each frame is the camera grid above the bird's-eye view at that step. The episode's
    arrays (small) are given up front; the camera images (large) come one step at a time,
    so nothing but the current frame is held. The writer opens on the first frame (its size
    is the grid's); every later frame must have the same camera image size.

    Args:
        path: The .mp4 to write.
        episode: The ego path, route, agents and failure marker of the whole episode.
        map_: The road map's layer, or None.
        title: First line of the title bar (a caption with the step, time and speed follows).
        config: Rate, codec and layout.
    """

    def __init__(self, path: str | Path, episode: EpisodeArrays, map_: MapArrays | None,
                 title: str, config: VideoConfig = VideoConfig()) -> None:
        self.path = Path(path)
        self.episode = episode
        self.map = map_
        self.title = title
        self.config = config
        self.frames_written = 0
        self.frame_size: tuple[int, int] | None = None  # (width, height)
        self._writer: cv2.VideoWriter | None = None
        self._fixed: tuple[BevView, np.ndarray] | None = None  # fixed view, background

    def __enter__(self) -> EpisodeVideo:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def frame(self, images: Mapping[str, np.ndarray] | Sequence[np.ndarray] | np.ndarray
              | None, t_index: int, names: Sequence[str] = CAMERA_NAMES,
              caption: str | None = None) -> np.ndarray:  # [H, W, 3] uint8 BGR, even sizes
        """One frame: the camera grid (if images) above a title bar (the video's title, then
        the caption) and the bird's-eye view at t_index."""
        ep, cfg = self.episode, self.config
        if not 0 <= t_index < ep.num_steps:
            raise ValueError(f't_index {t_index} outside 0..{ep.num_steps - 1}')
        t_s = t_index * ep.dt_s
        text = caption if caption is not None else (
            f'step {t_index}  t = {t_s:.1f} s  v = {ep.speed_mps[t_index]:.1f} m/s')
        parts = [] if images is None else [camera_grid(images, names)]
        width = parts[0].shape[1] if parts else cfg.bev.max_size_px[0]
        head = title_bar(f'{self.title}\n{text}', width)
        foot_h = 44
        map_h = max(64, int(round(width * cfg.bev_aspect)) - head.shape[0] - foot_h)
        view, background = self._frame_view(t_index, (width, map_h))
        body = render_bev(ep, self.map, view, t_index, None, cfg.bev, background)
        parts += [head, body, footer_bar(view, width, cfg.bev)]
        return _even(np.concatenate(parts))

    def _frame_view(self, t_index: int, size_px: tuple[int, int],
                    ) -> tuple[BevView, np.ndarray | None]:
        """The bird's-eye view of a frame, and its background when it can be reused."""
        cfg, ep = self.config, self.episode
        if cfg.follow_m is None:
            if self._fixed is None or (self._fixed[0].width_px,
                                       self._fixed[0].height_px) != size_px:
                view = episode_view(ep, replace(cfg.bev, max_size_px=size_px,
                                                min_size_px=size_px))
                self._fixed = view, render_background(ep, self.map, view, cfg.bev)
            return self._fixed
        yaw = float(ep.ego_yaw_rad[t_index])
        ahead = cfg.follow_m / 6.0
        centre = ep.ego_xy_m[t_index] + ahead * np.array([math.cos(yaw), math.sin(yaw)])
        return follow_view(centre, cfg.follow_m, size_px), None

    def add_frame(self, images: Mapping[str, np.ndarray] | Sequence[np.ndarray] | np.ndarray
                  | None, t_index: int, names: Sequence[str] = CAMERA_NAMES,
                  caption: str | None = None) -> None:
        """Write the frame of step t_index (`frames_per_step` times).

        Args:
            images: The step's camera images (see `camera_grid`), or None (bird's-eye only).
            t_index: Sample index of the episode arrays.
            names: Camera names of a sequence's images.
            caption: Second line of the title bar (default: step, time and speed).
        """
        img = self.frame(images, t_index, names, caption)
        size = (img.shape[1], img.shape[0])
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*self.config.fourcc),
                                     self.config.fps, size)
            if not writer.isOpened():
                raise ValueError(f'OpenCV cannot write {self.path} with fourcc '
                                 f'{self.config.fourcc!r}')
            self._writer, self.frame_size = writer, size
        elif size != self.frame_size:
            raise ValueError(f'frame of step {t_index} is {size[0]}x{size[1]}, the video '
                             f'{self.frame_size[0]}x{self.frame_size[1]}')
        for _ in range(self.config.frames_per_step):
            self._writer.write(img)
        self.frames_written += self.config.frames_per_step

    def close(self) -> None:
        """Finish the file (idempotent)."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None


# --- from the simulator and from logs ---------------------------------------------------------


def map_arrays(road_map: RoadMap) -> MapArrays:
    """The drawable layer of a road map."""
    obs = road_map.obstacles
    return MapArrays(
        drivable_polygons=road_map.drivable_polygons,
        lane_centrelines=tuple(ln.centreline for ln in road_map.lanes),
        lane_in_junction=np.array([ln.in_junction for ln in road_map.lanes], dtype=bool),
        obstacle_boxes=np.stack([obs[:, 0], obs[:, 1], obs[:, 3], obs[:, 4], obs[:, 6]],
                                axis=1).reshape(-1, 5))


def scenario_agent_boxes(scenario: Scenario, t_indices: np.ndarray,  # [T] int
                         ) -> tuple[np.ndarray, np.ndarray]:  # [T, A, 5], [T, A] bool
    """The agents' logged boxes at sim steps (clamped to the log's length).

    This is where the log-replay simulator puts them. With reactive agents the simulator
    moves them off the log, and `EpisodeTrace` does not keep agent states: the boxes drawn
    from a trace are then still the log's.
    """
    t = np.clip(np.asarray(t_indices, dtype=np.int64), 0, scenario.log_steps)
    pose = scenario.log_pose[t]  # [T, A, 3]
    sizes = np.broadcast_to(scenario.agent_sizes[None, :, :2], pose.shape[:2] + (2,))
    boxes = np.concatenate([pose[..., :2], sizes, pose[..., 2:3]], axis=-1)
    return boxes, scenario.log_valid[t].astype(bool)


def failure_event(outcome: str, episode: EpisodeArrays, t_index: int,
                  map_: MapArrays | None = None, road_map: RoadMap | None = None,
                  ) -> BevEvent | None:
    """The marker of a failed episode (None for 'route_complete', 'time_limit', ...).

    It sits between the ego box and the nearest agent (a collision) or obstacle (a static
    collision), on the ego corners off the road (off road, when `road_map` is given), else
    at the ego box centre, at sample t_index.
    """
    label = FAILURE_LABELS.get(outcome)
    if label is None:
        return None
    box = episode.ego_box(t_index)
    xy = box[:2]
    others = None
    if outcome == 'collided_dynamic' and episode.agent_boxes is not None:
        assert episode.agent_valid is not None
        others = episode.agent_boxes[t_index, episode.agent_valid[t_index], :2]
    elif outcome == 'collided_static' and map_ is not None:
        others = map_.obstacle_boxes[:, :2]
    if others is not None and others.shape[0]:
        near = others[np.argmin(np.linalg.norm(others - xy, axis=1))]
        if np.linalg.norm(near - xy) < 10.0:
            xy = 0.5 * (xy + near)
    if outcome == 'off_road' and road_map is not None:
        corners = box_corners(box[None, :2], box[None, 2], box[None, 3], box[None, 4])[0]
        off = ~road_map.is_drivable(corners)
        if off.any():
            xy = corners[off].mean(0)
    return BevEvent(label, (float(xy[0]), float(xy[1])), int(t_index))


def episode_arrays_from_trace(scenario: Scenario, trace: EpisodeTrace) -> EpisodeArrays:
    """A simulated episode as drawing arrays: the trace's ego, the scenario's agents.

    `EpisodeTrace` keeps the ego and not the agents, so the agent boxes are the scenario's
    log at the trace's steps (exact for log replay; for reactive agents the boxes shown are
    the log's, not where the simulator moved them). The failure marker comes from the
    trace's outcome at its last sample; the goal flag is the route at `goal_s_m`.
    """
    n = trace.t_s.shape[0]
    boxes, valid = scenario_agent_boxes(scenario, np.arange(n))
    route = np.asarray(trace.route_xy, dtype=np.float64)
    s = scenario.route_s_m
    goal = (float(np.interp(scenario.goal_s_m, s, route[:, 0])),
            float(np.interp(scenario.goal_s_m, s, route[:, 1])))
    veh = scenario.config.vehicle
    dt = float(trace.t_s[1] - trace.t_s[0]) if n > 1 else 0.5
    episode = EpisodeArrays(
        ego_xy_m=np.stack([trace.x_m, trace.y_m], axis=1), ego_yaw_rad=trace.yaw_rad,
        speed_mps=trace.speed_mps, route_xy=route, agent_boxes=boxes, agent_valid=valid,
        goal_xy_m=goal, ego_size_m=(veh.length_m, veh.width_m),
        ego_box_offset_m=veh.box_offset_m, dt_s=dt)
    event = failure_event(trace.outcome, episode, n - 1, map_arrays(scenario.road_map),
                          scenario.road_map)
    return replace(episode, event=event)


def episode_arrays_from_log(log: EpisodeLog, route_xy: np.ndarray | None = None,
                            agent_boxes: np.ndarray | None = None,
                            agent_valid: np.ndarray | None = None,
                            vehicle: VehicleParams | None = None) -> EpisodeArrays:
    """An `EpisodeLog` (e.g. `episode_log_from_mcap`) as drawing arrays.

    Args:
        log: The ego's samples and events.
        route_xy: [R, 2] the route (default the log's).
        agent_boxes: [T, A, 5] world boxes per sample (`track_boxes`), or None.
        agent_valid: [T, A] bool.
        vehicle: The ego's box (default `VehicleParams()`).

    The failure marker is at the ego box after the first transition that collided or left
    the road (the log's `off_road` may include leaving the route).
    """
    route = log.route_xy if route_xy is None else route_xy
    vehicle = VehicleParams() if vehicle is None else vehicle
    if route is None:
        raise ValueError('the log has no route: pass route_xy')
    n = log.t_s.shape[0]
    episode = EpisodeArrays(
        ego_xy_m=np.stack([log.x_m, log.y_m], axis=1), ego_yaw_rad=log.yaw_rad,
        speed_mps=log.speed_mps, route_xy=route, agent_boxes=agent_boxes,
        agent_valid=agent_valid, ego_size_m=(vehicle.length_m, vehicle.width_m),
        ego_box_offset_m=vehicle.box_offset_m,
        dt_s=float(np.median(np.diff(log.t_s))) if n > 1 else 0.5)
    for name, outcome in (('collided', 'collided_dynamic'), ('off_road', 'off_road')):
        flags = getattr(log, name)
        if flags is not None and flags.ndim == 1 and flags.any():
            t = int(np.argmax(flags)) + 1
            return replace(episode, event=failure_event(outcome, episode, t))
    return episode


def boxes_ego_to_world(center_xy_m: np.ndarray,  # [N, 2] ego frame
                       size_lw_m: np.ndarray,  # [N, 2] (length, width)
                       yaw_rad: np.ndarray,  # [N] ego frame
                       ego_xy_m: np.ndarray,  # [2] world, rear axle
                       ego_yaw_rad: float) -> np.ndarray:  # [N, 5] world boxes
    """Detections (ego frame) as world footprints (cx, cy, length, width, yaw)."""
    c, s = math.cos(ego_yaw_rad), math.sin(ego_yaw_rad)
    p = np.asarray(center_xy_m, dtype=np.float64).reshape(-1, 2)
    x = ego_xy_m[0] + c * p[:, 0] - s * p[:, 1]
    y = ego_xy_m[1] + s * p[:, 0] + c * p[:, 1]
    lw = np.asarray(size_lw_m, dtype=np.float64).reshape(-1, 2)
    return np.stack([x, y, lw[:, 0], lw[:, 1], np.asarray(yaw_rad).reshape(-1) + ego_yaw_rad],
                    axis=1)


def track_boxes(frames: Sequence[tuple[np.ndarray, np.ndarray]],  # T x ([N_t], [N_t, 5])
                ) -> tuple[np.ndarray, np.ndarray]:  # [T, A, 5], [T, A] bool
    """Per-frame detections (track ids, world boxes) as one array per track id.

    Tracks are the sorted union of the ids; a track absent from a frame is invalid there.
    """
    ids = sorted({int(i) for track_ids, _ in frames for i in np.asarray(track_ids).ravel()})
    col = {tid: k for k, tid in enumerate(ids)}
    boxes = np.full((len(frames), len(ids), 5), np.nan)
    valid = np.zeros((len(frames), len(ids)), dtype=bool)
    for t, (track_ids, b) in enumerate(frames):
        b = np.asarray(b, dtype=np.float64).reshape(-1, 5)
        for tid, row in zip(np.asarray(track_ids).ravel(), b, strict=True):
            boxes[t, col[int(tid)]] = row
            valid[t, col[int(tid)]] = True
    return boxes, valid


def trace_title(scenario: Scenario, trace: EpisodeTrace, method: str) -> str:
    """A title line: scene, method, outcome and the numbers success depends on."""
    s = scenario.route_s_m
    route = trace.route_xy
    start = int(np.argmin(np.linalg.norm(route - [trace.x_m[0], trace.y_m[0]], axis=1)))
    end = int(np.argmin(np.linalg.norm(route - [trace.x_m[-1], trace.y_m[-1]], axis=1)))
    goal = scenario.goal_s_m - s[start]
    progress = s[end] - s[start]
    return (f'seed {scenario.seed}  |  {method}  |  {trace.outcome}  |  '
            f'{trace.t_s.shape[0] - 1} steps ({trace.t_s[-1]:.1f} s of '
            f'{scenario.time_limit_steps * (trace.t_s[1] - trace.t_s[0]):.0f})  |  '
            f'progress {progress:.0f} / {goal:.0f} m  |  mean speed '
            f'{trace.speed_mps.mean():.1f} m/s  |  return {trace.episode_return:.2f}')


def bev_from_trace(scenario: Scenario, trace: EpisodeTrace, title: str,
                   config: BevConfig = BevConfig()) -> np.ndarray:  # [H, W, 3] uint8 BGR
    """`bev_image` of a simulated episode (`episode_arrays_from_trace`: agents from the log)."""
    return bev_image(episode_arrays_from_trace(scenario, trace), map_arrays(scenario.road_map),
                     title, config)


# --- command line -----------------------------------------------------------------------------


def main() -> None:
    p = argparse.ArgumentParser(description='Drive the expert on a scenario and write '
                                'bev.png, cameras.png and episode.mp4.')
    p.add_argument('--seed', type=int, default=3, help='scenario seed')
    p.add_argument('--out', type=Path, required=True, help='output folder')
    p.add_argument('--max-steps', type=int, default=40)
    p.add_argument('--width', type=int, default=320, help='camera image width [px]')
    p.add_argument('--height', type=int, default=180, help='camera image height [px]')
    p.add_argument('--n-gaussians', type=int, default=50_000)
    p.add_argument('--backend', default='auto')
    p.add_argument('--no-video', action='store_true', help='skip the (rendered) MP4')
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format='%(message)s')
    args.out.mkdir(parents=True, exist_ok=True)
    scenario = make_scenario(args.seed)
    sim = Simulator(scenario, SimConfig(scene_n_gaussians=args.n_gaussians))
    trace = run_episodes(sim, expert_driver, max_steps=args.max_steps)[0]
    episode = episode_arrays_from_trace(scenario, trace)
    map_ = map_arrays(scenario.road_map)
    title = trace_title(scenario, trace, 'expert')
    t0 = time.perf_counter()
    cv2.imwrite(str(args.out / 'bev.png'), bev_image(episode, map_, title))
    logger.info('bev.png in %.3f s', time.perf_counter() - t0)
    rig = nuscenes_rig(args.width, args.height)
    # The render-free run fixed the episode; replaying its steps (deterministic) renders it.
    state = sim.reset(trace.seed)
    video = None if args.no_video else EpisodeVideo(args.out / 'episode.mp4', episode, map_,
                                                    title)
    last = trace.t_s.shape[0] - 1
    t_render = t_draw = 0.0
    for t in range(last + 1):
        if video is not None or t == last:
            t1 = time.perf_counter()
            images = sim.render_rgb8(state, rig, 0, args.backend)
            t_render += time.perf_counter() - t1
            t1 = time.perf_counter()
            if video is not None:
                video.add_frame(images, t, rig.names)
            if t == last:
                grid = camera_grid(images, rig.names, f'{title}\nstep {t}  t = '
                                   f'{trace.t_s[t]:.1f} s')
                cv2.imwrite(str(args.out / 'cameras.png'), grid)
            t_draw += time.perf_counter() - t1
        if t < last:
            state, _ = sim.step(state, expert_driver(sim, state))
    if video is not None:
        video.close()
    logger.info('%s\nrender %.1f s, draw + encode %.2f s -> %s', title, t_render, t_draw,
                args.out)


if __name__ == '__main__':
    main()
