"""Small scenarios shared by the simulator tests (cached per process)."""

from __future__ import annotations

from gsdrive_sim.core.procedural import StreetConfig
from gsdrive_sim.core.scenario import Scenario, ScenarioConfig, cached_scenario

SMALL_STREET = StreetConfig(n_gaussians=8_000)
SMALL = ScenarioConfig(street=SMALL_STREET)


def scenario(seed: int, reactive: bool = False) -> Scenario:
    config = ScenarioConfig(street=SMALL_STREET, reactive_agents=reactive)
    return cached_scenario(seed, config)
