"""A bounded store of simulator states under opaque tokens (the node's snapshot service).

States are immutable, so a snapshot is the object itself. Tokens are tied to the episode
they were taken in: after a reset, every older token is refused (not silently restored into
another scene), and when the store is full the oldest token is evicted.
"""

from __future__ import annotations

import re
from collections import OrderedDict
from typing import Generic, TypeVar

S = TypeVar('S')


class SnapshotError(KeyError):
    """An unknown, evicted or pre-reset snapshot token."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class SnapshotStore(Generic[S]):
    """Keeps at most `capacity` states of the current episode.

    What it keeps does not grow with the episodes or snapshots taken (a node that runs for
    days takes millions): why a token is refused is read from the token itself, which
    names its episode and its place in the sequence of tokens.

    Args:
        capacity: Largest number of snapshots kept (oldest evicted first).
    """

    def __init__(self, capacity: int = 64) -> None:
        if capacity < 1:
            raise ValueError(f'snapshot capacity must be >= 1, got {capacity}')
        self.capacity = capacity
        self._states: OrderedDict[str, S] = OrderedDict()
        self._episode = 0
        self._issued = 0  # tokens handed out so far, all episodes
        self._episode_first = 0  # the sequence number of this episode's first token

    @property
    def episode(self) -> int:
        return self._episode

    def __len__(self) -> int:
        return len(self._states)

    def new_episode(self) -> None:
        """Invalidate every token taken so far (called on reset)."""
        self._states.clear()
        self._episode += 1
        self._episode_first = self._issued

    def put(self, state: S) -> str:
        """Keep `state`; returns its token."""
        token = f'e{self._episode}-s{self._issued}'
        self._issued += 1
        self._states[token] = state
        while len(self._states) > self.capacity:
            self._states.popitem(last=False)
        return token

    def get(self, token: str) -> S:
        """The state under `token`; SnapshotError says why a token is refused."""
        if token in self._states:
            return self._states[token]
        match = _TOKEN.fullmatch(token)
        if match is not None:
            episode, sequence = int(match[1]), int(match[2])
            if episode < self._episode and sequence < self._episode_first:
                raise SnapshotError(f'snapshot token {token!r} was taken before the last reset')
            if episode == self._episode and self._episode_first <= sequence < self._issued:
                raise SnapshotError(
                    f'snapshot token {token!r} was evicted (store keeps the '
                    f'{self.capacity} newest)'
                )
        shown = token if len(token) <= 80 else token[:80] + f'... ({len(token)} chars)'
        raise SnapshotError(f'unknown snapshot token {shown!r}')


_TOKEN = re.compile(r'e([0-9]{1,18})-s([0-9]{1,18})')
