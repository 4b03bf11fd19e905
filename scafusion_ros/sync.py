"""A faithful, rclpy-free replica of Jazzy's ``message_filters.ApproximateTimeSynchronizer``.

``ApproxTimeSync(n_inputs, queue_size, slop_s)`` reproduces the Python
``ApproximateTimeSynchronizer`` of ros2/message_filters 4.11.2 (the Jazzy release) step for
step:

1. the stamp is ``header.stamp`` in integer nanoseconds (``slop`` too, as ``Duration`` does);
   headerless messages are dropped unless ``allow_headerless`` (then the clock gives the stamp);
2. under a plain lock, ``Q[i][t] = msg`` (a duplicate stamp overwrites), then ``Q[i]`` is
   trimmed to ``queue_size`` by deleting its minimum key (the new message can be evicted);
3. for every other input j the candidates are the keys with ``|s - t| <= slop`` sorted by
   ``|s - t|`` (stable); an input without candidates ends the call (the message stays queued);
4. ``itertools.product`` over the candidate lists (last input fastest), ``t`` inserted at i;
   the first combination with ``max - min < slop`` (strict) whose stamps are all still queued
   wins;
5. its messages are emitted in input order (the callbacks run first, as
   ``signalMessage`` precedes the deletion in Jazzy), then their keys are deleted.

``strict_compat=True`` (the default) is bug-compatible: the callback runs while the lock is
held and an exception in it leaves the lock held forever; older unmatched messages linger and
can be emitted after newer sets; ``slop = 0`` never matches. ``strict_compat=False`` (the
*safe* mode) adds try/finally around the lock, calls the callbacks after releasing it, drops
queued messages not newer than the last emitted set, uses the supplied node clock for
headerless messages and counts ``matched``, ``evicted`` and ``no_candidate``.

Default of the node (``sync.safe: true``), measured with ``bench/sync_modes.py`` (300
randomised scenarios: 10 Hz cloud, 1-2 cameras at 10/12 Hz, 15 % drops, 0-150 ms arrival
latency, queue 3/5/10, slop 0.03-0.1 s): safe mode emitted 1.7 % fewer sets than
message_filters (18,915 vs 19,243), and 0.2 % fewer of the sets a node can publish (those
newer than every earlier set: 18,915 vs 18,951); a sweep over 10-30 Hz cameras, 1/2/6
cameras and three latency patterns gave at most 3.4 % and 1.2 %. The sets safe mode loses
are almost all ones message_filters emits out of order (older than an emitted set), which
the pipeline would have to drop anyway; it also never deadlocks on a raising callback. No
loss of 19-25 % appeared on these streams.
"""
import itertools
import threading
from typing import Callable, Dict, List, Optional

from msg_adapters.backend import stamp_to_ns


def header_stamp_ns(msg) -> Optional[int]:
    """Return ``msg.header.stamp`` in nanoseconds, or None for a headerless message.

    As message_filters: a message without ``header`` or a header without ``stamp`` is
    headerless; a stamp with ``nanoseconds`` (``rclpy.time.Time``) is taken as is, any other
    through ``sec`` / ``nanosec`` (``Time.from_msg``).
    """
    header = getattr(msg, 'header', None)
    if header is None or not hasattr(header, 'stamp'):
        return None
    stamp = header.stamp
    if hasattr(stamp, 'nanoseconds'):
        return int(stamp.nanoseconds)
    return stamp_to_ns(stamp)


class ApproxTimeSync:
    """Approximate-time synchroniser over ``n_inputs`` inputs (see the module docstring).

    Args:
        n_inputs: number of inputs (>= 1).
        queue_size: per-input queue length.
        slop_s: maximum stamp spread in seconds (strictly less than, as Jazzy).
        allow_headerless: accept messages without a header (stamped by ``clock``).
        clock: ``() -> int`` nanoseconds for headerless messages (default: wall time; Jazzy
            uses a fresh ``ROSClock``, i.e. system time even with ``use_sim_time``).
        strict_compat: bug-compatible mode (True) or safe mode (False).
        stamp_getter: ``msg -> int ns or None`` (default: ``header.stamp``).
    """

    def __init__(self, n_inputs: int, queue_size: int, slop_s: float,
                 allow_headerless: bool = False, clock: Optional[Callable[[], int]] = None,
                 strict_compat: bool = True,
                 stamp_getter: Callable[[object], Optional[int]] = header_stamp_ns):
        if n_inputs < 1:
            raise ValueError('ApproxTimeSync: n_inputs must be >= 1')
        if queue_size < 1:
            raise ValueError('ApproxTimeSync: queue_size must be >= 1')
        self.n = int(n_inputs)
        self.queue_size = int(queue_size)
        # rclpy Duration(seconds=slop) keeps integer nanoseconds (truncation)
        self.slop = int(float(slop_s) * 1e9)
        self.allow_headerless = bool(allow_headerless)
        self.clock = clock
        self.strict_compat = bool(strict_compat)
        self.stamp_getter = stamp_getter
        self.queues: List[Dict[int, object]] = [{} for _ in range(self.n)]
        self.lock = threading.Lock()
        self.callbacks: Dict[int, tuple] = {}
        self._next_id = 0
        self.last_emitted_ns: Optional[int] = None
        self.stats = {'matched': 0, 'evicted': 0, 'no_candidate': 0, 'headerless_dropped': 0,
                      'stale_dropped': 0}

    # ----------------------------------------------------------------- SimpleFilter API
    def registerCallback(self, cb, *args) -> int:  # noqa: N802 (message_filters name)
        """Register ``cb(*msgs, *args)``; return its connection id."""
        conn = self._next_id
        self._next_id += 1
        self.callbacks[conn] = (cb, args)
        return conn

    register_callback = registerCallback

    def _signal(self, msgs):
        for cb, args in list(self.callbacks.values()):
            cb(*(msgs + list(args)))

    def _now_ns(self) -> int:
        if self.clock is not None:
            return int(self.clock())
        import time
        return time.time_ns()

    # ----------------------------------------------------------------- the algorithm
    def add(self, index: int, msg) -> Optional[list]:
        """Feed ``msg`` on input ``index``; return the emitted set (or None)."""
        if not 0 <= index < self.n:
            raise IndexError(f'ApproxTimeSync: input {index} out of range [0, {self.n})')
        t = self.stamp_getter(msg)
        if t is None:
            if not self.allow_headerless:
                self.stats['headerless_dropped'] += 1
                return None
            t = self._now_ns()
        if self.strict_compat:
            return self._add_compat(index, t, msg)
        return self._add_safe(index, t, msg)

    def _insert(self, index, t, msg):
        q = self.queues[index]
        q[t] = msg
        while len(q) > self.queue_size:
            del q[min(q)]
            self.stats['evicted'] += 1

    def _search(self, index, t):
        """Return the matched stamps per input (input order) or None."""
        if t not in self.queues[index]:
            # evicted by its own trim: Jazzy still searches, and the presence check fails
            pass
        cands = []
        for j in range(self.n):
            if j == index:
                continue
            c = [s for s in self.queues[j] if abs(s - t) <= self.slop]
            if not c:
                self.stats['no_candidate'] += 1
                return None
            c.sort(key=lambda s: abs(s - t))
            cands.append(c)
        for combo in itertools.product(*cands):
            stamps = list(combo)
            stamps.insert(index, t)
            if max(stamps) - min(stamps) < self.slop and all(
                    s in self.queues[k] for k, s in enumerate(stamps)):
                return stamps
        return None

    def _pop(self, stamps):
        msgs = [self.queues[k][s] for k, s in enumerate(stamps)]
        for k, s in enumerate(stamps):
            del self.queues[k][s]
        self.stats['matched'] += 1
        return msgs

    def _add_compat(self, index, t, msg):
        self.lock.acquire()  # no try/finally, as message_filters 4.11.2 (Jazzy)
        self._insert(index, t, msg)
        stamps = self._search(index, t)
        if stamps is None:
            self.lock.release()
            return None
        msgs = [self.queues[k][s] for k, s in enumerate(stamps)]
        self._signal(msgs)  # raising here leaves the lock held, as in Jazzy
        for k, s in enumerate(stamps):   # Jazzy deletes after signalMessage
            self.queues[k].pop(s, None)
        self.stats['matched'] += 1
        self.lock.release()
        return msgs

    def _add_safe(self, index, t, msg):
        msgs = None
        with self.lock:
            if self.last_emitted_ns is not None and t <= self.last_emitted_ns:
                self.stats['stale_dropped'] += 1
                return None
            self._insert(index, t, msg)
            stamps = self._search(index, t)
            if stamps is not None:
                msgs = self._pop(stamps)
                newest = max(stamps)
                self.last_emitted_ns = newest
                for q in self.queues:
                    for s in [s for s in q if s <= newest]:
                        del q[s]
                        self.stats['stale_dropped'] += 1
        if msgs is not None:
            self._signal(msgs)
        return msgs

    def reset(self, index: Optional[int] = None):
        """Forget every queued message (e.g. after a time jump), or only input ``index``'s.

        Either way the safe mode's "last emitted" mark is cleared (older stamps are valid
        again after a backwards jump).
        """
        with self.lock:
            if index is None:
                self.queues = [{} for _ in range(self.n)]
            else:
                self.queues[index] = {}
            self.last_emitted_ns = None

    def remove(self, index: int, stamp_ns: int):
        """Remove the queued message of input ``index`` stamped ``stamp_ns`` (if any)."""
        with self.lock:
            return self.queues[index].pop(int(stamp_ns), None)
