"""One simulated episode at a time, as the sim node needs it (batch size 1).

`SimSession` holds the current `SimState` (immutable; the session only swaps the
reference), turns the core's tensors into the contract's core types, and refuses what the
node must refuse (step before reset or after the episode ended, NaN waypoints, a scene
file that does not exist).
"""

from __future__ import annotations

import ctypes
import logging
import re
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from gsdrive_msgs_py.core import CameraRig, Detections, EgoState, Route, StepReport
from gsdrive_sim.core.log_scenario import METADATA_KEY as LOG_SCENARIO_KEY
from gsdrive_sim.core.log_scenario import scenario_from_json
from gsdrive_sim.core.render_rig import depth_points, to_rgb8
from gsdrive_sim.core.reward import RewardConfig
from gsdrive_sim.core.scenario import Scenario, cached_scenario
from gsdrive_sim.core.scene import GaussianScene
from gsdrive_sim.core.sim import SimConfig, Simulator, StepOutput

log = logging.getLogger(__name__)


# Probe bounds: a trainer probes K <= 10 candidates over H <= 15 steps (the paper's
# ablation range); these leave room and keep one call to well under a second.
MAX_PROBE_CANDIDATES = 64
MAX_PROBE_HORIZON = 64
# Procedural scenario seeds (the `scenario_seed` parameter's range).
MAX_SCENARIO_SEED = 2**31 - 1


class SimSessionError(RuntimeError):
    """A request the current episode cannot serve (the node answers it as an error)."""


@dataclass(frozen=True)
class SimSessionConfig:
    """What the node's parameters choose.

    Attributes:
        scenario_seed: Procedural scenario used when a reset names none.
        scene_file: Gaussian scene file to drive in instead ('' = procedural).
        backend: Rasterizer backend.
        device: Torch device.
        reactive_agents: IDM agents that yield, instead of log replay.
        compile_probe: Probe through torch.compile (`SimConfig.compile_probe`).
        time_limit_steps: Episode time limit [steps] (0: each scenario's; the RL back ends'
            `time_limit_steps`).
        reward: Base reward of every step and probe (the RL baselines change it: RAD's
            event rewards).
        max_cached_scenes: Procedural scenes whose simulators are kept (least recently used
            evicted): a reset to one of them reuses its Gaussians and renderer instead of
            building them again (0.4-0.9 s here). An RL env draws a new scene every episode.
        preload_scenes: Procedural scene seeds whose simulators (scenario, Gaussians) are
            built before the node serves anything (`SimSession.preload`): a fleet that
            will draw from them pays the builds at start-up, not as a stalled reset in the
            middle of a rollout. At most `max_cached_scenes` of them.
    """

    scenario_seed: int = 0
    scene_file: str = ''
    backend: str = 'auto'
    device: str = 'cpu'
    reactive_agents: bool = False
    compile_probe: bool = False
    time_limit_steps: int = 0
    reward: RewardConfig = field(default_factory=RewardConfig)
    max_cached_scenes: int = 4
    preload_scenes: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.max_cached_scenes < 1:
            raise ValueError(f'max_cached_scenes must be >= 1, got {self.max_cached_scenes}')
        bad = [s for s in self.preload_scenes if not 0 <= int(s) < 2**31]
        if bad:
            raise ValueError(f'preload_scenes must be procedural seeds in [0, 2^31), got {bad}')
        if len(set(self.preload_scenes)) > self.max_cached_scenes:
            raise ValueError(
                f'preload_scenes names {len(set(self.preload_scenes))} scenes, '
                f'more than max_cached_scenes ({self.max_cached_scenes}) keeps'
            )


_ASCII_DIGITS = re.compile(r'[0-9]+')


def parse_scene_seed(scene_id: str) -> int | None:
    """A procedural scene id -> its seed; None when `scene_id` is no number (a scene file).

    A seed is ASCII digits only (`str.isdigit` also takes '²' and other digits `int`
    refuses) within the `scenario_seed` parameter's range [0, 2^31).

    Raises:
        SimSessionError: ASCII digits out of range.
    """
    if not _ASCII_DIGITS.fullmatch(scene_id):
        return None
    if len(scene_id) > 10 or int(scene_id) > MAX_SCENARIO_SEED:
        raise SimSessionError(
            f'procedural scene id {_shown(scene_id)} is out of range: '
            f'seeds are in [0, {MAX_SCENARIO_SEED}]'
        )
    return int(scene_id)


def _shown(text: str, limit: int = 80) -> str:
    """repr of a request's string, cut to `limit` characters (a fuzzer sends megabytes)."""
    return repr(text) if len(text) <= limit else repr(text[:limit]) + f'... ({len(text)} chars)'


def release_freed_memory() -> bool:
    """Hand the heap's free pages back to the OS (glibc `malloc_trim`: 6-20 ms); True when
    pages went back, False when none did or the C library has no such call.

    What an episode allocates (renders, states, messages) is freed when the next one
    starts, but glibc keeps freed heap pages, and `scripts/env.sh` raises its trim
    threshold to 1 GB so that the trainers' large tensors are not returned and fetched
    again every iteration. A node that runs episode after episode for days then shows a
    resident size that creeps up with every heap high-water mark (0.86 MB a minute over
    395 auto-reset episodes); trimming at each reset keeps it flat.
    """
    global _LIBC
    if _LIBC is None:
        try:
            _LIBC = ctypes.CDLL('libc.so.6')
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _LIBC = False
    return bool(_LIBC) and bool(_LIBC.malloc_trim(0))


_LIBC: ctypes.CDLL | bool | None = None


def parse_seed_list(text: str) -> tuple[int, ...]:
    """'0-31,40,45-47' -> (0, ..., 31, 40, 45, 46, 47); '' -> (). Order kept, repeats dropped.

    Raises:
        ValueError: A token that is not a seed or an ascending range 'a-b'.
    """
    seeds: dict[int, None] = {}
    for token in (t.strip() for t in text.split(',')):
        if not token:
            continue
        lo, sep, hi = token.partition('-')
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(
                f"bad scene seed {token!r} in {text!r}: write seeds and ranges such as '0-31,40'"
            )
        first, last = int(lo), int(hi) if sep else int(lo)
        if last < first:
            raise ValueError(f'bad scene range {token!r} in {text!r}: it runs backwards')
        seeds.update(dict.fromkeys(range(first, last + 1)))
    return tuple(seeds)


class SensorFrame(NamedTuple):
    """One render of the rig: camera name -> [H, W, 3] uint8 RGB, and [P, 3] float32 depth
    points in the ego frame (None when not asked for)."""

    images: dict[str, np.ndarray]
    points: np.ndarray | None


class SimSession:
    """The node's episode: reset, step, probe, render, restore."""

    def __init__(self, config: SimSessionConfig, rig: CameraRig) -> None:
        self.config = config
        self.rig = rig
        self.device = torch.device(config.device)
        self.sim: Simulator | None = None
        self.state = None
        self.seed = 0
        self._scene_file: str | None = None  # the scene file of the current episode
        self._sims: OrderedDict[int, Simulator] = OrderedDict()  # procedural, by seed

    @property
    def ready(self) -> bool:
        return self.state is not None

    @property
    def done(self) -> bool:
        return bool(self.sim.done(self.state)[0]) if self.ready else False

    def running_stamp_ns(self) -> int | None:
        """The current observation's stamp [ns] while an episode runs; None before the
        first reset and after the episode's end (what an action may still answer)."""
        return self.stamp_ns() if self.ready and not self.done else None

    def _scenario(self, scene_id: str) -> tuple[Scenario, GaussianScene | None, str]:
        """(scenario, scene loaded from a file or None, description) of a reset request."""
        source = scene_id or self.config.scene_file
        if not source:
            seed = self.config.scenario_seed
        elif (seed := parse_scene_seed(source)) is None:
            path = Path(source)
            try:
                found = path.is_file()
            except (OSError, ValueError) as exc:  # a name too long, a NUL byte
                why = exc.strerror if isinstance(exc, OSError) else str(exc)
                raise SimSessionError(
                    f'scene id {_shown(source)} is neither a procedural '
                    f'seed nor a readable path ({why})'
                ) from exc
            if not found:
                raise SimSessionError(
                    f'scene file {_shown(source)} not found (a procedural '
                    'scene id is ASCII digits, a seed in [0, 2^31))'
                )
            try:
                scene = GaussianScene.load(path, self.device)
            except ValueError as exc:
                raise SimSessionError(str(exc)) from exc
            if LOG_SCENARIO_KEY in scene.metadata:  # a scene reconstructed from a log
                if scene.road_map is None:
                    raise SimSessionError(f'scene file {path} has a log scenario but no road map')
                try:
                    scenario = scenario_from_json(scene.metadata[LOG_SCENARIO_KEY], scene.road_map)
                except ValueError as exc:
                    raise SimSessionError(f'scene file {path}: {exc}') from exc
                return scenario, scene, f'scene {path} (log scenario)'
            seed = scene.metadata.get('seed')
            if not isinstance(seed, int):
                raise SimSessionError(
                    f'scene file {path} names no procedural seed and no log '
                    'scenario in its metadata; its scenario cannot be drawn'
                )
            return cached_scenario(seed), scene, f'scene {path} (scenario {seed})'
        return cached_scenario(seed), None, f'procedural scenario {seed}'

    def reset(self, scene_id: str, seed: int) -> str:
        """Start an episode (scene_id: '' = configured, digits = procedural seed, or a
        scene file); returns a one-line summary."""
        if not 0 <= int(seed) < 2**63:
            raise SimSessionError(f'seed must be in [0, 2^63), got {seed}')
        scenario, scene, what = self._scenario(scene_id)
        if scene is None and scenario.seed in self._sims:
            sim = self._sims[scenario.seed]  # a procedural scene met before: its renderer
        else:
            # Built aside and swapped in at the end: a failed reset leaves the episode as
            # it was.
            sim = self._simulator(scenario)
            if scene is not None:
                try:
                    sim.use_scene(scene)
                except ValueError as exc:
                    raise SimSessionError(str(exc)) from exc
        state = sim.reset(seed=int(seed))
        if scene is None:
            self._keep(scenario.seed, sim)
        self._scene_file = None if scene is None else scene_id or self.config.scene_file
        self.sim, self.seed, self.state = sim, int(seed), state
        return f'{what}, seed {self.seed}'

    def preload(self) -> float:
        """Build the simulators of `config.preload_scenes` (scenario and Gaussians) into
        the scene cache; returns the seconds it took. No episode starts."""
        t0 = time.perf_counter()
        for seed in self.config.preload_scenes:
            if seed not in self._sims:
                sim = self._simulator(cached_scenario(int(seed)))
                sim.scene()  # the Gaussians a first render would build
                self._keep(int(seed), sim)
        return time.perf_counter() - t0

    def _simulator(self, scenario: Scenario) -> Simulator:
        config = SimConfig(
            reactive_agents=self.config.reactive_agents or None,
            compile_probe=self.config.compile_probe,
            time_limit_steps=self.config.time_limit_steps or None,
            reward=self.config.reward,
        )
        return Simulator(scenario, config, device=self.device)

    def _keep(self, seed: int, sim: Simulator) -> None:
        """Cache a procedural scene's simulator (least recently used evicted)."""
        self._sims[seed] = sim
        self._sims.move_to_end(seed)
        while len(self._sims) > self.config.max_cached_scenes:
            self._sims.popitem(last=False)

    def _require(self) -> None:
        if not self.ready:
            raise SimSessionError('no episode: call reset first')

    def step(self, waypoint_xy: np.ndarray) -> StepReport:
        """Advance 0.5 s towards a waypoint [2] in the ego frame [m]."""
        self._require()
        if self.done:
            raise SimSessionError('the episode has ended: call reset')
        wp = np.asarray(waypoint_xy, dtype=np.float64).reshape(2)
        if not np.isfinite(wp).all():
            raise SimSessionError(f'waypoint has NaN/inf: {wp.tolist()}')
        self.state, out = self.sim.step(self.state, torch.tensor(wp[None], device=self.device))
        return step_report(out)

    def probe(self, trajectories_xy: np.ndarray, horizon: int, gamma: float) -> np.ndarray:
        """Discounted returns [K] of K candidate trajectories [K, T, 2] (ego frame)."""
        self._require()
        if self.done:
            raise SimSessionError('the episode has ended: nothing to probe (call reset)')
        if not (1 <= horizon <= MAX_PROBE_HORIZON) or not 0.0 < gamma <= 1.0:
            raise SimSessionError(
                f'probe needs horizon in [1, {MAX_PROBE_HORIZON}] and gamma '
                f'in (0, 1], got {horizon} and {gamma}'
            )
        arr = np.asarray(trajectories_xy, dtype=np.float64)
        if arr.ndim != 3 or not 1 <= arr.shape[0] <= MAX_PROBE_CANDIDATES:
            raise SimSessionError(
                f'probe takes 1 to {MAX_PROBE_CANDIDATES} candidates '
                f'[K, T, 2], got shape {list(arr.shape)}'
            )
        traj = torch.as_tensor(arr, device=self.device)[None]
        return self.sim.probe(self.state, traj, horizon=horizon, gamma=gamma)[0].cpu().numpy()

    def restore(self, state) -> None:
        self.state = state

    def render(self) -> dict[str, np.ndarray]:
        """Camera name -> [H, W, 3] uint8 RGB of the current state."""
        return self.render_sensors(0).images

    def render_sensors(self, lidar_stride: int) -> SensorFrame:
        """The cameras of the current state and, from the same render, the depth points
        every `lidar_stride`-th pixel (`render_rig.depth_points`; 0: none), as the
        scenario recorder writes them."""
        self._require()
        out = self.sim.render(self.state, self.rig, 0, self.config.backend)
        rgb = to_rgb8(out.color)
        images = {cam.name: rgb[i] for i, cam in enumerate(self.rig.cameras)}
        points = depth_points(out, self.rig, lidar_stride).numpy() if lidar_stride else None
        return SensorFrame(images, points)

    def braking_waypoint(self) -> np.ndarray:
        """The waypoint of a comfortable stop that keeps to the lane: the speed controller
        ends a step at the waypoint's mean speed, so (v - 3 m/s^2 * dt) dt ahead, along the
        pure-pursuit arc toward the route (straight ahead would leave a curve for the
        parked cars on its outside)."""
        self._require()
        v = max(self.ego_state().speed_mps, 0.0)
        dt, decel = self.sim.config.dynamics.dt_s, 3.0
        ds = max(v - decel * dt, 0.0) * dt
        if ds <= 1e-6:
            return np.zeros(2)
        wp = self.sim.lane_keeping_waypoint(
            self.state, torch.tensor([ds], dtype=torch.float64, device=self.device)
        )
        return wp[0].cpu().numpy()

    def stamp_ns(self) -> int:
        self._require()
        return self.sim.stamp_ns(self.state, 0)

    def ego_state(self) -> EgoState:
        self._require()
        return self.sim.ego_state(self.state, 0)

    def detections(self) -> Detections:
        self._require()
        return self.sim.detections(self.state, 0)

    def route(self) -> Route:
        self._require()
        return self.sim.route(self.state, 0)


def step_report(out: StepOutput, b: int = 0) -> StepReport:
    """Batch element b of a simulator step as the contract's StepReport (comfort terms
    summed)."""
    info = out.info
    terms = {name: float(getattr(out.terms, name)[b]) for name in out.terms._fields}
    terms['comfort'] = terms.pop('comfort_accel') + terms.pop('comfort_jerk')
    return StepReport(
        reward=float(out.reward[b]),
        terminated=bool(out.terminated[b]),
        truncated=bool(out.truncated[b]),
        terms=terms,
        collided_dynamic=bool(info.collided_dynamic[b]),
        collided_static=bool(info.collided_static[b]),
        off_road=bool(info.off_road[b]),
        deviated=bool(info.deviated[b]),
        wrong_way=bool(info.wrong_way[b]),
        route_complete=bool(info.route_complete[b]),
        time_limit=bool(info.time_limit[b]),
        progress_m=float(info.progress_m[b]),
        route_progress_m=float(info.route_progress_m[b]),
        lateral_offset_m=float(info.lateral_offset_m[b]),
        heading_error_rad=float(info.heading_error_rad[b]),
        step_index=int(info.step_index[b]),
    )
