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


def test_what_it_keeps_does_not_grow_with_episodes() -> None:
    """A node that runs for days: thousands of episodes and snapshots leave the store holding
    no more than its capacity (it once kept every evicted and pre-reset token), and it still
    says why each old token is refused."""
    store: SnapshotStore[int] = SnapshotStore(capacity=2)
    first = store.put(0)
    for _ in range(2000):
        store.new_episode()
        tokens = [store.put(i) for i in range(3)]
    assert len(store) == 2 and store.episode == 2000
    sizes = [
        len(v) for v in vars(store).values() if hasattr(v, '__len__') and not isinstance(v, str)
    ]
    assert max(sizes) <= 2, vars(store).keys()
    with pytest.raises(SnapshotError, match='evicted'):
        store.get(tokens[0])
    with pytest.raises(SnapshotError, match='before the last reset'):
        store.get(first)
    with pytest.raises(SnapshotError, match=r'unknown snapshot token .*\(100000 chars\)'):
        store.get('x' * 100_000)
    assert store.get(tokens[2]) == 2
