"""The sim node's pure rest beside its action gate: the parameter table and the
configuration it builds (`core.node_config`), and the node's end-of-episode line and
failure reasons (`core.node_report`)."""

from __future__ import annotations

from dataclasses import fields

import pytest

from gsdrive_msgs_py.core import STEP_REWARD_TERMS, StepReport
from gsdrive_sim.core.action_gate import ActionGateConfig
from gsdrive_sim.core.node_config import (
    SIM_NODE_PARAMETERS,
    SimNodeConfig,
    default_parameter_values,
)
from gsdrive_sim.core.node_report import FailureLog, episode_end_message, episode_outcome
from gsdrive_sim.core.reward import REWARD_PARAMETER_PREFIX, RewardConfig
from gsdrive_sim.core.session import SimSessionConfig

EVENTS = (
    'collided_dynamic',
    'collided_static',
    'off_road',
    'deviated',
    'wrong_way',
    'route_complete',
    'time_limit',
)


def _values(**changed: object) -> dict[str, object]:
    v = default_parameter_values()
    v.update({k.replace('__', '.'): x for k, x in changed.items()})
    return v


def test_the_defaults_build_the_default_configurations() -> None:
    c = SimNodeConfig.from_parameters(_values())
    assert c.gate == ActionGateConfig('lockstep', 1.0, 1.0)
    assert c.session == SimSessionConfig()  # reward included: RewardConfig()
    assert (c.width, c.height, c.lidar_stride, c.max_snapshots) == (224, 128, 4, 64)
    assert (c.rate_hz, c.auto_reset) == (2.0, False)


def test_every_parameter_is_declared_once_with_a_fitting_range() -> None:
    names = [p.name for p in SIM_NODE_PARAMETERS]
    assert len(names) == len(set(names))
    reward = {REWARD_PARAMETER_PREFIX + f.name for f in fields(RewardConfig)}
    assert reward <= set(names) and len(names) == 18 + len(reward)
    by = {p.name: p for p in SIM_NODE_PARAMETERS}
    assert by['width'].integer and (by['width'].lo, by['width'].hi) == (16, 4096)
    assert not by['rate_hz'].integer and (by['rate_hz'].lo, by['rate_hz'].hi) == (0.1, 50.0)
    assert not by['auto_reset'].integer and by['auto_reset'].lo is None  # a bool is no int
    assert by['preload_scenes'].dynamic_typing
    assert sum(p.dynamic_typing for p in SIM_NODE_PARAMETERS) == 1
    for p in SIM_NODE_PARAMETERS:
        assert p.lo is None or p.lo <= p.default <= p.hi, p


def test_parameter_values_reach_the_configurations() -> None:
    c = SimNodeConfig.from_parameters(
        _values(
            mode='realtime',
            stale_action_timeout_s=0.2,
            lockstep_republish_s=0.0,
            scenario_seed=3,
            preload_scenes=7,
            max_cached_scenes=2,
            width=32,
            height=16,
            reactive_agents=True,
            auto_reset=True,
            reward__collision_penalty=2.5,
        )
    )
    assert c.gate == ActionGateConfig('realtime', 0.2, 0.0)
    assert c.session.scenario_seed == 3 and c.session.preload_scenes == (7,)
    assert c.session.reactive_agents and c.auto_reset and (c.width, c.height) == (32, 16)
    assert c.session.reward.collision_penalty == 2.5
    assert SimNodeConfig.from_parameters(
        _values(preload_scenes='3-4,6')
    ).session.preload_scenes == (3, 4, 6)


@pytest.mark.parametrize(
    ('changed', 'match'),
    [
        ({'mode': 'fast'}, "mode must be 'lockstep' or 'realtime', got 'fast'"),
        ({'preload_scenes': '3,x'}, 'bad scene seed'),
        ({'preload_scenes': '0-9', 'max_cached_scenes': 3}, 'more than max_cached'),
        ({'reward__collision_penalty': -1.0}, 'collision_penalty'),
    ],
)
def test_bad_values_are_refused_naming_them(changed: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SimNodeConfig.from_parameters(_values(**changed))


def _report(step_index: int = 17, **events: bool) -> StepReport:
    flags = {e: events.get(e, False) for e in EVENTS}
    return StepReport(
        reward=0.0,
        terminated=any(flags.values()),
        truncated=False,
        terms=dict.fromkeys(STEP_REWARD_TERMS, 0.0),
        **flags,
        progress_m=0.0,
        route_progress_m=42.25,
        lateral_offset_m=0.0,
        heading_error_rad=0.0,
        step_index=step_index,
    )


def test_episode_outcome_is_the_first_event_set() -> None:
    assert episode_outcome(_report(off_road=True, time_limit=True)) == 'off_road'
    assert episode_outcome(_report(route_complete=True)) == 'route_complete'
    assert episode_outcome(_report()) == 'unknown'


def test_the_end_of_episode_line() -> None:
    out = _report(collided_static=True)
    assert episode_end_message(out, 'sim/step_info', 'sim/reset', False) == (
        'episode ended at step 17: collided_static (route 42.2 m; sim/step_info has every '
        'event); call sim/reset for the next one'
    )
    assert episode_end_message(out, 'sim/step_info', 'sim/reset', True).endswith(
        'every event); starting the next one'
    )


def test_failure_log_traces_the_first_of_each_kind_and_cuts_long_reasons() -> None:
    log = FailureLog()
    reason, trace = log.report('sim/step', ValueError('bad'))
    assert reason == 'sim/step failed: ValueError: bad' and 'ValueError: bad' in trace
    assert log.report('sim/reset', ValueError('again')) == (
        'sim/reset failed: ValueError: again',
        None,
    )  # this kind was traced already
    reason, trace = log.report('tick', KeyError('x' * 2000))
    assert trace is not None and len(reason) < 530
    assert reason.startswith("tick failed: KeyError: 'xxx") and reason.endswith(' chars)')
    assert log.kinds_seen == {'builtins.ValueError', 'builtins.KeyError'}
