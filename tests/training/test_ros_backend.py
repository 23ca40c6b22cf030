"""The ROS back end of the RL stage (`training.rl.ros_backend`) against two sim nodes.

The two nodes start once for the module (112 x 64, the policy's input size). The tests:
the same seed and actions give the same observations, rewards and auto-resets as the
in-process back end; the trainer runs two updates over ROS; a node that dies mid-rollout
is named in the error, promptly.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from conftest import wait_until
from gsdrive_msgs_py.core import nuscenes_rig
from gsdrive_policy.core.config import FlowConfig, FusionConfig, LogitsConfig, get_config
from gsdrive_policy.core.policy import GSDrivePolicy
from training.rl.backend import BackendConfig, InProcessBackend
from training.rl.ppo import Args, train
from training.rl.ppo_math import PPOConfig
from training.rl.ros_backend import (
    RosBackend,
    RosBackendConfig,
    RosBackendError,
    start_sim_nodes,
)
from training.ros_processes import NodeProcess

pytestmark = pytest.mark.ros

NAMESPACES = ('/rl_test0', '/rl_test1')
TIME_LIMIT = 2  # steps: env 0 truncates before its collision at step 3 (below)
# Fixed anchor actions (x, y) per env: env 1 ends its first episode at step 1 and env 0 at
# step 3 (collisions), so the run holds auto-resets.
ACTIONS = torch.tensor([[120, 60], [60, 0]])
PRELOAD = 2


def tiny_policy() -> GSDrivePolicy:
    """test_ppo_train's tiny image-free policy."""
    base = get_config('image_free')
    cfg = dataclasses.replace(
        base,
        fusion=FusionConfig(d_model=32, num_heads=2, num_layers=1, num_queries=4),
        flow=FlowConfig(d_model=32, num_layers=1, num_modes=8),
        logits=LogitsConfig(hidden=32),
    )
    return GSDrivePolicy(cfg, seed=0)


@pytest.fixture(scope='module')
def nodes(tmp_path_factory: pytest.TempPathFactory) -> Iterator[list[NodeProcess]]:
    # preload_scenes: the nodes build the first PRELOAD train scenes before serving (the
    # back ends below still draw from the whole split).
    config = RosBackendConfig(
        namespaces=NAMESPACES,
        time_limit_steps=TIME_LIMIT,
        log_dir=tmp_path_factory.mktemp('sim_nodes'),
        preload_scenes=True,
        scene_count=PRELOAD,
    )
    procs = start_sim_nodes(config)
    yield procs
    for proc in procs:
        proc.kill()


def backend_config(**changes: object) -> RosBackendConfig:
    return dataclasses.replace(
        RosBackendConfig(namespaces=NAMESPACES, call_timeout_s=60.0, time_limit_steps=TIME_LIMIT),
        **changes,
    )


def assert_same_observation(a, b, what: str) -> None:
    for name in ('images', 'K', 'detections', 'detection_mask', 'ego'):
        x, y = getattr(a, name), getattr(b, name)
        if x is None or y is None:
            assert x is None and y is None, f'{what}: {name}'
            continue
        assert torch.equal(x, y), f'{what}: {name} differs'
    # The extrinsics and the ego yaw travel as quaternions (module docstring): the camera
    # poses equal to 1e-15, the route in the ego frame to 1e-15 m (seen: 1.4e-17 m once).
    torch.testing.assert_close(a.T_ego_camera, b.T_ego_camera, rtol=0.0, atol=1e-15)
    torch.testing.assert_close(a.route, b.route, rtol=0.0, atol=1e-15)


@pytest.mark.timeout(120)
def test_started_nodes_preloaded_the_scene_pool(nodes: list[NodeProcess]) -> None:
    """`preload_scenes` reaches the started nodes: each built the pool before serving."""
    for proc in nodes:
        wait_until(
            lambda p=proc: f'preloaded {PRELOAD} scenes' in p.log_path.read_text(),
            60.0,
            f'{proc.name} preloading',
        )


@pytest.mark.timeout(240)
def test_same_trajectories_as_in_process(nodes: list[NodeProcess]) -> None:
    cfg = get_config('small')
    rig = nuscenes_rig(cfg.image_width, cfg.image_height)
    local = InProcessBackend(BackendConfig(time_limit_steps=TIME_LIMIT), 2, cfg, rig, seed=0)
    with RosBackend(backend_config(), cfg, seed=0, processes=nodes) as ros:
        obs_ros, obs_local = ros.reset(), local.reset()
        assert [e.scene_seed for e in ros.envs] == local.scene_seeds
        assert [e.reset_seed for e in ros.envs] == local.reset_seeds
        for i in range(2):
            assert_same_observation(obs_ros[i], obs_local[i], f'reset env {i}')
        assert torch.equal(ros.steps_left(), local.steps_left())
        candidates = (
            torch.linspace(0.5, 6.0, 6)[None, None, :, None].expand(2, 3, 6, 2)
            * torch.tensor([1.0, 0.05])
            * torch.tensor([1.0, 2.0, 3.0])[None, :, None, None]
        )
        resets = truncations = 0
        for t in range(6):
            a, b = ros.step(ACTIONS), local.step(ACTIONS)
            for field in ('reward', 'terminated', 'truncated', 'steps_left', 'episode_length'):
                assert torch.equal(getattr(a, field), getattr(b, field)), f'step {t}: {field}'
            torch.testing.assert_close(
                a.episode_return, b.episode_return, equal_nan=True, rtol=0.0, atol=0.0
            )
            for i in range(2):
                assert_same_observation(a.observations[i], b.observations[i], f'step {t} {i}')
            resets += int((a.terminated | a.truncated).sum())
            truncations += int(a.truncated.sum())
            for i in range(2):  # the true last observation of a truncated episode
                if bool(a.truncated[i]):
                    assert_same_observation(
                        a.final_observations[i],
                        b.final_observations[i],
                        f'final observation, step {t} {i}',
                    )
            assert torch.equal(
                ros.probe(candidates.float(), 4, 0.9), local.probe(candidates.float(), 4, 0.9)
            ), f'probe at step {t}'
        assert resets >= 2 and truncations >= 1  # the nodes' time limit (TIME_LIMIT)
        assert [e.scene_seed for e in ros.envs] == local.scene_seeds

        # Resume: a fresh state_dict replayed on the nodes continues the same way.
        state = ros.state_dict()
        ros.load_state_dict(state)
        a, b = ros.step(ACTIONS), local.step(ACTIONS)
        assert torch.equal(a.reward, b.reward)
        for i in range(2):
            assert_same_observation(a.observations[i], b.observations[i], f'resumed {i}')


@pytest.mark.timeout(240)
def test_a_road_edge_policy_gets_the_edges_as_in_process(nodes: list[NodeProcess]) -> None:
    """A `_map` config's observations carry the road edges from the nodes' edge topics,
    episode after episode (auto-resets included), as the in-process back end's."""
    cfg = get_config('image_free_map')
    local = InProcessBackend(BackendConfig(time_limit_steps=TIME_LIMIT), 2, cfg, None, seed=0)
    with RosBackend(backend_config(), cfg, seed=0, processes=nodes) as ros:
        assert all({'left_edge', 'right_edge'} <= set(env.episode_streams) for env in ros.envs)
        pairs = [(ros.reset(), local.reset())]
        resets = 0
        for _ in range(3):
            a, b = ros.step(ACTIONS), local.step(ACTIONS)
            pairs.append((a.observations, b.observations))
            resets += int((a.terminated | a.truncated).sum())
        assert resets >= 1
        for k, (obs_ros, obs_local) in enumerate(pairs):
            for i in range(2):
                a, b = obs_ros[i], obs_local[i]
                assert_same_observation(a, b, f'step {k} env {i}')
                assert a.road_edges is not None and b.road_edges is not None
                # The ego yaw travels as a quaternion (as for the route points).
                torch.testing.assert_close(a.road_edges, b.road_edges, rtol=0.0, atol=1e-15)


@pytest.mark.timeout(240)
def test_trainer_runs_two_updates_over_ros(nodes: list[NodeProcess], tmp_path: Path) -> None:
    policy = tiny_policy()
    args = Args(
        out_dir=tmp_path,
        init=None,
        updates=2,
        progress=False,
        checkpoint_every=100,
        ppo=PPOConfig(value_warmup_updates=1, num_envs=2, num_steps=4),
    )
    before = {k: v.detach().clone() for k, v in policy.named_parameters()}
    with RosBackend(backend_config(), policy.cfg, seed=0, processes=nodes) as backend:
        # The fleet in the standard form: each node moved by `-r __ns:=`, with its own name
        # and its TF in its namespace.
        graph = {(name, ns) for name, ns in backend.node.get_node_names_and_namespaces()}
        assert {('gsdrive_sim', ns) for ns in NAMESPACES} <= graph, graph
        topics = {t for t, _ in backend.node.get_topic_names_and_types()}
        assert {f'{ns}/tf_static' for ns in NAMESPACES} <= topics, topics
        last = train(args, policy, backend)
        assert backend.episodes >= 2
    assert last.is_file()
    moved = [k for k, v in policy.named_parameters() if not torch.equal(v, before[k])]
    assert moved, 'two updates changed no parameter'


@pytest.mark.timeout(120)
def test_dead_node_is_named(nodes: list[NodeProcess]) -> None:
    cfg = tiny_policy().cfg
    with RosBackend(backend_config(call_timeout_s=30.0), cfg, seed=0, processes=nodes) as ros:
        ros.reset()
        nodes[1].kill()
        t0 = time.monotonic()
        with pytest.raises(RosBackendError, match='/rl_test1'):
            for _ in range(3):
                ros.step(ACTIONS)
        assert time.monotonic() - t0 < 10.0
