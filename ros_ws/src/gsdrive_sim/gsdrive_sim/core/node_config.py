"""The sim node's parameters as data, and the configuration they build (no ROS here).

`SIM_NODE_PARAMETERS` lists every parameter the node declares (name, default, description,
range), in declaration order; `SimNodeConfig.from_parameters` turns their values into the
session's and the action gate's configurations, refusing what they refuse.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import NamedTuple

from gsdrive_sim.core.action_gate import ActionGateConfig
from gsdrive_sim.core.reward import REWARD_PARAMETER_PREFIX, RewardConfig
from gsdrive_sim.core.session import SimSessionConfig, parse_seed_list


class ParameterSpec(NamedTuple):
    """One node parameter: every one is read once, at start-up. The fields are the
    arguments of `gsdrive_msgs_py.ros.contract.declare_startup_parameter`, in its order."""

    name: str
    default: object
    description: str
    lo: float | None = None  # the range, inclusive (None: any value of the type)
    hi: float | None = None
    dynamic_typing: bool = False  # takes any type (`-p preload_scenes:=7` is an integer)

    @property
    def integer(self) -> bool:
        """An integer parameter (its range is an integer range)."""
        return isinstance(self.default, int) and not isinstance(self.default, bool)


_P = ParameterSpec
SIM_NODE_PARAMETERS: tuple[ParameterSpec, ...] = (
    _P('scenario_seed', 0, 'Procedural scenario seed used when reset names none', 0, 2**31 - 1),
    _P('scene_file', '', 'Gaussian scene .npz to drive in (empty: procedural)'),
    _P(
        'mode',
        'lockstep',
        "'lockstep' (advance on an action or step call) or 'realtime' (timer at rate_hz)",
    ),
    _P('rate_hz', 2.0, 'Realtime step rate [Hz] (2 Hz = simulated time)', 0.1, 50.0),
    _P(
        'stale_action_timeout_s',
        1.0,
        'Realtime: brake to a stop after this long without an action [s]',
        0.05,
        60.0,
    ),
    # 224 x 128: what the shipped policy trained on, and what holds 10 Hz in realtime
    # beside it on 2 cores (448 x 256 renders 2.6x longer: README, bench/soak.py).
    _P('width', 224, 'Image width [px]', 16, 4096),
    _P('height', 128, 'Image height [px]', 16, 4096),
    _P('max_snapshots', 64, 'Snapshots kept (oldest evicted)', 1, 100000),
    _P('backend', 'auto', 'Rasterizer backend: auto, cpp, cpp_avx2, torch, gsplat'),
    _P('device', 'cpu', "Torch device, e.g. 'cpu' or 'cuda:0'"),
    _P('reactive_agents', False, 'Agents follow IDM and yield instead of the log'),
    _P('auto_reset', False, 'Start the next episode when one ends'),
    _P(
        'lockstep_republish_s',
        1.0,
        'Lockstep: publish the current observation again after this long without the '
        'action that answers it (a policy that started late, or a lost message); '
        '0: never',
        0.0,
        60.0,
    ),
    _P(
        'compile_probe',
        False,
        'Probe through torch.compile: 3x faster probes; the first probe call of a '
        'horizon and agent mode compiles for about a minute on 2 cores',
    ),
    _P(
        'max_cached_scenes',
        4,
        'Procedural scenes whose simulators are kept for later resets (an RL env draws '
        'a new scene every episode)',
        1,
        10000,
    ),
    _P(
        'preload_scenes',
        '',
        'Procedural scene seeds to build before the services come up, e.g. '
        "'0-31,40' or 7 (an RL fleet that draws from them then never stalls "
        'on a first meeting); at most max_cached_scenes',
        dynamic_typing=True,
    ),
    _P('time_limit_steps', 0, "Episode time limit [steps] (0: each scenario's)", 0, 1_000_000),
    _P(
        'lidar_stride',
        4,
        'Pixel step of the rendered depth points published on lidar/points, as the '
        'scenario recorder writes them (0: no points)',
        0,
        64,
    ),
    *(
        _P(
            REWARD_PARAMETER_PREFIX + f.name,
            float(getattr(RewardConfig(), f.name)),
            f'Base reward: RewardConfig.{f.name} (gsdrive_sim.core.reward)',
        )
        for f in fields(RewardConfig)
    ),
)


@dataclass(frozen=True)
class SimNodeConfig:
    """What the sim node's parameters choose.

    Attributes:
        gate: Mode and action timeouts (`ActionGate`).
        session: The simulator session's configuration.
        width, height: Camera image size [px].
        lidar_stride: Pixel step of the published depth points (0: none).
        max_snapshots: Snapshots kept.
        rate_hz: Realtime step rate [Hz].
        auto_reset: Start the next episode when one ends.
    """

    gate: ActionGateConfig
    session: SimSessionConfig
    width: int = 224
    height: int = 128
    lidar_stride: int = 4
    max_snapshots: int = 64
    rate_hz: float = 2.0
    auto_reset: bool = False

    @classmethod
    def from_parameters(cls, values: Mapping[str, object]) -> SimNodeConfig:
        """The configuration of parameter values (name -> value, every name of
        `SIM_NODE_PARAMETERS`).

        Raises:
            ValueError: A value the gate, the session or the reward refuses (naming it).
        """
        v = values
        gate = ActionGateConfig(
            mode=v['mode'],
            stale_action_timeout_s=float(v['stale_action_timeout_s']),
            republish_s=float(v['lockstep_republish_s']),
        )
        session = SimSessionConfig(
            scenario_seed=int(v['scenario_seed']),
            scene_file=v['scene_file'],
            backend=v['backend'],
            device=v['device'],
            reactive_agents=bool(v['reactive_agents']),
            compile_probe=bool(v['compile_probe']),
            time_limit_steps=int(v['time_limit_steps']),
            max_cached_scenes=int(v['max_cached_scenes']),
            preload_scenes=parse_seed_list(str(v['preload_scenes'])),
            reward=RewardConfig(
                **{
                    f.name: float(v[REWARD_PARAMETER_PREFIX + f.name])
                    for f in fields(RewardConfig)
                }
            ),
        )
        return cls(
            gate=gate,
            session=session,
            width=int(v['width']),
            height=int(v['height']),
            lidar_stride=int(v['lidar_stride']),
            max_snapshots=int(v['max_snapshots']),
            rate_hz=float(v['rate_hz']),
            auto_reset=bool(v['auto_reset']),
        )


def default_parameter_values() -> dict[str, object]:
    """Every parameter's default value (name -> value): what a node started bare reads."""
    return {p.name: p.default for p in SIM_NODE_PARAMETERS}
