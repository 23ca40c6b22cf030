"""Wherever a policy meets a simulator in-process, its anchor grid is checked against the
simulator's (AnchorGridMismatch), as the sim node checks an `AnchorAction`'s hash."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from gsdrive_msgs_py.core import RELEASE_ANCHOR_GRID, AnchorGridMismatch
from gsdrive_policy.core.config import get_config
from gsdrive_policy.core.policy import GSDrivePolicy
from gsdrive_sim.core.scenario import cached_scenario, split_seeds
from gsdrive_sim.core.sim import SimConfig, Simulator
from training import dagger
from training.closed_loop import policy_driver
from training.rl.backend import BackendConfig, BatchedInProcessBackend, InProcessBackend

RELEASE_CFG = dataclasses.replace(get_config('tiny_state'), grid=RELEASE_ANCHOR_GRID)


@pytest.mark.parametrize('cls', [InProcessBackend, BatchedInProcessBackend])
def test_backend_refuses_a_policy_on_another_grid(cls: type) -> None:
    with pytest.raises(AnchorGridMismatch, match="policy config 'tiny_state'"):
        cls(BackendConfig(scene_count=1), 2, RELEASE_CFG)
    cls(BackendConfig(scene_count=1), 2, get_config('tiny_state'))  # the sim's grid: fine


def test_closed_loop_driver_refuses_a_policy_on_another_grid() -> None:
    torch.manual_seed(0)
    policy = GSDrivePolicy(RELEASE_CFG).eval()
    sim = Simulator(cached_scenario(split_seeds('val')[0]), SimConfig())
    drive = policy_driver(policy, rig=None)
    with pytest.raises(AnchorGridMismatch, match='expected'):
        drive(sim, sim.reset(0))


def test_dagger_collection_refuses_a_policy_on_another_grid(tmp_path: Path) -> None:
    args = dagger.Args(out_dir=tmp_path, train_scenes=1, iterations=1)
    with pytest.raises(AnchorGridMismatch, match='policy config'):
        dagger.collect(args, 0, None, RELEASE_CFG, None, progress=False)
