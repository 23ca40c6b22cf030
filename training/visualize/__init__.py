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

The modules, by what they draw (every name is importable from `training.visualize`):
`episode` (the arrays a picture is drawn from, from the simulator or a log), `bev` (the
bird's-eye view), `cameras` (the camera grid), `video` (the MP4), `draw` (colours, text and
the title bar they share) and `__main__` (the command line).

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

from training.visualize.bev import (
    BevConfig,
    BevView,
    bev_from_trace,
    bev_image,
    bev_layout,
    draw_agents,
    draw_ego,
    draw_event,
    draw_map,
    draw_route,
    episode_view,
    fit_view,
    follow_view,
    footer_bar,
    render_background,
    render_bev,
    speed_colors,
)
from training.visualize.cameras import (
    GRID_LAYOUT,
    camera_grid,
    grid_cell,
)
from training.visualize.draw import (
    AGENT,
    AGENT_TRAIL,
    BACKGROUND,
    BAR,
    EGO_EDGE,
    EGO_FILL,
    FAILURE,
    GOAL,
    LANE_LINE,
    OBSTACLE,
    ROAD,
    ROAD_EDGE,
    ROUTE,
    TEXT,
    TEXT_DIM,
    Color,
    title_bar,
)
from training.visualize.episode import (
    FAILURE_LABELS,
    BevEvent,
    EpisodeArrays,
    MapArrays,
    boxes_ego_to_world,
    episode_arrays_from_log,
    episode_arrays_from_trace,
    failure_event,
    map_arrays,
    scenario_agent_boxes,
    trace_title,
    track_boxes,
)
from training.visualize.video import (
    EpisodeVideo,
    VideoConfig,
)

__all__ = [
    'AGENT',
    'AGENT_TRAIL',
    'BACKGROUND',
    'BAR',
    'BevConfig',
    'BevEvent',
    'BevView',
    'Color',
    'EGO_EDGE',
    'EGO_FILL',
    'EpisodeArrays',
    'EpisodeVideo',
    'FAILURE',
    'FAILURE_LABELS',
    'GOAL',
    'GRID_LAYOUT',
    'LANE_LINE',
    'MapArrays',
    'OBSTACLE',
    'ROAD',
    'ROAD_EDGE',
    'ROUTE',
    'TEXT',
    'TEXT_DIM',
    'VideoConfig',
    'bev_from_trace',
    'bev_image',
    'bev_layout',
    'boxes_ego_to_world',
    'camera_grid',
    'draw_agents',
    'draw_ego',
    'draw_event',
    'draw_map',
    'draw_route',
    'episode_arrays_from_log',
    'episode_arrays_from_trace',
    'episode_view',
    'failure_event',
    'fit_view',
    'follow_view',
    'footer_bar',
    'grid_cell',
    'map_arrays',
    'render_background',
    'render_bev',
    'scenario_agent_boxes',
    'speed_colors',
    'title_bar',
    'trace_title',
    'track_boxes',
]
