"""Drive the expert on a scenario and write bev.png, cameras.png and episode.mp4.

python -m training.visualize --seed 3 --out artifacts/vis/seed3
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import cv2

from gsdrive_msgs_py.core import nuscenes_rig
from gsdrive_sim.core.drive import expert_driver, run_episodes
from gsdrive_sim.core.scenario import make_scenario
from gsdrive_sim.core.sim import SimConfig, Simulator
from training.visualize.bev import bev_image
from training.visualize.cameras import camera_grid
from training.visualize.episode import (
    episode_arrays_from_trace,
    map_arrays,
    trace_title,
)
from training.visualize.video import EpisodeVideo

logger = logging.getLogger(__name__)

# --- command line -----------------------------------------------------------------------------


def main() -> None:
    p = argparse.ArgumentParser(
        prog='python -m training.visualize',
        description='Drive the expert on a scenario and write '
        'bev.png, cameras.png and episode.mp4.',
    )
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
    video = None if args.no_video else EpisodeVideo(args.out / 'episode.mp4', episode, map_, title)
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
                grid = camera_grid(
                    images, rig.names, f'{title}\nstep {t}  t = {trace.t_s[t]:.1f} s'
                )
                cv2.imwrite(str(args.out / 'cameras.png'), grid)
            t_draw += time.perf_counter() - t1
        if t < last:
            state, _ = sim.step(state, expert_driver(sim, state))
    if video is not None:
        video.close()
    logger.info('%s\nrender %.1f s, draw + encode %.2f s -> %s', title, t_render, t_draw, args.out)


if __name__ == '__main__':
    main()
