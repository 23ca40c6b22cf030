"""Render the six rig cameras of a procedural street into one 2x3 grid PNG.

Usage: python scripts/render_camera_grid.py --seed 7 --out docs/cameras.png
Needs `source scripts/env.sh` (gsdrive_sim, gsdrive_msgs_py and training importable);
the grid is `training.visualize.camera_grid`.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from gsdrive_msgs_py.core.rig import nuscenes_rig
from gsdrive_sim.core.procedural import LAYOUTS, StreetConfig, build_street
from gsdrive_sim.core.procedural.placement import pick_ego_spawn, place_actors
from gsdrive_sim.core.render_rig import ego_pose, render_rig
from training.visualize import camera_grid

logger = logging.getLogger('render_camera_grid')


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--seed', type=int, default=7)
    p.add_argument('--layout', choices=LAYOUTS, default=None)
    p.add_argument('--n-gaussians', type=int, default=80_000)
    p.add_argument('--width', type=int, default=448)
    p.add_argument('--height', type=int, default=256)
    p.add_argument('--backend', default='auto')
    p.add_argument('--out', type=Path, default=Path('docs/cameras.png'))
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format='%(message)s')
    t0 = time.perf_counter()
    scene = build_street(args.seed, StreetConfig(n_gaussians=args.n_gaussians, layout=args.layout))
    t_build = time.perf_counter() - t0
    road_map = scene.road_map
    rng = np.random.default_rng([args.seed, 99])
    ego_k = pick_ego_spawn(road_map, rng, approach_junction=True)
    x, y, yaw = road_map.spawn_points[ego_k]
    poses = place_actors(road_map, ego_k, scene.actor_sizes().numpy(), rng)
    rig = nuscenes_rig(args.width, args.height)
    t1 = time.perf_counter()
    out = render_rig(
        scene, torch.from_numpy(poses).float(), ego_pose(x, y, yaw), rig, backend=args.backend
    )
    t_render = time.perf_counter() - t1
    images = (out.color.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
    caption = (
        f'seed {args.seed}  {scene.metadata["layout"]}  {scene.num_gaussians()} '
        f'Gaussians  {args.width}x{args.height}'
    )
    grid = camera_grid(images, rig.names, caption)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), grid)  # camera_grid returns BGR
    logger.info('%s: build %.2f s, render %.2f s -> %s', caption, t_build, t_render, args.out)


if __name__ == '__main__':
    main()
