"""Closed-loop evaluation in-process: the reference drivers and a policy on real scenes."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from gsdrive_msgs_py.core import RELEASE_ANCHOR_GRID
from gsdrive_policy.core.checkpoint import save_checkpoint
from gsdrive_policy.core.config import FlowConfig, FusionConfig, LogitsConfig, get_config
from gsdrive_policy.core.policy import GSDrivePolicy
from gsdrive_sim.core.drive import run_episodes, snapped_driver
from gsdrive_sim.core.dynamics import DynamicsConfig
from gsdrive_sim.core.procedural import StreetConfig
from gsdrive_sim.core.scenario import ScenarioConfig, cached_scenario
from gsdrive_sim.core.sim import SimConfig, Simulator
from training.closed_loop import (
    REFERENCE_DRIVERS,
    Args,
    as_received,
    evaluate_methods,
    markdown_table,
    policy_driver,
    run,
    summarise,
    trace_to_log,
)
from training.driving_metrics import episode_metrics

SMALL = ScenarioConfig(street=StreetConfig(n_gaussians=5_000))
SEEDS = (20_000, 20_001, 20_002)


def test_reference_drivers_rank_as_they_should() -> None:
    results = evaluate_methods(REFERENCE_DRIVERS, SEEDS, (False, True), scenario_config=SMALL)
    summary = summarise(results)
    expert, snapped = summary['expert']['all'], summary['snapped_expert']['all']
    assert expert['n_episodes'] == 6 and expert['success_rate'] == 1.0
    assert snapped['success_rate'] == 1.0 and snapped['comfortable_fraction'] == 1.0
    assert expert['comfortable_fraction'] == 1.0
    assert summary['stop']['all']['success_rate'] == 0.0
    assert summary['stop']['all']['episode_reward'] < 0.3 * expert['episode_reward']
    table = markdown_table(summary)
    assert table.count('\n') == 2 + len(summary) and '| expert |' in table


def test_snapped_expert_on_the_release_grid_is_what_the_review_measured() -> None:
    # The first release's 9 x 9 grid and dead-beat controller: the snapped expert spikes
    # its acceleration and jerk (8 m/s^2 and 20+ m/s^3 in the review) and fails scenes.
    config = SimConfig(
        anchor_grid=RELEASE_ANCHOR_GRID, dynamics=DynamicsConfig(controller='position')
    )
    metrics = []
    for seed in SEEDS:
        sim = Simulator(cached_scenario(seed, SMALL), config)
        trace = run_episodes(sim, snapped_driver)[0]
        metrics.append(episode_metrics(trace_to_log(trace)))
    assert not any(m.comfortable for m in metrics)
    assert max(m.max_abs_jerk_mps3 for m in metrics) > 10.0


def test_trace_metrics_match_the_trace() -> None:
    sim = Simulator(cached_scenario(SEEDS[0], SMALL), SimConfig())
    trace = run_episodes(sim, REFERENCE_DRIVERS['expert'])[0]
    m = episode_metrics(trace_to_log(trace))
    assert m.episode_reward == pytest.approx(trace.episode_return)
    assert m.mean_speed_mps == pytest.approx(float(trace.speed_mps.mean()))
    a = np.diff(trace.speed_mps) / 0.5
    assert m.max_abs_accel_mps2 == pytest.approx(float(np.abs(a).max()))
    assert m.success and not m.collided and m.route_complete
    assert m.max_steer_rad == pytest.approx(float(np.abs(trace.steer_rad).max()))


def _tiny_policy() -> GSDrivePolicy:
    cfg = dataclasses.replace(
        get_config('image_free'),
        name='tiny',
        fusion=FusionConfig(d_model=32, num_heads=4, num_layers=1, num_queries=2),
        flow=FlowConfig(num_modes=4, d_model=32, num_layers=1),
        logits=LogitsConfig(hidden=32),
    )
    return GSDrivePolicy(cfg, seed=0).eval()


def test_wire_gives_the_route_with_its_edges_as_the_policy_node_joins_them() -> None:
    from gsdrive_msgs_py.core import nuscenes_rig
    from gsdrive_msgs_py.ros import codecs

    sim = Simulator(cached_scenario(SEEDS[1], SMALL), SimConfig())
    state = sim.reset(0)
    route = sim.route(state)
    _, wired, _, _ = as_received(
        sim.ego_state(state), route, sim.detections(state), nuscenes_rig(64, 32)
    )
    left, right = codecs.route_edges_to_paths(route)
    joined = codecs.route_with_edges(
        codecs.route_from_path(codecs.route_to_path(route)), left, right
    )
    assert wired == route == joined and wired.has_edges  # to the bit, edges included
    plain = dataclasses.replace(route, left_edge_xy=None, right_edge_xy=None)
    assert not as_received(
        sim.ego_state(state), plain, sim.detections(state), nuscenes_rig(64, 32)
    )[1].has_edges


def test_a_policy_drives_through_the_node_observation(tmp_path: Path) -> None:
    policy = _tiny_policy()
    sim = Simulator(cached_scenario(SEEDS[1], SMALL), SimConfig())
    seen = []
    drive = policy_driver(policy, rig=None)  # image-free: no rendering

    def spy(s: Simulator, state: object) -> torch.Tensor:
        wp = drive(s, state)
        seen.append(wp)
        return wp

    trace = run_episodes(sim, spy, max_steps=4)[0]
    assert len(trace.reward) == len(seen) >= 1
    grid = sim.config.anchor_grid
    for wp in seen:  # every action is an anchor pair of the grid
        ix, iy = grid.nearest(wp[:, 0].numpy(), wp[:, 1].numpy())
        np.testing.assert_allclose(wp[0].numpy(), grid.waypoint(int(ix[0]), int(iy[0])), atol=1e-6)
    # The CLI: a checkpoint beside the references, a JSON and a Markdown table.
    ck = tmp_path / 'tiny.pt'
    save_checkpoint(ck, policy, step=3)
    out = tmp_path / 'cl.json'
    report = run(
        Args(
            out=out,
            split='val',
            count=1,
            checkpoint=ck,
            modes=('log_replay',),
            methods=('expert',),
        )
    )
    assert set(report['summary']) == {'expert', 'policy'}
    assert json.loads(out.read_text())['meta']['step'] == 3
    assert '| policy |' in out.with_suffix('.md').read_text()
    with pytest.raises(ValueError, match='unknown methods'):
        run(Args(out=out, methods=('oracle',)))
