"""Marker state shared by the worker (build) and the timer (clear): each call is atomic.

A backend that pauses ``build`` in the middle of writing its DELETE markers lets ``clear``
run from another thread at the worst moment. With the state's lock the clear waits and then
deletes exactly what that build published (the order build -> clear); without it, the clear
deletes the ids of the build before and the build's own markers stay published although
neither sequential order gives that result.
"""
import threading

import numpy as np

from msg_adapters.backend import get_backend, RclpyBackend
from msg_adapters.markers import DELETE, MarkerConfig, MarkerPublisherState
from scafusion_core.structures import Detections

NAMES = ('car', 'rock')


def dets(n, label=0):
    boxes = np.tile(np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.1, 0.0, 0.0]], np.float32),
                    (n, 1))
    boxes[:, 0] += np.arange(n) * 5
    return Detections(boxes, np.full(n, 0.9, np.float32), np.full(n, label, np.int64), NAMES,
                      'lidar', 1)


class PausingBackend(RclpyBackend):
    """The rclpy backend, pausing at the first DELETE marker once armed."""

    def __init__(self):
        super().__init__()
        self.armed = False
        self.paused, self.release = threading.Event(), threading.Event()

    def new(self, typename, **kw):
        if self.armed and typename.endswith('/Marker') and kw.get('action') == DELETE:
            self.armed = False
            self.paused.set()
            self.release.wait(1.0)
        return super().new(typename, **kw)


def ids(array, action=None):
    return {(m.ns, int(m.id)) for m in array.markers if action is None or m.action == action}


def test_build_and_clear_from_two_threads_are_atomic():
    be = PausingBackend()
    state = MarkerPublisherState(MarkerConfig(mode='replace'), be)
    first = state.build(dets(3))
    before = ids(first)
    assert len(before) == 9 and state.published == before
    out = {}
    be.armed = True
    t_build = threading.Thread(target=lambda: out.update(build=state.build(dets(1, 1))))
    t_build.start()
    assert be.paused.wait(10.0), 'build never wrote a DELETE marker'
    t_clear = threading.Thread(target=lambda: out.update(clear=state.clear('lidar', 2)))
    t_clear.start()
    t_clear.join(0.3)           # without the lock the clear finishes here, mid-build
    be.release.set()
    t_build.join(10.0)
    t_clear.join(10.0)
    built = ids(out['build']) - ids(out['build'], DELETE)
    assert ids(out['build'], DELETE) == before      # build replaced the first boxes
    assert len(built) == 3
    # linearizable as build -> clear: the clear deletes what the build published
    assert ids(out['clear'], DELETE) == built
    assert state.published == set()


def test_many_concurrent_builds_and_clears_leave_a_consistent_state():
    state = MarkerPublisherState(MarkerConfig(mode='replace'), get_backend(None))
    errors = []

    def worker():
        try:
            for k in range(60):
                state.build(dets(1 + k % 4, k % 2))
        except Exception as e:  # noqa: B902
            errors.append(e)

    def timer():
        try:
            for _ in range(60):
                state.clear('lidar', 0)
        except Exception as e:  # noqa: B902
            errors.append(e)
    threads = [threading.Thread(target=worker), threading.Thread(target=timer)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors
    last = state.build(dets(2))
    assert state.published == ids(last) - ids(last, DELETE)
    assert ids(state.clear()) == state.published | ids(last) - ids(last, DELETE)
