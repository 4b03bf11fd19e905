"""Inference worker thread with a queue of one: the newest frame wins.

``submit(job)`` never blocks: it replaces a pending job (counted in ``dropped`` and in
``replaced``: the thread was slower than the jobs came) and wakes the thread, which calls
``fn(job)`` and hands the return value to ``on_result``. Exceptions in ``fn`` /
``on_result`` are counted in ``errors`` (the last one kept in ``last_error``) and never kill
the thread.
"""
import threading
from typing import Callable, Optional


class InferenceWorker:
    """Single background thread; latest-wins slot of one."""

    def __init__(self, fn: Callable, on_result: Optional[Callable] = None,
                 name: str = 'scafusion-infer'):
        self.fn = fn
        self.on_result = on_result
        self._cv = threading.Condition()
        self._pending = None
        self._has_pending = False
        self._busy = False
        self._stop = False
        self.submitted = 0
        self.dropped = 0        # every job that was not run (replaced, discarded, at stop)
        self.replaced = 0       # jobs replaced by a newer one while the thread was busy
        self.done = 0
        self.errors = 0
        self.last_error = ''
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, job) -> bool:
        """Queue ``job`` (replacing a pending one); False when a pending job was dropped."""
        with self._cv:
            dropped = self._has_pending
            if dropped:
                self.dropped += 1
                self.replaced += 1
            self._pending = job
            self._has_pending = True
            self.submitted += 1
            self._cv.notify()
        return not dropped

    def discard_pending(self) -> bool:
        """Drop the waiting job (not the running one); True when one was dropped."""
        with self._cv:
            had = self._has_pending
            if had:
                self.dropped += 1
            self._pending, self._has_pending = None, False
            self._cv.notify_all()
            return had

    @property
    def busy(self) -> bool:
        """Tell whether a job runs or waits."""
        with self._cv:
            return self._busy or self._has_pending

    def wait_idle(self, timeout: Optional[float] = None) -> bool:
        """Block until no job runs or waits (tests, shutdown); False on timeout."""
        with self._cv:
            return self._cv.wait_for(lambda: not (self._busy or self._has_pending), timeout)

    def _run(self):
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._has_pending or self._stop)
                if self._stop:
                    return
                job, self._pending, self._has_pending = self._pending, None, False
                self._busy = True
            try:
                out = self.fn(job)
                if self.on_result is not None:
                    self.on_result(out)
            except Exception as e:  # noqa: B902 (the worker must survive any job)
                self.errors += 1
                self.last_error = f'{type(e).__name__}: {e}'
            finally:
                with self._cv:
                    self._busy = False
                    self.done += 1
                    self._cv.notify_all()

    @property
    def alive(self) -> bool:
        """Tell whether the thread still runs (a job outlived ``stop``'s timeout)."""
        return self._thread.is_alive()

    def stop(self, timeout: float = 10.0):
        """Stop the thread after the running job (a pending job is discarded)."""
        with self._cv:
            self._stop = True
            if self._has_pending:
                self.dropped += 1
            self._pending, self._has_pending = None, False
            self._cv.notify_all()
        self._thread.join(timeout)
