"""What the sim node says: why an episode ended, and the reason a failed request carries.

Pure text; the node logs it and puts it into its responses.
"""

from __future__ import annotations

import traceback

from gsdrive_msgs_py.core import StepReport
from gsdrive_sim.core.sim import EPISODE_EVENTS

REASON_CHARS = 500  # a request's megabytes do not go back into its answer


def episode_outcome(out: StepReport) -> str:
    """Why an episode ended: the first event set of the step that ended it."""
    for name in EPISODE_EVENTS:
        if getattr(out, name):
            return name
    return 'unknown'


def episode_end_message(
    out: StepReport, step_info_topic: str, reset_service: str, auto_reset: bool
) -> str:
    """The log line of the step `out` that ended its episode."""
    return (
        f'episode ended at step {out.step_index}: {episode_outcome(out)} '
        f'(route {out.route_progress_m:.1f} m; {step_info_topic} has every '
        f'event); '
        + ('starting the next one' if auto_reset else f'call {reset_service} for the next one')
    )


class FailureLog:
    """The node's unforeseen exceptions: the one-line reason each answer carries, and
    the traceback of the first exception of each kind (its later ones: the reason only).
    Holds one entry per exception type seen."""

    def __init__(self) -> None:
        self.kinds_seen: set[str] = set()

    def report(self, where: str, exc: Exception) -> tuple[str, str | None]:
        """`where` failed with `exc`: returns (reason, the traceback to log or None)."""
        kind = f'{type(exc).__module__}.{type(exc).__qualname__}'
        reason = f'{where} failed: {type(exc).__name__}: {exc}'
        if len(reason) > REASON_CHARS:
            reason = reason[:REASON_CHARS] + f'... ({len(reason)} chars)'
        if kind in self.kinds_seen:
            return reason, None
        self.kinds_seen.add(kind)
        return reason, ''.join(traceback.format_exception(exc))
