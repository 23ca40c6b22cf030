"""The approximate-time synchronizer the policy node uses."""

from __future__ import annotations

import pytest

from gsdrive_msgs_py.core.sync import StampSynchronizer

MS = 1_000_000


def test_exact_and_jittered_stamps_form_sets() -> None:
    sync = StampSynchronizer(['front', 'back'], ['dets'], tolerance_ns=10 * MS)
    sync.push('front', 100 * MS, 'f100')
    assert sync.pop() is None and sync.missing() == ['back']
    sync.push('back', 104 * MS, 'b104')
    s = sync.pop()
    assert s.stamp_ns == 100 * MS and s.items == {'front': 'f100', 'back': 'b104', 'dets': None}
    assert s.stamps_ns['back'] == 104 * MS and s.stamps_ns['dets'] is None
    assert sync.pop() is None, 'a set is emitted once'


def test_optional_joins_when_it_matches_and_out_of_tolerance_does_not() -> None:
    sync = StampSynchronizer(['front', 'back'], ['dets'], tolerance_ns=10 * MS)
    sync.push('dets', 200 * MS, 'd200')
    sync.push('front', 202 * MS, 'f202')
    sync.push('back', 215 * MS, 'b215')  # 13 ms off: no match
    assert sync.pop() is None
    sync.push('back', 199 * MS, 'b199')
    s = sync.pop()
    assert s.items['back'] == 'b199' and s.items['dets'] == 'd200'


def test_missing_camera_does_not_stall_and_counts_drops() -> None:
    sync = StampSynchronizer(['front', 'back'], tolerance_ns=5 * MS)
    for k in range(3):
        sync.push('front', k * 100 * MS, k)
    sync.push('back', 200 * MS, 'b2')  # ticks 0 and 1 never complete
    s = sync.pop()
    assert s.items['front'] == 2 and sync.dropped == 2
    sync.push('front', 150 * MS, 'late')  # older than the emitted set: ignored
    sync.push('back', 150 * MS, 'late')
    assert sync.pop() is None


def test_out_of_order_arrival_and_duplicates() -> None:
    sync = StampSynchronizer(['a', 'b'], tolerance_ns=0)
    sync.push('a', 30, 'a30')
    sync.push('a', 10, 'a10')
    sync.push('a', 10, 'a10-again')
    sync.push('b', 10, 'b10')
    s = sync.pop()
    assert s.items == {'a': 'a10-again', 'b': 'b10'}
    sync.push('b', 30, 'b30')
    assert sync.pop().items == {'a': 'a30', 'b': 'b30'}


def test_bad_configuration() -> None:
    with pytest.raises(ValueError, match='at least one'):
        StampSynchronizer([])
    with pytest.raises(ValueError, match='unique'):
        StampSynchronizer(['a'], ['a'])
    with pytest.raises(KeyError, match='unknown stream'):
        StampSynchronizer(['a']).push('z', 0, None)


S = 1_000_000_000


@pytest.mark.parametrize('pivot_first', [True, False], ids=['pivot-first', 'pivot-last'])
def test_time_jumping_back_starts_a_new_timeline(pivot_first: bool) -> None:
    # Episode 1 at 1.0, 1.5, 2.0 s; a reset; episode 2 from 1.0 s again (a reset, an
    # auto-reset, a restore or a looping replay all look like this to the policy).
    sync = StampSynchronizer(['front', 'back'], ['dets'], tolerance_ns=30 * MS)
    for k in range(3):
        t = S + k * S // 2
        sync.push('front', t, f'f{k}')
        sync.push('back', t, f'b{k}')
        assert sync.pop().stamp_ns == t
    order = ['front', 'back'] if pivot_first else ['back', 'front']
    for k in range(3):
        t = S + k * S // 2
        for stream in order:
            sync.push(stream, t, f'{stream[0]}{k}-ep2')
        got = sync.pop()
        assert got is not None and got.stamp_ns == t, (k, got)
        assert got.items == {'front': f'f{k}-ep2', 'back': f'b{k}-ep2', 'dets': None}
    assert sync.time_jumps == 1
    # A late message from before the emitted set (within one timeline) is still ignored.
    sync.push('back', S, 'late')
    sync.push('front', 2 * S, 'f-new')
    assert sync.pop() is None and sync.time_jumps == 1
