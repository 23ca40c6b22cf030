"""The node's bounded snapshot store."""

from __future__ import annotations

import pytest

from gsdrive_sim.core.snapshots import SnapshotError, SnapshotStore


def test_put_get_and_eviction() -> None:
    store: SnapshotStore[str] = SnapshotStore(capacity=2)
    a, b = store.put('A'), store.put('B')
    assert store.get(a) == 'A' and store.get(b) == 'B' and a != b
    c = store.put('C')
    assert len(store) == 2 and store.get(c) == 'C'
    with pytest.raises(SnapshotError, match='evicted'):
        store.get(a)
    with pytest.raises(SnapshotError, match='unknown snapshot token'):
        store.get('nonsense')


def test_tokens_die_with_their_episode() -> None:
    store: SnapshotStore[int] = SnapshotStore(capacity=4)
    old = store.put(1)
    store.new_episode()
    with pytest.raises(SnapshotError, match='before the last reset'):
        store.get(old)
    new = store.put(2)
    assert store.get(new) == 2 and store.episode == 1 and new != old
    with pytest.raises(ValueError, match='>= 1'):
        SnapshotStore(capacity=0)
