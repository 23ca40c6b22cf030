"""The pictures of `make demo`: bird's-eye view, camera grid and episode video."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from gsdrive_msgs_py.core import CAMERA_NAMES
from gsdrive_sim.core.drive import (
    EpisodeTrace,
    constant_velocity_driver,
    expert_driver,
    run_episodes,
)
from gsdrive_sim.core.scenario import Scenario, cached_scenario
from gsdrive_sim.core.sim import Simulator
from training.driving_metrics import EpisodeLog
from training.visualize import (
    BAR,
    FAILURE,
    GRID_LAYOUT,
    ROUTE,
    BevConfig,
    BevEvent,
    EpisodeArrays,
    EpisodeVideo,
    VideoConfig,
    bev_from_trace,
    bev_image,
    bev_layout,
    boxes_ego_to_world,
    camera_grid,
    episode_arrays_from_log,
    episode_arrays_from_trace,
    failure_event,
    fit_view,
    grid_cell,
    map_arrays,
    speed_colors,
    track_boxes,
)

SEED = 3  # a straight street; the expert completes its route in 20 steps
STEPS = 12


@pytest.fixture(scope='module')
def scenario() -> Scenario:
    return cached_scenario(SEED)


@pytest.fixture(scope='module')
def trace(scenario: Scenario) -> EpisodeTrace:
    return run_episodes(Simulator(scenario), expert_driver, max_steps=STEPS)[0]


@pytest.fixture(scope='module')
def episode(scenario: Scenario, trace: EpisodeTrace) -> EpisodeArrays:
    return episode_arrays_from_trace(scenario, trace)


def bare(episode: EpisodeArrays, **changes: object) -> EpisodeArrays:
    """The episode without agents or goal flag (nothing drawn over route and path)."""
    return dataclasses.replace(
        episode, agent_boxes=None, agent_valid=None, goal_xy_m=None, **changes
    )


def pixel(img: np.ndarray, top: int, px: np.ndarray) -> np.ndarray:  # [3] BGR
    c, r = np.round(px).astype(int)
    return img[top + r, c]


def test_trace_becomes_arrays(
    scenario: Scenario, trace: EpisodeTrace, episode: EpisodeArrays
) -> None:
    n = trace.t_s.shape[0]
    assert trace.outcome == 'max_steps' and n == STEPS + 1
    assert episode.num_steps == n and episode.event is None
    assert episode.agent_boxes.shape == (n, scenario.num_agents, 5)
    np.testing.assert_allclose(episode.agent_boxes[:, :, :2], scenario.log_pose[:n, :, :2])
    np.testing.assert_array_equal(episode.agent_valid, scenario.log_valid[:n])
    np.testing.assert_allclose(episode.ego_xy_m[:, 0], trace.x_m)


def test_bev_image_shape_and_dtype(
    scenario: Scenario, trace: EpisodeTrace, episode: EpisodeArrays
) -> None:
    img = bev_from_trace(scenario, trace, 'seed 3  expert')
    view, top = bev_layout(episode, 'seed 3  expert')
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.shape[1] == view.width_px
    assert img.shape[0] == top + view.height_px + 44
    cfg = BevConfig()
    assert cfg.min_size_px[0] <= view.width_px <= cfg.max_size_px[0]
    ok, png = cv2.imencode('.png', img)
    assert ok and png.size > 1000
    # Every ego sample lies inside the map area.
    px = view.to_px(episode.ego_xy_m)
    assert (
        (px >= 0).all() and (px[:, 0] < view.width_px).all() and (px[:, 1] < view.height_px).all()
    )


def test_fit_view_keeps_points_inside_with_margin() -> None:
    pts = np.array([[0.0, 0.0], [100.0, 20.0]])
    view = fit_view(pts, (1000, 800), (200, 200), 10.0)
    assert (view.width_px, view.height_px) == (1000, 334)  # 120 m x 40 m at 8.33 px/m
    px = view.to_px(pts)
    assert np.allclose(px[:, 0], [10.0 * view.px_per_m, 110.0 * view.px_per_m], atol=1.0)
    assert np.allclose(px[:, 1].mean(), 0.5 * (view.height_px - 1))
    assert px[0, 1] > px[1, 1]  # north up: larger y is higher in the image


def test_route_pixels_carry_the_route_colour(episode: EpisodeArrays) -> None:
    ep = bare(episode)
    img = bev_image(ep, None, 'route')
    view, top = bev_layout(ep, 'route')
    # Route points well ahead of (and behind) the ego's path, inside the view.
    d = np.linalg.norm(ep.route_xy[:, None] - ep.ego_xy_m[None], axis=2).min(1)
    px = view.to_px(ep.route_xy)
    inside = (
        (px[:, 0] > 2)
        & (px[:, 0] < view.width_px - 3)
        & (px[:, 1] > 2)
        & (px[:, 1] < view.height_px - 3)
    )
    far = np.flatnonzero((d > 8.0) & inside)
    assert far.size > 10
    for k in far:
        np.testing.assert_array_equal(pixel(img, top, px[k]), ROUTE)
    # And the route colour is not the background's away from the route.
    off = view.to_px(ep.route_xy[far[0]] + np.array([0.0, 6.0]))
    assert not np.array_equal(pixel(img, top, off), ROUTE)


def test_speed_colouring_differs_between_slow_and_fast(episode: EpisodeArrays) -> None:
    n = episode.num_steps
    speed = np.where(np.arange(n) < n // 2, 1.0, 14.0)
    ep = bare(episode, speed_mps=speed)
    img = bev_image(ep, None, 'speed')
    view, top = bev_layout(ep, 'speed')
    mid = view.to_px(0.5 * (ep.ego_xy_m[:-1] + ep.ego_xy_m[1:]))
    slow, fast = speed_colors(np.array([1.0, 14.0]), BevConfig().speed_range_mps)
    assert np.abs(slow.astype(int) - fast).sum() > 100
    for k in (1, 2, n // 2 - 2):
        np.testing.assert_array_equal(pixel(img, top, mid[k]), slow)
    for k in (n // 2 + 1, n - 4):
        np.testing.assert_array_equal(pixel(img, top, mid[k]), fast)
    # Slow is the blue end of the map, fast the red end (BGR).
    assert slow[0] > slow[2] and fast[2] > fast[0]


def test_failure_marker_drawn_only_with_an_event(episode: EpisodeArrays) -> None:
    t = 6
    xy = episode.ego_box(t)[:2]
    with_event = dataclasses.replace(episode, event=BevEvent('collision', tuple(xy), t))
    img = bev_image(with_event, None, 'x')
    view, top = bev_layout(with_event, 'x')
    np.testing.assert_array_equal(pixel(img, top, view.to_px(xy)), FAILURE)
    assert (img == FAILURE).all(-1).sum() > 60  # the X's strokes and the label
    plain = bev_image(episode, None, 'x')
    assert not (plain == FAILURE).all(-1).any()


def test_failed_episode_marks_the_collision(scenario: Scenario) -> None:
    sc = cached_scenario(5)
    trace = run_episodes(Simulator(sc), constant_velocity_driver, max_steps=30)[0]
    assert trace.outcome == 'collided_dynamic'
    ep = episode_arrays_from_trace(sc, trace)
    assert ep.event is not None and ep.event.label == 'collision'
    assert ep.event.t_index == ep.num_steps - 1
    assert np.linalg.norm(np.subtract(ep.event.xy_m, ep.ego_box(-1)[:2])) < 5.0
    img = bev_image(ep, map_arrays(sc.road_map), 'collision')
    view, top = bev_layout(ep, 'collision')
    np.testing.assert_array_equal(pixel(img, top, view.to_px(np.array(ep.event.xy_m))), FAILURE)
    assert failure_event('route_complete', ep, 0) is None
    assert failure_event('time_limit', ep, 0) is None


def test_event_from_an_episode_log(episode: EpisodeArrays) -> None:
    n = episode.num_steps
    collided = np.zeros(n - 1, dtype=bool)
    collided[4] = True
    log = EpisodeLog(
        t_s=0.5 * np.arange(n),
        x_m=episode.ego_xy_m[:, 0],
        y_m=episode.ego_xy_m[:, 1],
        yaw_rad=episode.ego_yaw_rad,
        speed_mps=episode.speed_mps,
        collided=collided,
        route_xy=episode.route_xy,
    )
    ep = episode_arrays_from_log(log)
    assert ep.event is not None and ep.event.t_index == 5 and ep.event.label == 'collision'
    assert episode_arrays_from_log(dataclasses.replace(log, collided=None)).event is None


def solid_images(h: int, w: int) -> np.ndarray:  # [6, h, w, 3] RGB, camera i colour i
    colours = np.array(
        [
            [200, 30, 30],
            [30, 200, 30],
            [30, 30, 200],
            [200, 200, 30],
            [30, 200, 200],
            [200, 30, 200],
        ],
        dtype=np.uint8,
    )
    return np.broadcast_to(colours[:, None, None], (6, h, w, 3)).copy()


def test_camera_grid_puts_each_camera_in_its_cell() -> None:
    h, w = 60, 100
    images = solid_images(h, w)
    grid = camera_grid(images, CAMERA_NAMES, 'caption')
    assert grid.dtype == np.uint8 and grid.shape[1] == 3 * (w + 2)
    assert grid.shape[0] > 2 * (h + 2)
    assert set(CAMERA_NAMES) == {n for row in GRID_LAYOUT for n in row}
    for i, name in enumerate(CAMERA_NAMES):
        r0, c0, r1, c1 = grid_cell(i, CAMERA_NAMES, (w, h))
        row = next(k for k, names in enumerate(GRID_LAYOUT) if name in names)
        assert (r0, c0) == (row * (h + 2) + 1, GRID_LAYOUT[row].index(name) * (w + 2) + 1)
        bgr = images[i, 0, 0, ::-1]
        np.testing.assert_array_equal(grid[r1 - 5, c1 - 5], bgr)  # bottom right: no label
        np.testing.assert_array_equal(grid[(r0 + r1) // 2 + 10, (c0 + c1) // 2], bgr)
    # The front camera is the top row's middle, the back camera the bottom row's.
    front, back = CAMERA_NAMES.index('front'), CAMERA_NAMES.index('back')
    np.testing.assert_array_equal(grid[h - 2, w + 2 + w // 2], images[front, 0, 0, ::-1])
    np.testing.assert_array_equal(grid[2 * h, w + 2 + w // 2], images[back, 0, 0, ::-1])


def test_camera_grid_from_a_dict_with_a_missing_camera() -> None:
    images = solid_images(40, 64)
    by_name = {n: images[i] for i, n in enumerate(CAMERA_NAMES) if n != 'back_left'}
    grid = camera_grid(by_name, tile_size=(32, 20))
    assert grid.shape == (2 * 22, 3 * 34, 3)
    r0, c0, r1, c1 = grid_cell(CAMERA_NAMES.index('back_left'), CAMERA_NAMES, (32, 20))
    np.testing.assert_array_equal(grid[r1 - 2, c1 - 2], BAR)
    with pytest.raises(ValueError, match='images but'):
        camera_grid(images[:5], CAMERA_NAMES)


def test_video_reads_back_with_the_right_frames_and_size(
    tmp_path: Path, episode: EpisodeArrays
) -> None:
    images = solid_images(35, 61)  # odd tiles: the frame is padded to even sizes
    path = tmp_path / 'episode.mp4'
    config = VideoConfig(frames_per_step=2)
    with EpisodeVideo(path, episode, None, 'video', config) as video:
        for t in range(episode.num_steps):
            video.add_frame(images, t)
    assert config.fps == 4.0
    w, h = video.frame_size
    assert w % 2 == 0 and h % 2 == 0 and w >= 3 * 63
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened()
    frames = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        assert frame.shape == (h, w, 3)
        frames += 1
    assert frames == 2 * episode.num_steps == video.frames_written
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(4.0)


def test_video_with_a_fixed_view_and_no_cameras(tmp_path: Path, episode: EpisodeArrays) -> None:
    path = tmp_path / 'bev.mp4'
    with EpisodeVideo(
        path, episode, None, 'bev only', VideoConfig(follow_m=None, frames_per_step=1)
    ) as video:
        for t in range(3):
            video.add_frame(None, t)
        with pytest.raises(ValueError, match='outside'):
            video.add_frame(None, episode.num_steps)
    cap = cv2.VideoCapture(str(path))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == video.frame_size[0]


def test_detections_to_world_tracks() -> None:
    boxes = boxes_ego_to_world(
        np.array([[10.0, 0.0]]),
        np.array([[4.0, 2.0]]),
        np.array([0.1]),
        np.array([1.0, 2.0]),
        np.pi / 2,
    )
    np.testing.assert_allclose(boxes, [[1.0, 12.0, 4.0, 2.0, np.pi / 2 + 0.1]], atol=1e-12)
    b = np.arange(10.0).reshape(2, 5)
    stacked, valid = track_boxes([(np.array([7, 3]), b), (np.array([3]), b[1:] + 1)])
    assert stacked.shape == (2, 2, 5)
    np.testing.assert_array_equal(valid, [[True, True], [True, False]])
    np.testing.assert_array_equal(stacked[0, 1], b[0])  # id 7 is the second track
    np.testing.assert_array_equal(stacked[1, 0], b[1] + 1)
