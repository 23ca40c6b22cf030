"""Record a scenario's expert episode to an episode MCAP (no node, no DDS).

    python -m gsdrive_sim.ros.record_scenario --seed 3 --out episode.mcap [--width 448]

Every step writes the six rendered cameras + CameraInfo, detections (+ markers), odometry,
/tf and /clock (`RosEpisodeWriter.write_observation`), the rendered depth as a point cloud
in the ego frame (a pseudo-LiDAR, `render_rig.depth_points`, every `lidar_stride`-th pixel;
0 writes none), the expert's action on the anchor
grid and the step's `StepInfo` (reward terms and events, on `sim/step_info`, stamped with
the state it led to); the camera rig, /tf_static and the route with its road edges
(`route/left_edge`, `route/right_edge`) are written once. The
simulator is driven with the expert's continuous waypoint (`Simulator.expert_waypoint`);
the recorded `AnchorAction` is the grid anchor nearest to it (the label an imitation
learner sees).
The final observation, after the episode ends, is written without an action.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from gsdrive_msgs_py.core import AnchorAction, nuscenes_rig
from gsdrive_msgs_py.core.mcap_io import EpisodeInfo
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.episode_writer import RosEpisodeWriter
from gsdrive_sim.core.render_rig import depth_points, to_rgb8
from gsdrive_sim.core.scenario import ScenarioConfig, make_scenario
from gsdrive_sim.core.scene import GaussianScene
from gsdrive_sim.core.session import step_report
from gsdrive_sim.core.sim import EPISODE_EVENTS, SimConfig, Simulator

logger = logging.getLogger(__name__)


class RecordResult(NamedTuple):
    """path of the MCAP, steps recorded, wall time [s], and why the episode ended."""

    path: Path
    steps: int
    wall_s: float
    outcome: str


def record_scenario(
    seed: int,
    out: str | Path,
    width: int = 448,
    height: int = 256,
    scenario_config: ScenarioConfig | None = None,
    sim_config: SimConfig | None = None,
    device: torch.device | str = 'cpu',
    backend: str = 'auto',
    max_steps: int | None = None,
    lidar_stride: int = 4,
    scene: GaussianScene | None = None,
    reset_seed: int = 0,
) -> RecordResult:
    """Drive the expert through scenario `seed` and record the episode to `out`.

    Args:
        seed: Scenario seed.
        out: Output .mcap path (parent folders are made).
        width, height: Camera image size [px].
        scenario_config: How the scenario is drawn.
        sim_config: Simulator options.
        device: Torch device.
        backend: Rasterizer backend.
        max_steps: Stop after this many steps (default: when the episode ends).
        lidar_stride: Pixel step of the depth points written on the lidar topic (0: none).
        scene: Render this scene instead of the scenario's (its actors must match the
            agents), e.g. the same street with an object added.
        reset_seed: Seed of `Simulator.reset`.
    """
    if lidar_stride < 0:
        raise ValueError(f'lidar_stride must be >= 0, got {lidar_stride}')
    t0 = time.perf_counter()
    scenario_config = scenario_config or ScenarioConfig()
    sim_config = sim_config or SimConfig()
    scenario = make_scenario(seed, scenario_config)
    sim = Simulator(scenario, sim_config, device)
    if scene is not None:
        sim.use_scene(scene)
    rig = nuscenes_rig(width, height)
    grid = sim_config.anchor_grid
    # An edited scene is not the procedural scenario's: its id says so (readers that need
    # the true scene, e.g. the reconstruction's evaluation, must not take the seed's).
    scene_id = f'procedural:{seed}' if scene is None else f'procedural:{seed}/edited'
    info = EpisodeInfo(
        source='sim',
        scene_id=scene_id,
        seed=int(seed),
        rig=rig,
        anchor_grid=grid,
        sim_config={
            'scenario': _plain(dataclasses.asdict(scenario_config)),
            'sim': _plain(dataclasses.asdict(sim_config)),
        },
    )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    state = sim.reset(reset_seed)
    steps, outcome = 0, 'max_steps'
    with RosEpisodeWriter(out, info) as writer:
        topics = writer.topics
        writer.write_static(rig, sim.route(state), sim.stamp_ns(state))
        while True:
            stamp = sim.stamp_ns(state)
            render = sim.render(state, rig, 0, backend)
            pixels = to_rgb8(render.color)
            images = {cam.name: pixels[i] for i, cam in enumerate(rig.cameras)}
            writer.write_observation(
                stamp, rig, images, sim.ego_state(state), sim.detections(state)
            )
            if lidar_stride:
                writer.write_points(stamp, depth_points(render, rig, lidar_stride).numpy())
            if bool(state.done[0]) or (max_steps is not None and steps >= max_steps):
                break
            wp = sim.expert_waypoint(state)
            ix, iy = grid.nearest(np.array([float(wp[0, 0])]), np.array([float(wp[0, 1])]))
            action = AnchorAction.from_indices(grid, int(ix[0]), int(iy[0]), stamp)
            writer.write_msg(topics.action, codecs.action_to_msg(action), stamp)
            state, step_out = sim.step(state, wp)
            steps += 1
            writer.write_msg(
                topics.step_info,
                codecs.step_report_to_msg(step_report(step_out), sim.stamp_ns(state)),
                sim.stamp_ns(state),
            )
            flags = step_out.info
            for name in EPISODE_EVENTS:
                if bool(getattr(flags, name)[0]):
                    outcome = name
                    break
    wall = time.perf_counter() - t0
    logger.info(
        'recorded scenario %d: %d steps (%s) to %s in %.1f s', seed, steps, outcome, out, wall
    )
    return RecordResult(out, steps, wall, outcome)


def _plain(value: object) -> object:
    """Dataclass dicts with tuples made lists (JSON-friendly)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description='Record a scenario expert episode to MCAP.')
    parser.add_argument('--seed', type=int, required=True, help='scenario seed')
    parser.add_argument('--out', type=Path, required=True, help='output .mcap path')
    parser.add_argument('--width', type=int, default=448)
    parser.add_argument('--height', type=int, default=256)
    parser.add_argument(
        '--n-gaussians',
        type=int,
        default=None,
        help='Gaussian budget of the scene (default: the scenario config)',
    )
    parser.add_argument('--backend', default='auto')
    parser.add_argument('--device', default='cpu')
    parser.add_argument('--max-steps', type=int, default=None)
    parser.add_argument(
        '--lidar-stride',
        type=int,
        default=4,
        help='pixel step of the depth points on the lidar topic (0: none)',
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format='%(message)s')
    result = record_scenario(
        args.seed,
        args.out,
        args.width,
        args.height,
        sim_config=SimConfig(scene_n_gaussians=args.n_gaussians),
        device=args.device,
        backend=args.backend,
        max_steps=args.max_steps,
        lidar_stride=args.lidar_stride,
    )
    logger.info(
        '%s: %d steps, %.1f s, %s', result.path, result.steps, result.wall_s, result.outcome
    )


if __name__ == '__main__':
    main()
