"""A bounded store of simulator states under opaque tokens (the node's snapshot service).

States are immutable, so a snapshot is the object itself. Tokens are tied to the episode
they were taken in: after a reset, every older token is refused (not silently restored into
another scene), and when the store is full the oldest token is evicted.
"""

from __future__ import annotations

import itertools
from collections import OrderedDict
from typing import Generic, TypeVar

S = TypeVar('S')


class SnapshotError(KeyError):
    """An unknown, evicted or pre-reset snapshot token."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class SnapshotStore(Generic[S]):
    """Keeps at most `capacity` states of the current episode.

    Args:
        capacity: Largest number of snapshots kept (oldest evicted first).
    """

    def __init__(self, capacity: int = 64) -> None:
        if capacity < 1:
            raise ValueError(f'snapshot capacity must be >= 1, got {capacity}')
        self.capacity = capacity
        self._states: OrderedDict[str, S] = OrderedDict()
        self._episode = 0
        self._counter = itertools.count()
        self._evicted: set[str] = set()
        self._stale: set[str] = set()

    @property
    def episode(self) -> int:
        return self._episode

    def __len__(self) -> int:
        return len(self._states)

    def new_episode(self) -> None:
        """Invalidate every token taken so far (called on reset)."""
        self._stale.update(self._states)
        self._states.clear()
        self._episode += 1

    def put(self, state: S) -> str:
        """Keep `state`; returns its token."""
        token = f'e{self._episode}-s{next(self._counter)}'
        self._states[token] = state
        while len(self._states) > self.capacity:
            old, _ = self._states.popitem(last=False)
            self._evicted.add(old)
        return token

    def get(self, token: str) -> S:
        """The state under `token`; SnapshotError says why a token is refused."""
        if token in self._states:
            return self._states[token]
        if token in self._stale:
            raise SnapshotError(f'snapshot token {token!r} was taken before the last reset')
        if token in self._evicted:
            raise SnapshotError(f'snapshot token {token!r} was evicted (store keeps the '
                                f'{self.capacity} newest)')
        raise SnapshotError(f'unknown snapshot token {token!r}')
