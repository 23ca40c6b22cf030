"""Rollout back ends of the RL stage: N driving environments behind one interface.

    backend = InProcessBackend(BackendConfig(), 4, policy.cfg, rig, seed=0)
    obs = backend.reset()                                   # N policy Observations (B = 1)
    out = backend.step(actions)                             # actions [N, 2] anchor (x, y)
    returns = backend.probe(candidates, horizon=6, gamma=0.9)   # [N, K] from the current states

The trainer sees only `RolloutBackend`: it never learns whether the environments are
simulators in this process (`InProcessBackend`) or sim nodes over ROS (a later back end).

Conventions every back end keeps:

- Actions are anchor indices (x, y) on the sim's anchor grid; the back end executes their
  waypoint (`Simulator.waypoint_from_action`), as the sim node executes an `AnchorAction`.
- Auto-reset happens inside `step`, on the same call: an env whose transition ended the
  episode (terminated or truncated) is reset at once and `StepResult.observations` holds its
  new episode's first observation. The true last observation of a truncated episode, which
  GAE bootstraps from (`ppo_math.gae`'s `next_values`), is `final_observations[i]`. A
  terminated episode's last observation is not built (its value is 0 by definition), so
  `final_observations[i]` is None there, as for envs that go on.
- `probe` scores candidates from the envs' *current* states, i.e. after `step`: for an env
  that goes on, the state its last action led to (s_{t+1}); for an env just reset, its new
  episode's first state (the trainer masks those out). `steps_left` counts the transitions
  left before each current state's time limit.
- Observations are built exactly as `training.closed_loop.policy_driver` builds them:
  `observation_from_core` on `Simulator.ego_state / route / detections`, and, for configs
  with images, `Simulator.render_rgb8` of the rig (render it at the policy's input size:
  no resize then).
- `BatchedInProcessBackend` (issue 23, `BackendConfig.batched`): the same envs, stepped
  and probed one simulator call per scene for all of that scene's envs, and observed as
  one Observation batch of N built from the states' tensors (`training.rl.batched_obs`,
  equal to the per-env observations to float tolerance), so the trainer runs one policy
  forward for all N with no per-env conversion through the wire types. Its `step`
  returns that batch as `StepResult.observations` (an Observation, not a list).
"""

from __future__ import annotations

import abc
import dataclasses
import logging
from collections import OrderedDict
from collections.abc import Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from gsdrive_msgs_py.core import CameraRig, check_grid_hash
from gsdrive_msgs_py.core.anchors_torch import (
    anchor_tensors,
    anchor_waypoints,
    check_anchor_indices,
)
from gsdrive_policy.core.config import PolicyConfig
from gsdrive_policy.core.observation import Observation, observation_from_core
from gsdrive_sim.core.reward import RewardConfig
from gsdrive_sim.core.scenario import cached_scenario, split_seeds
from gsdrive_sim.core.sim import SimConfig, Simulator
from gsdrive_sim.core.state import SimState
from training.rl.batched_obs import SceneInputs, camera_tensors
from training.rl.timing import SectionTimer

log = logging.getLogger(__name__)


def draw_episode(rng: np.random.Generator, scene_pool: np.ndarray) -> tuple[int, int]:
    """One episode's (scene seed, reset seed), drawn from `rng` in this order.

    Every back end draws through this, env by env in env order, so the same seed gives the
    same scenes and reset seeds whichever back end runs them.
    """
    scene_seed = draw_scene(rng, scene_pool)
    return scene_seed, draw_reset_seed(rng)


def draw_scene(rng: np.random.Generator, scene_pool: np.ndarray) -> int:
    """A scene seed of the pool (`draw_episode`'s first draw)."""
    return int(rng.choice(scene_pool))


def draw_reset_seed(rng: np.random.Generator) -> int:
    """An episode's reset seed (`draw_episode`'s second draw)."""
    return int(rng.integers(0, 2**31 - 1))


def scene_pool(
    split: str, scene_count: int | None, owner: str, hazard_count: int = 0
) -> np.ndarray:  # [S] int64
    """The scene seeds a back end draws from: `split`'s first `scene_count` (None: all),
    then the 'hazard_train' split's first `hazard_count`.

    `owner` names the config in the error of a bad count (or split).
    """
    seeds = split_seeds(split)  # raises on an unknown split
    if scene_count is not None and not 1 <= scene_count <= len(seeds):
        raise ValueError(
            f'{owner}.scene_count must be in [1, {len(seeds)}] (the {split!r} '
            f'split), got {scene_count}'
        )
    hazard = split_seeds('hazard_train')
    if not 0 <= hazard_count <= len(hazard):
        raise ValueError(
            f'{owner}.hazard_count must be in [0, {len(hazard)}] (the '
            f"'hazard_train' split), got {hazard_count}"
        )
    if hazard_count and split.startswith('hazard'):
        raise ValueError(
            f'{owner}: hazard_count adds hazard_train scenes to an ordinary '
            f'split, not to {split!r}'
        )
    return np.asarray(list(seeds[:scene_count]) + list(hazard[:hazard_count]), dtype=np.int64)


class StepResult(NamedTuple):
    """What `RolloutBackend.step` returns, one entry per env.

    Attributes:
        observations: N observations (B = 1) to act on next: the new episode's first one
            where the env was reset; one Observation batch of N from the batched back end.
        reward: [N] float64 base reward r_env of the transition.
        terminated: [N] bool, the transition ended the episode (collision, off-road,
            off-route, route complete).
        truncated: [N] bool, the episode hit its time limit (and did not terminate).
        final_observations: N entries: the true last observation where truncated, else None.
        steps_left: [N] int64 transitions left before the time limit, from the current
            states (after any reset).
        episode_return: [N] float64 undiscounted base return of the episode that just
            ended, NaN where none ended.
        episode_length: [N] int64 its number of transitions, 0 where none ended.
    """

    observations: list[Observation] | Observation
    reward: Tensor
    terminated: Tensor
    truncated: Tensor
    final_observations: list[Observation | None]
    steps_left: Tensor
    episode_return: Tensor
    episode_length: Tensor


class EpisodeTally:
    """Each env's running episode return and length, the episodes started, and one step's
    per-env StepResult fields: the bookkeeping every back end shares.

    Args:
        num_envs: N.
    """

    def __init__(self, num_envs: int) -> None:
        self._return = np.zeros(num_envs, dtype=np.float64)
        self._length = np.zeros(num_envs, dtype=np.int64)
        self.episodes = 0
        self.begin()

    def begin(self) -> None:
        """A new step: its per-env fields start empty (call first in every `step`)."""
        n = self._return.shape[0]
        self.reward = torch.zeros(n, dtype=torch.float64)
        self.terminated = torch.zeros(n, dtype=torch.bool)
        self.truncated = torch.zeros(n, dtype=torch.bool)
        self.episode_return = torch.full((n,), float('nan'), dtype=torch.float64)
        self.episode_length = torch.zeros(n, dtype=torch.int64)

    def start(self, i: int) -> None:
        """Env i begins a new episode."""
        self._return[i] = 0.0
        self._length[i] = 0
        self.episodes += 1

    def record(
        self, i: int, reward: float, terminated: bool, truncated: bool
    ) -> tuple[bool, bool]:
        """Env i's transition of this step; (terminated, truncated), truncated only where
        the episode did not also terminate. An ended episode's return and length are kept
        for the StepResult (the env is then `start`ed by the caller)."""
        trunc = truncated and not terminated
        self.reward[i], self.terminated[i], self.truncated[i] = reward, terminated, trunc
        self._return[i] += reward
        self._length[i] += 1
        if terminated or trunc:
            self.episode_return[i] = self._return[i]
            self.episode_length[i] = int(self._length[i])
        return terminated, trunc

    def result(
        self,
        observations: list[Observation] | Observation,
        finals: list[Observation | None],
        steps_left: Tensor,
    ) -> StepResult:
        """The step's StepResult, from the fields `record` filled since `begin`."""
        return StepResult(
            observations,
            self.reward,
            self.terminated,
            self.truncated,
            finals,
            steps_left,
            self.episode_return,
            self.episode_length,
        )

    def state_dict(self) -> dict[str, Any]:
        return {
            'episode_return': self._return.tolist(),
            'episode_length': self._length.tolist(),
            'episodes': self.episodes,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._return = np.asarray(state['episode_return'], dtype=np.float64)
        self._length = np.asarray(state['episode_length'], dtype=np.int64)
        self.episodes = int(state['episodes'])


class RolloutBackend(abc.ABC):
    """N environments for PPO collection (module docstring: the conventions)."""

    num_envs: int
    tally: EpisodeTally
    """Episode returns, lengths and counts (`EpisodeTally`), set by the back end."""
    timer: SectionTimer | None = None
    """Set by the trainer: a back end that renders times it here as 'render'."""

    @property
    def episodes(self) -> int:
        """Episodes started so far."""
        return self.tally.episodes

    def _timed(self, name: str) -> AbstractContextManager[None]:
        """`timer(name)`, or nothing while no trainer has set a timer."""
        return self.timer(name) if self.timer is not None else nullcontext()

    def _check_candidates(self, candidates: Tensor) -> Tensor:  # [N, K, T, 2]
        """`probe`'s input as a tensor, or a ValueError naming the shape it must have."""
        c = torch.as_tensor(candidates)
        if c.ndim != 4 or c.shape[0] != self.num_envs or c.shape[-1] != 2:
            raise ValueError(
                f'candidates must be [{self.num_envs}, K, T, 2], got {tuple(c.shape)}'
            )
        return c

    @abc.abstractmethod
    def reset(self, env_ids: Sequence[int] | None = None) -> list[Observation]:
        """Start new episodes in `env_ids` (default: all); returns all N observations."""

    @abc.abstractmethod
    def observations(self) -> list[Observation]:
        """The N current observations (B = 1 each), rebuilt from the current states."""

    @abc.abstractmethod
    def step(self, actions: Tensor) -> StepResult:  # actions [N, 2] int64 anchor (x, y)
        """Execute one action per env, auto-resetting the envs whose episode ended."""

    @abc.abstractmethod
    def probe(
        self,
        candidates: Tensor,  # [N, K, T, 2] ego frame of the current states [m]
        horizon: int,
        gamma: float,
    ) -> Tensor:  # [N, K] float64
        """Discounted H-step base returns of K candidate trajectories per env (render-free)."""

    @abc.abstractmethod
    def steps_left(self) -> Tensor:  # [N] int64
        """Transitions left before each current state's time limit."""

    @abc.abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-for-bit (plain data and tensors)."""

    @abc.abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore `state_dict`'s output."""


@dataclass(frozen=True)
class BackendConfig:
    """The environments of an in-process back end.

    Attributes:
        split: Scenario split the scenes are drawn from (training: 'train', never 'test').
        scene_count: Draw from the split's first this many seeds (None: all of them). A
            scene's first draw builds its scenario and simulator (0.1-0.2 s here); with
            `max_cached_sims` >= `scene_count` each is built once per process.
        reactive_agents: Agent mode override (None: each scenario's).
        time_limit_steps: Episode time limit override (None: each scenario's).
        render_backend: Renderer backend of `Simulator.render_rgb8` ('auto', ...).
        compile_probe: `SimConfig.compile_probe` (one compile per process, then ~3x faster
            probes).
        compile_step: `SimConfig.compile_step` (one compile per process and agent mode,
            then ~4x faster steps; the `cpu` preset's).
        max_cached_sims: Simulators kept per scene seed (a scene's first render builds its
            Gaussians, 0.4-0.9 s here; later draws of the scene reuse it).
        reward: Base reward of every step and probe (the RAD baseline's event rewards).
        batched: `BatchedInProcessBackend` (`make_backend`): one simulator call per scene
            for its envs, observations as one tensor-built batch (issue 23). False: one
            `Simulator` call and one `observation_from_core` per env, the reference path.
        hazard_count: The 'hazard_train' split's first this many seeds join the pool
            (`scene_pool`): the hazard family's scenes among the ordinary ones.
        envs_per_scene: Envs that share a scene (in-process back ends): env i is in group
            i // envs_per_scene, and a group draws a scene for `envs_per_scene` episode
            starts before it draws the next, each start with its own reset seed. The batched
            back end steps and probes a scene's envs in one simulator call, so with N envs
            in groups of G about N / G calls a step instead of up to N (the per-call cost,
            not the per-env one, is what the tiny config's loop pays). Over a run every
            scene is still drawn uniformly. 1: every episode draws its own scene.
        reset_lateral_noise_m: Std of the ego's lateral offset at a training episode's
            reset [m] (`SimConfig`'s; evaluation starts on the log: 0). Episodes that share
            a scene then start apart.
        reset_yaw_noise_rad: The same for the heading [rad].
        reset_speed_noise_mps: The same for the speed [m/s].
    """

    split: str = 'train'
    scene_count: int | None = None
    reactive_agents: bool | None = None
    time_limit_steps: int | None = None
    render_backend: str = 'auto'
    compile_probe: bool = False
    compile_step: bool = False
    max_cached_sims: int = 16
    reward: RewardConfig = field(default_factory=RewardConfig)
    batched: bool = False
    hazard_count: int = 0
    envs_per_scene: int = 1
    reset_lateral_noise_m: float = 0.0
    reset_yaw_noise_rad: float = 0.0
    reset_speed_noise_mps: float = 0.0

    def __post_init__(self) -> None:
        scene_pool(self.split, self.scene_count, 'BackendConfig', self.hazard_count)
        if not (isinstance(self.envs_per_scene, int) and self.envs_per_scene >= 1):
            raise ValueError(
                f'BackendConfig.envs_per_scene must be an int >= 1, got {self.envs_per_scene}'
            )
        if self.time_limit_steps is not None and self.time_limit_steps < 1:
            raise ValueError(
                f'BackendConfig.time_limit_steps must be >= 1, got {self.time_limit_steps}'
            )
        if self.max_cached_sims < 1:
            raise ValueError(
                f'BackendConfig.max_cached_sims must be >= 1, got {self.max_cached_sims}'
            )

    def sim_config(self) -> SimConfig:
        return SimConfig(
            reactive_agents=self.reactive_agents,
            time_limit_steps=self.time_limit_steps,
            compile_probe=self.compile_probe,
            compile_step=self.compile_step,
            reward=self.reward,
            reset_lateral_noise_m=self.reset_lateral_noise_m,
            reset_yaw_noise_rad=self.reset_yaw_noise_rad,
            reset_speed_noise_mps=self.reset_speed_noise_mps,
        )

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BackendConfig:
        """The config of `dataclasses.asdict(config)` (fields added since default)."""
        d = dict(d)
        d['reward'] = (
            RewardConfig(**d['reward'])
            if isinstance(d.get('reward'), dict)
            else d.get('reward', RewardConfig())
        )
        return cls(**d)


class InProcessBackend(RolloutBackend):
    """N simulators in this process, one `Simulator` + `SimState` (B = 1) per env.

    Each episode draws its scene (a seed of `config.split`) and its reset seed from one
    seeded numpy Generator, in env order, so a run is a function of `seed` alone.

    Args:
        config: The environments.
        num_envs: Parallel environments N (the paper: 4).
        policy_config: The policy the observations are for (images or not, input size).
        rig: Camera rig at the policy's input size (required when the policy uses images).
        seed: Seed of the scene and reset-seed draws.
        device: Device of the simulators and of the observations' tensors.

    Raises:
        AnchorGridMismatch: `policy_config`'s anchor grid is not the simulators'.
    """

    def __init__(
        self,
        config: BackendConfig,
        num_envs: int,
        policy_config: PolicyConfig,
        rig: CameraRig | None = None,
        seed: int = 0,
        device: torch.device | str = 'cpu',
    ) -> None:
        if not (isinstance(num_envs, int) and num_envs >= 1):
            raise ValueError(f'num_envs must be an int >= 1, got {num_envs}')
        if policy_config.use_images:
            if rig is None:
                raise ValueError(f'policy config {policy_config.name!r} uses images: give a rig')
            cam = rig.cameras[0].intrinsics
            if (cam.width, cam.height) != (policy_config.image_width, policy_config.image_height):
                log.warning(
                    'rig renders %dx%d, the policy reads %dx%d: every frame is resized',
                    cam.width,
                    cam.height,
                    policy_config.image_width,
                    policy_config.image_height,
                )
        self.config = config
        self.policy_config = policy_config
        self.rig = rig
        self.device = torch.device(device)
        self.num_envs = num_envs
        self._sim_config = config.sim_config()
        check_grid_hash(
            policy_config.grid.hash,
            self._sim_config.anchor_grid,
            f'policy config {policy_config.name!r}',
        )
        self._scene_pool = scene_pool(
            config.split, config.scene_count, 'BackendConfig', config.hazard_count
        )
        self._rng = np.random.default_rng(seed)
        groups = -(-num_envs // config.envs_per_scene)
        self._group_scene = [-1] * groups  # each group's current scene (envs_per_scene > 1)
        self._group_left = [0] * groups  # episode starts it has left on that scene
        self._sims: OrderedDict[int, Simulator] = OrderedDict()
        n = self.num_envs
        self.scene_seeds = [-1] * n
        self.reset_seeds = [-1] * n
        self.states: list[SimState | None] = [None] * n
        self.tally = EpisodeTally(n)

    # --- envs -----------------------------------------------------------------------------

    def _sim(self, scene_seed: int) -> Simulator:
        sim = self._sims.get(scene_seed)
        if sim is None:
            with self._timed('scene_build'):
                sim = Simulator(cached_scenario(scene_seed), self._sim_config, self.device)
            self._sims[scene_seed] = sim
            while len(self._sims) > self.config.max_cached_sims:
                self._sims.popitem(last=False)
        else:
            self._sims.move_to_end(scene_seed)
        return sim

    def preload(self) -> None:
        """Build the simulators of the scene pool's first `max_cached_sims` seeds, and their
        Gaussians when the policy reads images, before training draws them (what a long
        run reaches once every scene has been met; `bench/rl.py` measures from there)."""
        for seed in self._scene_pool[: self.config.max_cached_sims].tolist():
            sim = self._sim(int(seed))
            if self.policy_config.use_images:
                sim.scene()

    def _state(self, i: int) -> SimState:
        state = self.states[i]
        if state is None:
            raise RuntimeError('call reset() (or load_state_dict) before using the back end')
        return state

    def _new_episode(self, i: int) -> None:
        per = self.config.envs_per_scene
        if per == 1:
            self.scene_seeds[i], self.reset_seeds[i] = draw_episode(self._rng, self._scene_pool)
        else:
            g = i // per
            if self._group_left[g] == 0:
                self._group_scene[g] = draw_scene(self._rng, self._scene_pool)
                self._group_left[g] = per
            self._group_left[g] -= 1
            self.scene_seeds[i] = self._group_scene[g]
            self.reset_seeds[i] = draw_reset_seed(self._rng)
        self.states[i] = self._sim(self.scene_seeds[i]).reset(self.reset_seeds[i])
        self.tally.start(i)

    def _observe(self, i: int, state: SimState | None = None) -> Observation:
        sim = self._sim(self.scene_seeds[i])
        state = self._state(i) if state is None else state
        cfg, images = self.policy_config, None
        if cfg.use_images:
            with self._timed('render'):
                images = list(sim.render_rgb8(state, self.rig, 0, self.config.render_backend))
        return observation_from_core(
            images,
            self.rig,
            sim.ego_state(state),
            sim.route(state),
            sim.detections(state),
            cfg,
            self.device,
        )

    # --- RolloutBackend -------------------------------------------------------------------

    def reset(self, env_ids: Sequence[int] | None = None) -> list[Observation]:
        for i in range(self.num_envs) if env_ids is None else env_ids:
            if not 0 <= i < self.num_envs:
                raise ValueError(f'env id {i} outside [0, {self.num_envs})')
            self._new_episode(int(i))
        return self.observations()

    def observations(self) -> list[Observation]:
        return [self._observe(i) for i in range(self.num_envs)]

    def step(self, actions: Tensor) -> StepResult:  # actions [N, 2] int64
        a = torch.as_tensor(actions)
        if a.shape != (self.num_envs, 2) or a.is_floating_point() or a.dtype == torch.bool:
            raise ValueError(
                f'actions must be integer [{self.num_envs}, 2] anchor indices, '
                f'got {a.dtype} {tuple(a.shape)}'
            )
        self.tally.begin()
        observations: list[Observation] = []
        finals: list[Observation | None] = []
        for i in range(self.num_envs):
            sim = self._sim(self.scene_seeds[i])
            state, out = sim.step(self._state(i), sim.waypoint_from_action(a[i : i + 1].cpu()))
            term, trunc = self.tally.record(
                i, float(out.reward[0]), bool(out.terminated[0]), bool(out.truncated[0])
            )
            final = None
            if term or trunc:
                if trunc:
                    final = self._observe(i, state)
                self._new_episode(i)
            else:
                self.states[i] = state
            finals.append(final)
            observations.append(self._observe(i))
        return self.tally.result(observations, finals, self.steps_left())

    def probe(
        self,
        candidates: Tensor,  # [N, K, T, 2]
        horizon: int,
        gamma: float,
    ) -> Tensor:  # [N, K] float64
        c = self._check_candidates(candidates)
        rows = []
        for i in range(self.num_envs):
            sim = self._sim(self.scene_seeds[i])
            rows.append(
                sim.probe(self._state(i), c[i : i + 1].to(sim.device), horizon, gamma).cpu()
            )
        return torch.cat(rows)

    def steps_left(self) -> Tensor:  # [N] int64
        left = []
        for i in range(self.num_envs):
            sim = self._sim(self.scene_seeds[i])
            left.append(sim.time_limit_steps - int(self._state(i).step[0]))
        return torch.tensor(left, dtype=torch.int64)

    def state_dict(self) -> dict[str, Any]:
        return {
            'config': dataclasses.asdict(self.config),
            'rng': self._rng.bit_generator.state,
            'scene_seeds': list(self.scene_seeds),
            'reset_seeds': list(self.reset_seeds),
            'group_scene': list(self._group_scene),
            'group_left': list(self._group_left),
            'states': [
                {k: v.detach().cpu().clone() for k, v in self._state(i).tensors().items()}
                for i in range(self.num_envs)
            ],
            **self.tally.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if len(state['states']) != self.num_envs:
            raise ValueError(
                f'state holds {len(state["states"])} envs, this back end has {self.num_envs}'
            )
        saved = BackendConfig.from_dict(state['config'])
        if saved != self.config:
            raise ValueError(f'state was saved with {saved}, this back end has {self.config}')
        self._rng.bit_generator.state = state['rng']
        if 'group_scene' in state:
            self._group_scene = [int(s) for s in state['group_scene']]
            self._group_left = [int(s) for s in state['group_left']]
        self.scene_seeds = [int(s) for s in state['scene_seeds']]
        self.reset_seeds = [int(s) for s in state['reset_seeds']]
        self.states = [
            SimState(**{k: v.to(self.device) for k, v in s.items()}) for s in state['states']
        ]
        self.tally.load_state_dict(state)


class BatchedInProcessBackend(InProcessBackend):
    """`InProcessBackend` stepped, probed and observed in batches (module docstring).

    Per call, the envs are grouped by scene seed (each scene is one `Simulator`): a group's
    states are concatenated, stepped (or probed) in one simulator call, and split back; the
    N observations are built per group from the states' tensors (`batched_obs.SceneInputs`)
    and returned as one Observation batch in env order. Episode draws, resets and
    checkpoints are `InProcessBackend`'s, so both give the same episodes for a seed.
    """

    def __init__(
        self,
        config: BackendConfig,
        num_envs: int,
        policy_config: PolicyConfig,
        rig: CameraRig | None = None,
        seed: int = 0,
        device: torch.device | str = 'cpu',
    ) -> None:
        super().__init__(config, num_envs, policy_config, rig, seed, device)
        self._inputs: dict[int, SceneInputs] = {}
        self._anchors = anchor_tensors(self._sim_config.anchor_grid)
        # Group states (a step's result, or a concatenation) beside the per-env states they
        # hold: a step, the observations and the probe then share one group state instead
        # of each concatenating the same states again. Matched by identity, so a reset (a
        # new state object) or load_state_dict leaves an entry unused; each step starts anew.
        self._batches: list[tuple[tuple[SimState, ...], SimState]] = []

    def _scene_inputs(self, scene_seed: int) -> SceneInputs:
        sim = self._sim(scene_seed)
        inputs = self._inputs.get(scene_seed)
        if inputs is None or inputs.sim is not sim:
            inputs = self._inputs[scene_seed] = SceneInputs(sim, self.policy_config)
            if len(self._inputs) > 2 * self.config.max_cached_sims:
                self._inputs = {k: v for k, v in self._inputs.items() if k in self._sims}
        return inputs

    def _groups(self, env_ids: Sequence[int] | None = None) -> dict[int, list[int]]:
        """Scene seed -> the env ids (of `env_ids`, default all) on that scene, in order."""
        groups: dict[int, list[int]] = {}
        for i in range(self.num_envs) if env_ids is None else env_ids:
            groups.setdefault(self.scene_seeds[i], []).append(i)
        return groups

    def _group_state(self, ids: Sequence[int]) -> SimState:
        return self._batch_of([self._state(i) for i in ids])

    def _batch_of(self, states: Sequence[SimState]) -> SimState:
        """`states` as one batch: the known group state when they are one, else their
        concatenation (then known)."""
        if len(states) == 1:
            return states[0]
        for known, group in self._batches:
            same = len(known) == len(states)
            if same and all(a is b for a, b in zip(known, states, strict=True)):
                return group
        group = SimState.cat(states)
        if len(self._batches) >= self.num_envs:  # more than the envs can be in: stale ones
            del self._batches[0]
        self._batches.append((tuple(states), group))
        return group

    def _observe_batch(
        self, states: Sequence[SimState], scene_seeds: Sequence[int]
    ) -> Observation:
        """One Observation of len(states) B = 1 states (of their scenes), in that order."""
        groups: dict[int, list[int]] = {}
        for j, seed in enumerate(scene_seeds):
            groups.setdefault(seed, []).append(j)
        parts, order = [], []
        for seed, ids in groups.items():
            inputs = self._scene_inputs(seed)
            st = self._batch_of([states[j] for j in ids])
            cams = None
            if self.policy_config.use_images:
                with self._timed('render'):
                    frames = [
                        inputs.sim.render_rgb8(st, self.rig, b, self.config.render_backend)
                        for b in range(len(ids))
                    ]
                cams = camera_tensors(frames, self.rig, self.policy_config, self.device)
            parts.append(inputs.observation(st, cams))
            order.extend(ids)
        obs = parts[0] if len(parts) == 1 else Observation.collate(parts)
        if order == sorted(order):
            return obs
        inverse = torch.empty(len(order), dtype=torch.long)
        inverse[torch.tensor(order)] = torch.arange(len(order))
        return obs.select(inverse.to(self.device))

    def observation_batch(self) -> Observation:
        """The N current observations as one batch (B = N)."""
        return self._observe_batch(
            [self._state(i) for i in range(self.num_envs)], self.scene_seeds
        )

    def observations(self) -> Observation:  # type: ignore[override]
        """The N current observations as one batch (`observation_batch`): what the trainer
        acts on (it collates a list and takes a batch as it is)."""
        return self.observation_batch()

    def step(self, actions: Tensor) -> StepResult:  # actions [N, 2] int64
        a = torch.as_tensor(actions)
        if a.shape != (self.num_envs, 2) or a.is_floating_point() or a.dtype == torch.bool:
            raise ValueError(
                f'actions must be integer [{self.num_envs}, 2] anchor indices, '
                f'got {a.dtype} {tuple(a.shape)}'
            )
        a = check_anchor_indices(a.cpu(), self._sim_config.anchor_grid)
        wp = anchor_waypoints(*self._anchors, a).to(self.device)  # [N, 2]
        self.tally.begin()
        finals: list[Observation | None] = [None] * self.num_envs
        ended: list[int] = []
        batches = []
        for seed, ids in self._groups().items():
            sim = self._sim(seed)
            new, out = sim.step(self._group_state(ids), wp[ids])
            rewards = out.reward.tolist()
            terms, truncs = out.terminated.tolist(), out.truncated.tolist()
            split = new.split() if len(ids) > 1 else (new,)
            batches.append((split, new))
            for j, i in enumerate(ids):
                term, trunc = self.tally.record(i, rewards[j], terms[j], truncs[j])
                self.states[i] = split[j]
                if trunc:
                    finals[i] = self._observe_batch([self.states[i]], [seed])
                if term or trunc:
                    ended.append(i)
        self._batches = batches  # the states before this step are gone
        for i in sorted(ended):  # in env order: the episode draws of InProcessBackend
            self._new_episode(i)
        return self.tally.result(self.observation_batch(), finals, self.steps_left())

    def probe(
        self,
        candidates: Tensor,  # [N, K, T, 2]
        horizon: int,
        gamma: float,
    ) -> Tensor:  # [N, K] float64
        c = self._check_candidates(candidates)
        out = torch.empty(c.shape[:2], dtype=torch.float64)
        for seed, ids in self._groups().items():
            sim = self._sim(seed)
            idx = torch.tensor(ids)
            out[idx] = sim.probe(
                self._group_state(ids), c[idx].to(sim.device), horizon, gamma
            ).cpu()
        return out
