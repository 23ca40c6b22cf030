"""Which action the sim node drives with, and when: its lockstep and realtime rules, pure.

The node feeds an `ActionGate` what happens (an action arrived, a realtime tick, a quiet
lockstep timer, an observation went out, a reset or restore began a new timeline) with the
time of a monotonic clock, and executes the `Decision` it answers: step, brake, keep the
action for the next tick, publish the observation again, or nothing, with at most one line
to log (already throttled: the gate keeps the throttle state, so tests drive it by hand).

- lockstep: an action stamped with the current observation's stamp steps the episode; one
  stamped otherwise is ignored (logged), except a late answer to the timeline before the
  last reset or restore (an automatic reset included), which is silent. An observation
  nobody answered for `republish_s` goes out again, as it was sent.
- realtime: an action must answer one of the timeline's last ANSWERABLE_OBSERVATIONS
  observations (by stamp): one stamped in the future, before the episode or for a
  long-gone observation (a replayed recording, a stale peer) is ignored (logged). A tick
  steps with the latest action; when it is older than `stale_action_timeout_s` (or a new
  timeline saw none for that long) the ego brakes (logged).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from enum import Enum
from typing import NamedTuple

import numpy as np

from gsdrive_msgs_py.core import AnchorAction

MODES = ('lockstep', 'realtime')
# Realtime: an action answering one of this many latest observations is taken.
ANSWERABLE_OBSERVATIONS = 64
WARNING_THROTTLE_S = 2.0  # each kind of warning at most this often
REPUBLISH_NOTE_THROTTLE_S = 10.0  # the lockstep "publishing it again" note


class Do(Enum):
    """What the node does now."""

    NOTHING = 'nothing'  # ignored, or not due
    KEEP = 'keep'  # realtime: the action waits for the next tick
    STEP = 'step'  # step towards `Decision.waypoint_xy`
    BRAKE = 'brake'  # step towards the session's braking waypoint
    RESEND = 'resend'  # publish `Decision.messages` again, as they were sent
    PUBLISH = 'publish'  # publish the current observation again (render it anew)


class Decision(NamedTuple):
    """The gate's answer: what to do and what to log first."""

    do: Do
    waypoint_xy: np.ndarray | None = None  # [2] ego frame [m], for STEP
    messages: object = None  # for RESEND: what `observed` was given
    warning: str | None = None  # log as a warning (throttled already)
    info: str | None = None  # log as info (throttled already)


NOTHING = Decision(Do.NOTHING)


class Throttle:
    """Lets each kind of message through at most once per period: rclpy's
    `throttle_duration_sec` (one state per call site), with the time passed in."""

    def __init__(self) -> None:
        self._last_s: dict[str, float] = {}  # one entry per kind: bounded

    def due(self, kind: str, period_s: float, now_s: float) -> bool:
        """True (and the period restarts) when `kind` last passed `period_s` ago or never."""
        last = self._last_s.get(kind)
        if last is not None and now_s < last + period_s:
            return False
        self._last_s[kind] = now_s
        return True


@dataclass(frozen=True)
class ActionGateConfig:
    """The node's parameters that the gate reads.

    Attributes:
        mode: 'lockstep' or 'realtime'.
        stale_action_timeout_s: Realtime: brake after this long without an action [s].
        republish_s: Lockstep: publish the current observation again after this long
            without the action that answers it [s] (0: never).
    """

    mode: str = 'lockstep'
    stale_action_timeout_s: float = 1.0
    republish_s: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be 'lockstep' or 'realtime', got {self.mode!r}")
        if not self.stale_action_timeout_s > 0:
            raise ValueError(
                f'stale_action_timeout_s must be > 0, got {self.stale_action_timeout_s}'
            )
        if not self.republish_s >= 0:
            raise ValueError(f'republish_s must be >= 0, got {self.republish_s}')


class ActionGate:
    """The sim node's action state machine (see the module docstring).

    Args:
        config: Mode and timeouts.
        now_s: The monotonic clock now [s] (the first timeline begins).
    """

    def __init__(self, config: ActionGateConfig, now_s: float) -> None:
        self.config = config
        self.observed_ns: deque[int] = deque(maxlen=ANSWERABLE_OBSERVATIONS)  # this timeline
        self.previous_ns: set[int] = set()  # the last timeline's (late answers: no warning)
        self.latest_action: AnchorAction | None = None  # realtime: this timeline's newest
        self._latest_action_s = 0.0
        self._timeline_s = now_s  # when the current episode or restore began
        self._last_sent_s = now_s  # when an observation last went out
        self._sent: tuple[int, object] | None = None  # the last observation's stamp, messages
        self.throttle = Throttle()

    # ---- what happened -----------------------------------------------------------------
    def new_timeline(self, now_s: float) -> None:
        """A reset or a restore: actions answering earlier observations no longer apply."""
        self.latest_action = None
        self._timeline_s = now_s
        self.previous_ns = set(self.observed_ns)
        self.observed_ns.clear()

    def sent(self, now_s: float) -> None:
        """An observation went out (a new one or again): the republish wait restarts."""
        self._last_sent_s = now_s

    def observed(self, stamp_ns: int, messages: object) -> None:
        """A freshly rendered observation went out: actions may answer it, and lockstep
        republishes `messages` (opaque here) while its stamp is current."""
        self._sent = (stamp_ns, messages)
        if not self.observed_ns or self.observed_ns[-1] != stamp_ns:
            self.observed_ns.append(stamp_ns)

    # ---- what to do ----------------------------------------------------------------------
    def on_action(self, action: AnchorAction, stamp_ns: int | None, now_s: float) -> Decision:
        """An action arrived (validated already).

        Args:
            action: The action; `action.stamp_ns` names the observation it answers.
            stamp_ns: The current observation's stamp [ns]; None when no episode runs (none
                reset yet, or the current one ended). Realtime does not read it.
            now_s: The monotonic clock now [s].
        """
        if self.config.mode == 'realtime':
            if action.stamp_ns not in self.observed_ns:
                if action.stamp_ns in self.previous_ns:
                    return NOTHING  # a late answer from before the last reset or restore
                return self._warn(
                    'unanswerable',
                    now_s,
                    f'ignoring action for stamp {action.stamp_ns}: it answers '
                    f'none of the last {len(self.observed_ns)} observations',
                )
            self.latest_action, self._latest_action_s = action, now_s
            return Decision(Do.KEEP)
        if stamp_ns is None:
            return NOTHING  # (the policy answering an episode's last observation is no error)
        if action.stamp_ns != stamp_ns:
            if action.stamp_ns in self.previous_ns:
                return NOTHING  # a late answer from before the last reset (or auto-reset)
            return self._warn(
                'not_latest',
                now_s,
                f'ignoring action for stamp {action.stamp_ns}, latest observation is {stamp_ns}',
            )
        return Decision(Do.STEP, _waypoint(action))

    def on_tick(self, running: bool, now_s: float) -> Decision:
        """Realtime's timer fired; `running`: an episode runs (reset, not ended)."""
        if not running:
            return NOTHING
        timeout_s = self.config.stale_action_timeout_s
        if self.latest_action is None:
            # A new episode (or a restore) waits up to the stale timeout for its first
            # action: a reset inside a tick made the next tick due at once, before any
            # policy could answer, and every episode began with a brake.
            if now_s - self._timeline_s <= timeout_s:
                return NOTHING
            return self._warn(
                'no_first_action',
                now_s,
                f'no action for the episode after {timeout_s} s: braking',
                Do.BRAKE,
            )
        if now_s - self._latest_action_s <= timeout_s:
            return Decision(Do.STEP, _waypoint(self.latest_action))
        return self._warn('stale_action', now_s, f'no action for {timeout_s} s: braking', Do.BRAKE)

    def on_idle(self, stamp_ns: int | None, now_s: float) -> Decision:
        """Lockstep's quiet timer fired: when nobody answered the current observation (stamp
        `stamp_ns`; None when no episode runs) for `republish_s`, publish it again (same
        stamp): nodes may start in any order, and a lost message only costs a pause."""
        wait_s = self.config.republish_s
        if stamp_ns is None or wait_s <= 0 or now_s - self._last_sent_s < wait_s:
            return NOTHING
        note = None
        if self.throttle.due('republish', REPUBLISH_NOTE_THROTTLE_S, now_s):
            note = (
                f'no action for the observation at {stamp_ns / 1e9:.1f} s after {wait_s} '
                's: publishing it again'
            )
        if self._sent is not None and self._sent[0] == stamp_ns:
            return Decision(Do.RESEND, messages=self._sent[1], info=note)  # no new render
        return Decision(Do.PUBLISH, info=note)

    def _warn(self, kind: str, now_s: float, text: str, do: Do = Do.NOTHING) -> Decision:
        due = self.throttle.due(kind, WARNING_THROTTLE_S, now_s)
        return Decision(do, warning=text if due else None)


def _waypoint(action: AnchorAction) -> np.ndarray:
    return np.array([action.waypoint_x_m, action.waypoint_y_m])  # [2]
