"""Approximate-time synchronisation of several input streams (message_filters is not on PyPI).

`StampSynchronizer` keeps a short queue per stream and emits a set when every required
stream has a message whose stamp lies within `tolerance_ns` of a pivot stream's stamp
(the pivot is the first required stream, e.g. the front camera). Optional streams
(detections) join the set when they match and are None otherwise. Sets are emitted in
stamp order; a pivot message that cannot be completed before a newer set completes is
dropped and counted, so a missing camera never stalls the pipeline.

Time that jumps back (a simulator reset, a replay that loops, a restored snapshot: each
episode's sim time starts again at 1 s) is detected per stream: one publisher's messages
arrive in order, so a stamp older than the stream's previous one by more than
`jump_back_ns` (a quarter second by default: half a simulator step, longer than any
reordering between publishers) means its clock went back. That stream's queue (stamps of
the old timeline) is cleared and its new messages are kept even though they are older
than the last emitted set; once the pivot stream jumps too, the synchronizer starts over
on the new timeline (`time_jumps` counts these; the node logs them), so sets keep flowing
after every reset.

It is pure logic: callbacks push `(stream, stamp_ns, payload)`, the consumer pops sets.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class SyncedSet:
    """Messages of all streams that belong to one instant.

    Attributes:
        stamp_ns: The pivot stream's stamp.
        items: Stream name -> payload (None for an optional stream without a match).
        stamps_ns: Stream name -> stamp of its payload (None when missing).
    """

    stamp_ns: int
    items: dict[str, Any]
    stamps_ns: dict[str, int | None]


class StampSynchronizer:
    """Matches messages of several streams by stamp.

    Args:
        required: Streams every set needs; the first is the pivot.
        optional: Streams that join a set when a message matches.
        tolerance_ns: Largest |stamp - pivot stamp| of a member.
        queue_size: Messages kept per stream.
        jump_back_ns: A stream whose stamp goes back by more than this has jumped back in
            time (a reset); smaller steps back are late messages, ignored.
    """

    def __init__(
        self,
        required: list[str],
        optional: list[str] | None = None,
        tolerance_ns: int = 20_000_000,
        queue_size: int = 8,
        jump_back_ns: int = 250_000_000,
    ) -> None:
        if not required:
            raise ValueError('a synchronizer needs at least one required stream')
        optional = list(optional or [])
        if len(set(required) | set(optional)) != len(required) + len(optional):
            raise ValueError(f'stream names must be unique: {required} {optional}')
        if tolerance_ns < 0 or queue_size < 1 or jump_back_ns <= tolerance_ns:
            raise ValueError(
                f'bad tolerance {tolerance_ns}, queue size {queue_size} or '
                f'jump_back_ns {jump_back_ns} (must exceed the tolerance)'
            )
        self.required, self.optional = list(required), optional
        self.tolerance_ns, self.queue_size = int(tolerance_ns), int(queue_size)
        self.jump_back_ns = int(jump_back_ns)
        self._queues: dict[str, deque] = {
            s: deque(maxlen=queue_size) for s in self.required + self.optional
        }
        self._lock = threading.Lock()
        self._last_emitted_ns = -1
        self._last_pushed_ns: dict[str, int] = {}
        self._jumped: set[str] = set()
        self.dropped = 0
        self.time_jumps = 0
        self.last_arrival_ns: dict[str, int] = {}

    def push(self, stream: str, stamp_ns: int, payload: Any, arrival_ns: int = 0) -> None:
        """Add one message; messages older than the last emitted set are ignored, unless
        the stream's time jumped back (see the module docstring). Messages at the last
        emitted stamp can form that set again (a republished observation)."""
        if stream not in self._queues:
            raise KeyError(f'unknown stream {stream!r}; known: {list(self._queues)}')
        with self._lock:
            self.last_arrival_ns[stream] = arrival_ns
            q = self._queues[stream]
            last = self._last_pushed_ns.get(stream)
            self._last_pushed_ns[stream] = stamp_ns
            if last is not None and stamp_ns < last - self.jump_back_ns:
                q.clear()  # this stream's old timeline
                if stamp_ns <= self._last_emitted_ns:  # ahead of the pivot's jump: keep it
                    self._jumped.add(stream)
                if stream == self.required[0]:
                    self._start_over()
            # The last emitted stamp itself is taken again: a source that republishes an
            # observation nobody answered (the simulator in lockstep) gets a new answer.
            if stamp_ns < self._last_emitted_ns and stream not in self._jumped:
                return
            for i, (s, _) in enumerate(q):  # keep each queue sorted by stamp
                if s == stamp_ns:
                    q[i] = (stamp_ns, payload)
                    return
            q.append((stamp_ns, payload))
            if len(q) > 1 and q[-2][0] > stamp_ns:
                items = sorted(q, key=lambda e: e[0])
                q.clear()
                q.extend(items)

    def _start_over(self) -> None:
        """The pivot's time went back: forget the old timeline."""
        self.time_jumps += 1
        self._last_emitted_ns = -1
        for name, q in self._queues.items():
            if name not in self._jumped:  # not jumped yet: all it holds is old
                q.clear()
        self._jumped.clear()

    def _match(self, stream: str, pivot_ns: int) -> tuple[int, Any] | None:
        best, best_dt = None, self.tolerance_ns + 1
        for s, payload in self._queues[stream]:
            dt = abs(s - pivot_ns)
            if dt < best_dt:
                best, best_dt = (s, payload), dt
        return best

    def pop(self) -> SyncedSet | None:
        """The newest complete set (older incomplete pivots are dropped), or None."""
        with self._lock:
            pivot_q = self._queues[self.required[0]]
            for idx in range(len(pivot_q) - 1, -1, -1):
                pivot_ns, pivot_payload = pivot_q[idx]
                members = {self.required[0]: (pivot_ns, pivot_payload)}
                for stream in self.required[1:]:
                    m = self._match(stream, pivot_ns)
                    if m is None:
                        break
                    members[stream] = m
                else:
                    for stream in self.optional:
                        m = self._match(stream, pivot_ns)
                        if m is not None:
                            members[stream] = m
                    self.dropped += idx
                    self._last_emitted_ns = pivot_ns
                    for q in self._queues.values():
                        keep = [e for e in q if e[0] > pivot_ns + self.tolerance_ns]
                        q.clear()
                        q.extend(keep)
                    items = {s: None for s in self.required + self.optional}
                    stamps: dict[str, int | None] = dict.fromkeys(items)
                    for stream, (s, payload) in members.items():
                        items[stream], stamps[stream] = payload, s
                    return SyncedSet(pivot_ns, items, stamps)
            return None

    def missing(self) -> list[str]:
        """Required streams without any message queued (what blocks the next set)."""
        with self._lock:
            return [s for s in self.required if not self._queues[s]]
