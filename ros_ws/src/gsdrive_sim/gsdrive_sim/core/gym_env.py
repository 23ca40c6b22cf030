"""A gymnasium Env (and a vector env) on top of the simulator, for your own RL code.

Action space: `MultiDiscrete([num_x, num_y])`, a pair of anchor indices of the sim's
anchor grid (DESIGN.md); the anchors name the waypoint 0.5 s ahead in the ego frame, which
the controller tracks over the step.

Observation space (`Dict`; D = `SimConfig.max_detections`, R = `SimConfig.route_points`):

- 'images': uint8 [6, H, W, 3], the nuScenes cameras in rig order (observation_mode
  'camera' only; 'state' skips rendering for fast RL);
- 'intrinsics': float32 [6, 3, 3] K of every camera; 'extrinsics': float32 [6, 4, 4]
  T_ego_camera (both constant, here so a policy needs nothing else);
- 'detections': float32 [D, 10] rows (x, y, z, length, width, height, yaw, vx, vy,
  track_id) in the ego frame, nearest first, zero padded: agents and static obstacles
  (track ids from STATIC_TRACK_ID_BASE up, velocity 0); 'detections_mask': int8 [D];
  'detection_categories': int64 [D] index into the contract's AGENT_CATEGORIES;
- 'ego': float32 [2] (speed [m/s], yaw rate [rad/s]);
- 'route': float32 [R, 2] route points ahead in the ego frame [m];
- 'road_edges': float32 [R, 2, 2] the drivable area's edge (left, right) beside each
  route point, ego frame [m].

Reward: the base reward (`gsdrive_sim.core.reward`); `info` carries every term
('reward/<term>') and the step flags. `terminated`: collision, off-road or route complete;
`truncated`: time limit only.

Each reset draws a scenario seed from `seeds` (the train split by default) with the env's
`np_random` (or takes `options={'scenario_seed': s}`); scenarios and, in camera mode, their
Gaussian scenes are cached (`cache_size` most recent).
"""

from __future__ import annotations

import collections
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from gsdrive_msgs_py.core import nuscenes_rig
from gsdrive_msgs_py.core.types import AGENT_CATEGORIES
from gsdrive_sim.core.scenario import ScenarioConfig, cached_scenario, split_seeds
from gsdrive_sim.core.sim import SimConfig, Simulator, StepOutput
from gsdrive_sim.core.state import SimState

OBSERVATION_MODES = ('camera', 'state')
# Camera order of the 2 x 3 grid of `render()`.
_GRID = (('front_left', 'front', 'front_right'), ('back_left', 'back', 'back_right'))


class GSDriveEnv(gym.Env):
    """One simulator episode per reset (see the module docstring).

    Args:
        seeds: Scenario seeds to draw from (default: the train split).
        scenario_config: How scenarios are drawn.
        sim_config: Simulator options.
        observation_mode: 'camera' (render six images each step) or 'state' (no images).
        image_size: (width, height) of every camera image.
        device: Torch device of the simulator.
        backend: Rasterizer backend.
        render_mode: None or 'rgb_array' (a 2 x 3 grid of the cameras).
        cache_size: Scenarios (and scenes) kept.
    """

    metadata = {'render_modes': ['rgb_array'], 'render_fps': 2}

    def __init__(
        self,
        seeds: Sequence[int] | None = None,
        scenario_config: ScenarioConfig | None = None,
        sim_config: SimConfig | None = None,
        observation_mode: str = 'camera',
        image_size: tuple[int, int] = (224, 128),
        device: torch.device | str = 'cpu',
        backend: str = 'auto',
        render_mode: str | None = None,
        cache_size: int = 4,
    ) -> None:
        if observation_mode not in OBSERVATION_MODES:
            raise ValueError(
                f'observation_mode must be one of {OBSERVATION_MODES}, got {observation_mode!r}'
            )
        if render_mode is not None and render_mode not in self.metadata['render_modes']:
            raise ValueError(f'render_mode must be None or rgb_array, got {render_mode!r}')
        self.seeds = tuple(int(s) for s in (split_seeds('train') if seeds is None else seeds))
        if not self.seeds:
            raise ValueError('GSDriveEnv needs at least one scenario seed')
        self.scenario_config = scenario_config or ScenarioConfig()
        self.sim_config = sim_config or SimConfig()
        self.observation_mode = observation_mode
        self.render_mode = render_mode
        self.device = torch.device(device)
        self.backend = backend
        self.cache_size = max(1, int(cache_size))
        w, h = int(image_size[0]), int(image_size[1])
        self.rig = nuscenes_rig(w, h)
        grid = self.sim_config.anchor_grid
        self.action_space = spaces.MultiDiscrete([grid.num_x, grid.num_y])
        d, r = self.sim_config.max_detections, self.sim_config.route_points
        n_cam = len(self.rig.cameras)
        obs: dict[str, spaces.Space] = {
            'intrinsics': spaces.Box(-np.inf, np.inf, (n_cam, 3, 3), np.float32),
            'extrinsics': spaces.Box(-np.inf, np.inf, (n_cam, 4, 4), np.float32),
            'detections': spaces.Box(-np.inf, np.inf, (d, 10), np.float32),
            'detections_mask': spaces.MultiBinary(d),
            'detection_categories': spaces.MultiDiscrete(
                np.full(d, len(AGENT_CATEGORIES), dtype=np.int64)
            ),
            'ego': spaces.Box(-np.inf, np.inf, (2,), np.float32),
            'route': spaces.Box(-np.inf, np.inf, (r, 2), np.float32),
            'road_edges': spaces.Box(-np.inf, np.inf, (r, 2, 2), np.float32),
        }
        if observation_mode == 'camera':
            obs['images'] = spaces.Box(0, 255, (n_cam, h, w, 3), np.uint8)
        self.observation_space = spaces.Dict(obs)
        self._K = np.asarray(self.rig.K, dtype=np.float32)
        self._T = np.asarray(self.rig.T_ego_camera, dtype=np.float32)
        self._sims: collections.OrderedDict[int, Simulator] = collections.OrderedDict()
        self.sim: Simulator | None = None
        self.state: SimState | None = None
        self._images: np.ndarray | None = None

    def _simulator(self, seed: int) -> Simulator:
        if seed in self._sims:
            self._sims.move_to_end(seed)
            return self._sims[seed]
        sim = Simulator(cached_scenario(seed, self.scenario_config), self.sim_config, self.device)
        self._sims[seed] = sim
        while len(self._sims) > self.cache_size:
            self._sims.popitem(last=False)
        return sim

    def _render_images(self) -> np.ndarray:  # [C, H, W, 3] uint8
        assert self.sim is not None and self.state is not None
        return self.sim.render_rgb8(self.state, self.rig, 0, self.backend)

    def _observation(self) -> dict[str, np.ndarray]:
        assert self.sim is not None and self.state is not None
        o = self.sim.observation(self.state, 0)
        out = {
            'intrinsics': self._K.copy(),
            'extrinsics': self._T.copy(),
            'detections': o.detections,
            'detections_mask': o.detections_mask.astype(np.int8),
            'detection_categories': o.detection_categories,
            'ego': o.ego,
            'route': o.route,
            'road_edges': o.road_edges,
        }
        self._images = None
        if self.observation_mode == 'camera':
            self._images = self._render_images()
            out['images'] = self._images
        return out

    def reset(
        self,
        *,
        seed: int | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        options = options or {}
        if 'scenario_seed' in options:
            scenario_seed = int(options['scenario_seed'])
        else:
            scenario_seed = self.seeds[int(self.np_random.integers(len(self.seeds)))]
        self.sim = self._simulator(scenario_seed)
        self.state = self.sim.reset(int(self.np_random.integers(2**31 - 1)))
        return self._observation(), {
            'scenario_seed': scenario_seed,
            'stamp_ns': self.sim.stamp_ns(self.state),
        }

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self.sim is None or self.state is None:
            raise RuntimeError('call reset() before step()')
        a = np.asarray(action).reshape(-1)
        if a.shape != (2,) or not self.action_space.contains(a.astype(np.int64)):
            raise ValueError(
                f'action must be 2 anchor indices in {self.action_space}, got {action!r}'
            )
        wp = self.sim.waypoint_from_action(a[None].astype(np.int64))
        self.state, out = self.sim.step(self.state, wp)
        return (
            self._observation(),
            float(out.reward[0]),
            bool(out.terminated[0]),
            bool(out.truncated[0]),
            step_info(out, 0),
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode != 'rgb_array' or self.sim is None:
            return None
        images = self._images if self._images is not None else self._render_images()
        names = self.rig.names
        rows = [np.concatenate([images[names.index(n)] for n in row], axis=1) for row in _GRID]
        return np.concatenate(rows, axis=0)


def step_info(out: StepOutput, b: int) -> dict[str, Any]:
    """Plain-Python info of batch element b: 'reward/<term>' and the step flags."""
    info: dict[str, Any] = {f'reward/{k}': float(v[b]) for k, v in out.terms._asdict().items()}
    for k, v in out.info._asdict().items():
        info[k] = (
            bool(v[b])
            if v.dtype == torch.bool
            else (int(v[b]) if v.dtype == torch.int64 else float(v[b]))
        )
    return info


def make_vector_env(num_envs: int, **kwargs: Any) -> gym.vector.SyncVectorEnv:
    """`num_envs` GSDriveEnv copies (scenes drawn independently) in a SyncVectorEnv.

    Keyword arguments go to every `GSDriveEnv`.
    """
    if num_envs < 1:
        raise ValueError(f'num_envs must be >= 1, got {num_envs}')
    return gym.vector.SyncVectorEnv([lambda: GSDriveEnv(**kwargs) for _ in range(num_envs)])
