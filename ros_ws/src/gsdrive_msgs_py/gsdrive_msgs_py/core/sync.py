"""Approximate-time synchronisation of several input streams (message_filters is not on PyPI).

`StampSynchronizer` keeps a short queue per stream and emits a set when every required
stream has a message whose stamp lies within `tolerance_ns` of a pivot stream's stamp
(the pivot is the first required stream, e.g. the front camera). Optional streams
(detections) join the set when they match and are None otherwise. Sets are emitted in
stamp order; a pivot message that cannot be completed before a newer set completes is
dropped and counted, so a missing camera never stalls the pipeline.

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
    """

    def __init__(self, required: list[str], optional: list[str] | None = None,
                 tolerance_ns: int = 20_000_000, queue_size: int = 8) -> None:
        if not required:
            raise ValueError('a synchronizer needs at least one required stream')
        optional = list(optional or [])
        if len(set(required) | set(optional)) != len(required) + len(optional):
            raise ValueError(f'stream names must be unique: {required} {optional}')
        if tolerance_ns < 0 or queue_size < 1:
            raise ValueError(f'bad tolerance {tolerance_ns} or queue size {queue_size}')
        self.required, self.optional = list(required), optional
        self.tolerance_ns, self.queue_size = int(tolerance_ns), int(queue_size)
        self._queues: dict[str, deque] = {s: deque(maxlen=queue_size)
                                          for s in self.required + self.optional}
        self._lock = threading.Lock()
        self._last_emitted_ns = -1
        self.dropped = 0
        self.last_arrival_ns: dict[str, int] = {}

    def push(self, stream: str, stamp_ns: int, payload: Any, arrival_ns: int = 0) -> None:
        """Add one message; messages older than the last emitted set are ignored."""
        if stream not in self._queues:
            raise KeyError(f'unknown stream {stream!r}; known: {list(self._queues)}')
        with self._lock:
            self.last_arrival_ns[stream] = arrival_ns
            if stamp_ns <= self._last_emitted_ns:
                return
            q = self._queues[stream]
            for i, (s, _) in enumerate(q):  # keep each queue sorted by stamp
                if s == stamp_ns:
                    q[i] = (stamp_ns, payload)
                    return
            q.append((stamp_ns, payload))
            if len(q) > 1 and q[-2][0] > stamp_ns:
                items = sorted(q, key=lambda e: e[0])
                q.clear()
                q.extend(items)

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
