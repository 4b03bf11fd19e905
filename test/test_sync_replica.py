"""The ApproximateTimeSynchronizer replica against the spec's test vectors (ros.md §2.5)."""
from types import SimpleNamespace

import pytest

from scafusion_ros.sync import ApproxTimeSync

MS = 1_000_000


def msg(t_ms, tag=''):
    s = int(t_ms * MS)
    return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(
        sec=s // 1_000_000_000, nanosec=s % 1_000_000_000)), tag=tag)


def collect(sync):
    out = []
    sync.registerCallback(lambda *m: out.append(tuple(x.tag for x in m)))
    return out


@pytest.mark.parametrize('compat', [True, False])
def test_equal_stamps_one_pair(compat):
    s = ApproxTimeSync(2, 10, 0.1, strict_compat=compat)
    out = collect(s)
    s.add(0, msg(100, 'a'))
    s.add(1, msg(100, 'b'))
    assert out == [('a', 'b')]


@pytest.mark.parametrize('compat', [True, False])
def test_slop_zero_never_matches(compat):
    s = ApproxTimeSync(2, 10, 0.0, strict_compat=compat)
    out = collect(s)
    s.add(0, msg(100, 'a'))
    s.add(1, msg(100, 'b'))
    assert out == []


def test_late_older_pair_compat_vs_safe():
    for compat, expect in ((True, [('y1', 'y2'), ('x1', 'x2')]), (False, [('y1', 'y2')])):
        s = ApproxTimeSync(2, 10, 0.01, strict_compat=compat)
        out = collect(s)
        s.add(0, msg(100, 'x1'))
        s.add(0, msg(200, 'y1'))
        s.add(1, msg(200, 'y2'))
        s.add(1, msg(100, 'x2'))
        assert out == expect, compat


def test_new_message_evicted_queue_one():
    s = ApproxTimeSync(2, 1, 0.05)
    out = collect(s)
    s.add(0, msg(200, 'new0'))
    s.add(0, msg(100, 'old0'))  # older: evicted by its own trim
    s.add(1, msg(100, 'b'))      # matches nothing within slop of 100 in Q0 (only 200 left)
    assert out == []
    assert list(s.queues[0]) == [200 * MS]
    assert s.stats['evicted'] == 1


def test_callback_raises_lock_compat_held_safe_released():
    def boom(*_):
        raise RuntimeError('user callback')
    for compat in (True, False):
        s = ApproxTimeSync(2, 10, 0.1, strict_compat=compat)
        s.registerCallback(boom)
        s.add(0, msg(100))
        with pytest.raises(RuntimeError):
            s.add(1, msg(100))
        assert s.lock.locked() is compat


def test_duplicate_stamp_overwrites():
    s = ApproxTimeSync(2, 10, 0.1)
    out = collect(s)
    s.add(0, msg(100, 'first'))
    s.add(0, msg(100, 'second'))
    assert len(s.queues[0]) == 1
    s.add(1, msg(100, 'b'))
    assert out == [('second', 'b')]


def test_equidistant_candidates_first_inserted_wins():
    s = ApproxTimeSync(2, 10, 0.1)
    out = collect(s)
    s.add(1, msg(90, 'early'))
    s.add(1, msg(110, 'late'))
    s.add(0, msg(100, 'a'))
    assert out == [('a', 'early')]
    s2 = ApproxTimeSync(2, 10, 0.1)
    out2 = collect(s2)
    s2.add(1, msg(110, 'late'))
    s2.add(1, msg(90, 'early'))
    s2.add(0, msg(100, 'a'))
    assert out2 == [('a', 'late')]


def test_headerless():
    s = ApproxTimeSync(2, 10, 0.1)
    assert s.add(0, SimpleNamespace()) is None
    assert s.stats['headerless_dropped'] == 1
    s = ApproxTimeSync(2, 10, 0.1, allow_headerless=True, clock=lambda: 5 * MS)
    out = collect(s)
    s.add(0, SimpleNamespace(tag='h'))
    s.add(1, msg(5, 'b'))
    assert out == [('h', 'b')]


def test_three_inputs_strict_spread():
    s = ApproxTimeSync(3, 10, 0.05)
    out = collect(s)
    s.add(0, msg(100, 'a'))
    s.add(1, msg(150, 'b'))  # |150-100| <= 50 but the spread must be < 50
    s.add(2, msg(120, 'c'))
    assert out == []
    s.add(1, msg(130, 'b2'))
    assert out == [('a', 'b2', 'c')]


# ----------------------------------------------------------------- issue 12: message_filters
def test_rclpy_time_stamps_are_accepted():
    from rclpy.time import Time
    s = ApproxTimeSync(2, 5, 0.05)
    out = collect(s)
    a = SimpleNamespace(header=SimpleNamespace(stamp=Time(nanoseconds=100 * MS)), tag='a')
    b = SimpleNamespace(header=SimpleNamespace(stamp=Time(nanoseconds=110 * MS)), tag='b')
    s.add(0, a)
    s.add(1, b)
    assert out == [('a', 'b')]


def test_header_without_stamp_is_headerless():
    s = ApproxTimeSync(2, 5, 0.05)
    s.add(0, SimpleNamespace(header=SimpleNamespace(frame_id='x')))
    assert s.stats['headerless_dropped'] == 1
    now = {'t': 100 * MS}
    s2 = ApproxTimeSync(2, 5, 0.05, allow_headerless=True, clock=lambda: now['t'])
    out = collect(s2)
    s2.add(0, SimpleNamespace(header=SimpleNamespace(frame_id='x'), tag='h'))
    s2.add(1, msg(101, 'b'))
    assert out == [('h', 'b')]


def test_compat_calls_back_before_deleting():
    s = ApproxTimeSync(2, 5, 0.05, strict_compat=True)
    seen = []
    s.registerCallback(lambda a, b: seen.append((len(s.queues[0]), len(s.queues[1]))))
    s.add(0, msg(100, 'a'))
    s.add(1, msg(100, 'b'))
    assert seen == [(1, 1)]                  # still queued while the callback runs
    assert s.queues == [{}, {}]


def test_reset_one_input_and_remove():
    s = ApproxTimeSync(2, 5, 0.05, strict_compat=False)
    s.add(0, msg(100, 'a'))
    s.add(1, msg(300, 'b'))
    s.reset(1)
    assert list(s.queues[0]) == [100 * MS] and s.queues[1] == {}
    assert s.remove(0, 100 * MS).tag == 'a' and s.queues[0] == {}
