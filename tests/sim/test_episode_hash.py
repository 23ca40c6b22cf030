"""A recorded 40-step episode hashes the same as it did before the simulator was split into
its rooms (issue 24): two copies of the log expert's drive, their states, step outputs,
probe returns and anchors, and every view the node publishes (ego state, route with road
edges, detections, the render-free observation, route and edges ahead), bit for bit, with
reset and action noise, in both agent modes.

The hashes were taken from the code before the split. They change when the numbers do (the
scenario generator, the dynamics, the reward, torch's kernels): regenerate them then, with
`python tests/sim/test_episode_hash.py`, after checking that the change is meant.
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest
import torch
from _sim_helpers import scenario

from gsdrive_sim.core.sim import SimConfig, Simulator

STEPS = 40
SEED = 7
PROBE_EVERY = 8
# (agent mode) -> sha256 of the episode, recorded with the code before the split.
EXPECTED = {
    'log': 'a9a12c11e79beb40a875a839f17112092b145cb484c921b20d5332ea0d11b4bc',
    'reactive': '08a5f38692d398b469406ca3ab2f030a0295521b4cd2a1af29608c6598debf74',
}


def _feed(h: hashlib._Hash, value: object) -> None:
    """Hash a value exactly: tensor and array bytes, dtypes and shapes, fields by name."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().contiguous().numpy()
    if isinstance(value, np.ndarray):
        h.update(f'{value.dtype}{value.shape}'.encode())
        h.update(np.ascontiguousarray(value).tobytes())
    elif isinstance(value, tuple) and hasattr(value, '_fields'):
        for name in value._fields:
            h.update(name.encode())
            _feed(h, getattr(value, name))
    elif dataclasses.is_dataclass(value):
        for f in dataclasses.fields(value):
            h.update(f.name.encode())
            _feed(h, getattr(value, f.name))
    elif isinstance(value, (list, tuple)):
        for v in value:
            _feed(h, v)
    else:
        h.update(repr(value).encode())


def episode_hash(reactive: bool) -> str:
    """sha256 of a 40-step episode of two copies (fixed seeds, lockstep) and its views."""
    config = SimConfig(
        time_limit_steps=60,
        reset_lateral_noise_m=0.3,
        reset_yaw_noise_rad=0.02,
        reset_speed_noise_mps=0.5,
        action_noise_m=0.05,
    )
    sim = Simulator(scenario(21, reactive), config)
    h = hashlib.sha256()
    state = sim.reset_batch([SEED, SEED + 1])
    ds = torch.tensor([2.0, 2.5], dtype=torch.float64)  # lane keeping at 4 and 5 m/s
    k = 3
    for i in range(STEPS):
        _feed(h, state.tensors())
        b = i % 2
        _feed(
            h,
            [
                sim.ego_state(state, b),
                sim.route(state, b),
                sim.detections(state, b),
                sim.observation(state, b),
                sim.route_ahead(state),
                sim.road_edges_ahead(state),
                sim.stamp_ns(state, b),
            ],
        )
        wp = sim.expert_waypoint(state)  # [2, 2]
        _feed(h, [wp, sim.nearest_action(wp), sim.lane_keeping_waypoint(state, ds)])
        if i % PROBE_EVERY == 0:
            traj = torch.stack([wp * (j + 1) for j in range(6)], dim=1)[:, None].repeat(1, k, 1, 1)
            traj[..., 1] += torch.linspace(-1.0, 1.0, k, dtype=torch.float64)[None, :, None]
            _feed(h, sim.probe(state, traj, 8, 0.9, return_actions=True))
        action = sim.nearest_action(wp)
        state, out = sim.step(state, sim.waypoint_from_action(action) if i % 2 else wp)
        _feed(h, out)
    # Both copies drive every step (they complete the route on the last one).
    assert state.step.tolist() == [STEPS, STEPS]
    _feed(h, state.tensors())
    return h.hexdigest()


@pytest.mark.parametrize('mode', ['log', 'reactive'])
def test_a_recorded_episode_hashes_as_before_the_split(mode: str) -> None:
    assert episode_hash(mode == 'reactive') == EXPECTED[mode]


if __name__ == '__main__':
    for mode in EXPECTED:
        print(f"    '{mode}': '{episode_hash(mode == 'reactive')}',")  # noqa: T201
