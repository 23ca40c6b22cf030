"""The sim node's action rules without ROS: which action steps, brakes or is ignored, and
when an unanswered lockstep observation goes out again (`gsdrive_sim.core.action_gate`).
Time is a number passed in: each test drives the clock by hand."""

from __future__ import annotations

import numpy as np
import pytest

from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID, AnchorAction
from gsdrive_sim.core.action_gate import (
    ANSWERABLE_OBSERVATIONS,
    NOTHING,
    ActionGate,
    ActionGateConfig,
    Decision,
    Do,
    Throttle,
)

DT_NS = 500_000_000  # one simulated step


def _action(stamp_ns: int, ix: int = 5, iy: int = 3) -> AnchorAction:
    return AnchorAction.from_indices(DEFAULT_ANCHOR_GRID, ix, iy, stamp_ns)


def _gate(
    mode: str = 'lockstep', stale_s: float = 1.0, republish_s: float = 1.0, now_s: float = 100.0
) -> ActionGate:
    return ActionGate(ActionGateConfig(mode, stale_s, republish_s), now_s)


def _observe(gate: ActionGate, stamps_ns, now_s: float = 100.0) -> None:
    for stamp in stamps_ns:
        gate.sent(now_s)
        gate.observed(stamp, f'messages@{stamp}')


# ---- lockstep ------------------------------------------------------------------------------
def test_lockstep_steps_on_the_answer_to_the_current_observation() -> None:
    gate = _gate()
    _observe(gate, [0, DT_NS])
    a = _action(DT_NS, 7, 2)
    d = gate.on_action(a, DT_NS, 100.1)
    assert d.do is Do.STEP and d.warning is None and d.info is None
    assert np.array_equal(d.waypoint_xy, [a.waypoint_x_m, a.waypoint_y_m])
    assert d.waypoint_xy.shape == (2,) and a.waypoint_x_m != 0


def test_lockstep_ignores_another_stamp_and_says_why() -> None:
    for stamp in (0, 2 * DT_NS, DT_NS + 1):  # an earlier observation, the future, no step
        gate = _gate()
        _observe(gate, [0, DT_NS])
        d = gate.on_action(_action(stamp), DT_NS, 100.0)
        assert d.do is Do.NOTHING and d.waypoint_xy is None
        assert d.warning == (f'ignoring action for stamp {stamp}, latest observation is {DT_NS}')


def test_lockstep_takes_nothing_without_a_running_episode() -> None:
    """Before the first reset or after the episode ended (no stamp): silent, even for an
    answer to the last observation (the policy answering it is no error)."""
    gate = _gate()
    _observe(gate, [0, DT_NS])
    for stamp in (DT_NS, 7):
        assert gate.on_action(_action(stamp), None, 100.0) == NOTHING


def test_lockstep_late_answers_after_a_reset_are_silent_others_still_warn() -> None:
    """An automatic reset (or `sim/reset`, or a restore) starts a new timeline: answers to
    the ended episode's observations are dropped without a warning; an answer to no
    observation still is warned about; the new episode's first stamp steps, though the
    ended episode had it too."""
    gate = _gate()
    old = [0, DT_NS, 2 * DT_NS]
    _observe(gate, old)
    gate.new_timeline(101.0)
    _observe(gate, [0], 101.0)
    assert gate.previous_ns == set(old) and list(gate.observed_ns) == [0]
    for stamp in (DT_NS, 2 * DT_NS):  # the ended episode's last two observations
        assert gate.on_action(_action(stamp), 0, 101.1) == NOTHING
    unknown = 2 * DT_NS + 10_000_000_000
    d = gate.on_action(_action(unknown), 0, 101.2)
    assert d.do is Do.NOTHING and d.warning.startswith(f'ignoring action for stamp {unknown}')
    assert gate.on_action(_action(0), 0, 101.3).do is Do.STEP


def test_lockstep_warnings_are_throttled_per_kind() -> None:
    gate = _gate()
    _observe(gate, [DT_NS])
    warned = [
        gate.on_action(_action(7), DT_NS, t).warning is not None
        for t in (100.0, 100.5, 101.99, 102.0, 103.0, 104.0)
    ]
    assert warned == [True, False, False, True, False, True]  # at most one per 2 s
    assert gate.on_action(_action(DT_NS), DT_NS, 104.1).do is Do.STEP  # throttled != ignored


# ---- realtime ------------------------------------------------------------------------------
def test_realtime_keeps_the_latest_answer_and_a_tick_drives_it() -> None:
    gate = _gate('realtime')
    _observe(gate, [0, DT_NS, 2 * DT_NS])
    first, latest = _action(0, 2, 2), _action(DT_NS, 8, 4)  # answers to older observations
    assert gate.on_action(first, 2 * DT_NS, 100.1) == Decision(Do.KEEP)
    assert gate.on_action(latest, None, 100.2) == Decision(Do.KEEP)  # realtime: no stamp read
    d = gate.on_tick(True, 100.3)
    assert d.do is Do.STEP and d.warning is None and gate.latest_action is latest
    assert np.array_equal(d.waypoint_xy, [latest.waypoint_x_m, latest.waypoint_y_m])
    assert gate.on_tick(True, 101.2).do is Do.STEP  # 1.0 s old: still fresh (<= timeout)
    assert gate.on_tick(False, 100.4) == NOTHING  # no episode running


def test_realtime_ignores_answers_to_no_recent_observation() -> None:
    gate = _gate('realtime')
    stamps = [i * DT_NS for i in range(ANSWERABLE_OBSERVATIONS + 6)]
    _observe(gate, stamps)
    assert len(gate.observed_ns) == ANSWERABLE_OBSERVATIONS
    assert gate.on_action(_action(stamps[6]), stamps[-1], 100.0).do is Do.KEEP  # oldest kept
    # Gone, in the future, never seen (3 s apart: no throttle).
    for i, stamp in enumerate((stamps[5], stamps[-1] + DT_NS, stamps[3] + 1)):
        d = gate.on_action(_action(stamp), stamps[-1], 103.0 + 3 * i)
        assert d.do is Do.NOTHING
        assert d.warning == (
            f'ignoring action for stamp {stamp}: it answers none of the '
            f'last {ANSWERABLE_OBSERVATIONS} observations'
        )
    assert gate.latest_action.stamp_ns == stamps[6]  # the ignored ones replaced nothing


def test_realtime_brakes_on_a_stale_action_with_a_throttled_warning() -> None:
    gate = _gate('realtime', stale_s=0.2)
    _observe(gate, [0])
    assert gate.on_action(_action(0), 0, 100.0).do is Do.KEEP
    d = gate.on_tick(True, 100.25)
    assert d == Decision(Do.BRAKE, warning='no action for 0.2 s: braking')
    later = [gate.on_tick(True, t) for t in (100.5, 101.0, 102.0, 102.25, 102.5)]
    assert [x.do for x in later] == [Do.BRAKE] * 5  # every tick brakes ...
    assert [x.warning is not None for x in later] == [False, False, False, True, False]
    _observe(gate, [DT_NS], 102.6)  # ... until a fresh answer arrives
    assert gate.on_action(_action(DT_NS), DT_NS, 102.6).do is Do.KEEP
    assert gate.on_tick(True, 102.7).do is Do.STEP


def test_realtime_new_episode_waits_for_its_first_action_then_brakes() -> None:
    """A reset or restore drops the last timeline's action; the new one waits up to the
    stale timeout for a first action (a tick right after a reset must not brake), then
    brakes with its own warning (throttled apart from the stale-action one)."""
    gate = _gate('realtime', stale_s=1.0, now_s=100.0)
    _observe(gate, [0])
    gate.on_action(_action(0), 0, 100.0)
    assert gate.on_tick(True, 100.9).do is Do.STEP
    assert gate.on_tick(True, 101.5).warning == 'no action for 1.0 s: braking'
    gate.new_timeline(101.6)
    _observe(gate, [0], 101.6)
    assert gate.latest_action is None
    assert gate.on_tick(True, 102.6) == NOTHING  # exactly the timeout: still waiting
    d = gate.on_tick(True, 102.7)
    assert d == Decision(Do.BRAKE, warning='no action for the episode after 1.0 s: braking')
    assert gate.on_tick(True, 103.0) == Decision(Do.BRAKE)  # throttled
    # An answer from the timeline before the reset is silent, and leaves the brake on.
    gate2 = _gate('realtime')
    _observe(gate2, [0, DT_NS])
    gate2.new_timeline(100.0)
    _observe(gate2, [0])
    assert gate2.on_action(_action(DT_NS), 0, 100.1) == NOTHING
    assert gate2.on_action(_action(0), 0, 100.1).do is Do.KEEP


def test_realtime_restore_jumps_back_in_time() -> None:
    """Restoring an earlier snapshot publishes an earlier stamp again: answers to it are
    taken, answers to the abandoned future are silent, unknown stamps are warned about."""
    gate = _gate('realtime')
    _observe(gate, [i * DT_NS for i in range(5)])
    gate.on_action(_action(4 * DT_NS), 4 * DT_NS, 100.0)
    gate.new_timeline(100.1)
    _observe(gate, [2 * DT_NS], 100.1)
    assert gate.latest_action is None and list(gate.observed_ns) == [2 * DT_NS]
    assert gate.on_action(_action(3 * DT_NS), 2 * DT_NS, 100.2) == NOTHING  # abandoned
    assert gate.on_action(_action(9 * DT_NS), 2 * DT_NS, 100.2).warning is not None
    assert gate.on_action(_action(2 * DT_NS), 2 * DT_NS, 100.3).do is Do.KEEP


# ---- timelines and bounds ----------------------------------------------------------------
def test_what_the_gate_keeps_is_bounded_and_republished_stamps_count_once() -> None:
    gate = _gate('realtime')
    for episode in range(30):
        _observe(gate, [0, 0, DT_NS, DT_NS] + [i * DT_NS for i in range(2, 100)])
        gate.new_timeline(100.0 + episode)
    assert len(gate.previous_ns) == ANSWERABLE_OBSERVATIONS and not gate.observed_ns
    _observe(gate, [0, 0, 0])
    assert list(gate.observed_ns) == [0]


# ---- lockstep republishing ---------------------------------------------------------------
def test_lockstep_republishes_the_sent_messages_when_nobody_answers() -> None:
    gate = _gate(republish_s=1.0)
    gate.sent(100.0)
    gate.observed(DT_NS, 'the messages')
    assert gate.on_idle(DT_NS, 100.99) == NOTHING
    d = gate.on_idle(DT_NS, 101.0)
    assert d == Decision(
        Do.RESEND,
        messages='the messages',
        info=('no action for the observation at 0.5 s after 1.0 s: publishing it again'),
    )
    gate.sent(101.0)  # the node resent them: the wait restarts
    assert gate.on_idle(DT_NS, 101.5) == NOTHING
    again = [gate.on_idle(DT_NS, t) for t in (102.0, 110.9, 111.0)]
    assert [x.do for x in again] == [Do.RESEND] * 3  # every republish goes out ...
    assert [x.info is not None for x in again] == [False, False, True]  # ... noted per 10 s


def test_lockstep_renders_again_when_the_sent_messages_are_of_another_stamp() -> None:
    gate = _gate(republish_s=0.5)
    assert gate.on_idle(0, 100.5).do is Do.PUBLISH  # nothing sent yet
    gate.observed(0, 'first')
    assert gate.on_idle(DT_NS, 101.0).do is Do.PUBLISH  # the state moved on unpublished
    assert gate.on_idle(0, 101.0).do is Do.RESEND


def test_lockstep_republishes_nothing_without_an_episode_or_when_told_never() -> None:
    gate = _gate(republish_s=1.0)
    gate.observed(0, 'm')
    assert gate.on_idle(None, 200.0) == NOTHING
    never = _gate(republish_s=0.0)
    never.observed(0, 'm')
    assert never.on_idle(0, 200.0) == NOTHING


# ---- config and throttle -----------------------------------------------------------------
def test_config_refuses_bad_modes_and_timeouts() -> None:
    with pytest.raises(ValueError, match="mode must be 'lockstep' or 'realtime', got 'fast'"):
        ActionGateConfig('fast')
    with pytest.raises(ValueError, match='stale_action_timeout_s'):
        ActionGateConfig('realtime', 0.0)
    with pytest.raises(ValueError, match='republish_s'):
        ActionGateConfig('lockstep', 1.0, -1.0)
    with pytest.raises(ValueError, match='stale_action_timeout_s'):
        ActionGateConfig('realtime', float('nan'))


def test_throttle_lets_each_kind_through_once_per_period() -> None:
    t = Throttle()
    assert t.due('a', 2.0, -5.0)  # the first one always (whatever the clock reads)
    assert not t.due('a', 2.0, -3.5) and t.due('b', 2.0, -3.5)
    assert t.due('a', 2.0, -3.0)  # exactly one period later
    assert not t.due('a', 2.0, -1.5) and t.due('a', 2.0, -1.0)
