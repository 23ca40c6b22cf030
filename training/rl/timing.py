"""Where an RL update's wall time goes: named sections, summed.

    timer = SectionTimer()
    with timer('probe'):
        returns = backend.probe(...)
    timer.seconds()        # {'probe': 0.41, ...}

The trainer times its parts (policy forward, reference forward, candidate sampling, probe,
env step, PPO update) and the in-process back end its renders, so `bench/rl.py` can say
where the time goes. A section inside another is counted in both (the render inside the
env step): report shares of the loop's wall time, not of the sections' sum.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager


class SectionTimer:
    """Wall seconds and entry counts per section name (cheap enough to stay on)."""

    def __init__(self) -> None:
        self._seconds: defaultdict[str, float] = defaultdict(float)
        self._counts: defaultdict[str, int] = defaultdict(int)

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self._seconds[name] += time.perf_counter() - t0
            self._counts[name] += 1

    def seconds(self) -> dict[str, float]:
        """Total seconds per section since the last `reset`."""
        return dict(self._seconds)

    def counts(self) -> dict[str, int]:
        """Entries per section since the last `reset`."""
        return dict(self._counts)

    def reset(self) -> None:
        self._seconds.clear()
        self._counts.clear()
