"""The one progress bar of the command-line tools (sim, replay, inference): stderr, no deps."""
import sys
import time


class Progress:
    """A tiny stderr progress bar: ``label [#####.....]  42.0% 12.3s eta 17.0s extra``.

    Redraws at most every ``min_interval`` seconds (and on the last step); ``enabled=False``
    draws nothing.
    """

    def __init__(self, total, label='', enabled=True, stream=None, min_interval=0.5):
        self.total, self.label, self.enabled = max(int(total), 1), label, enabled
        self.stream = stream or sys.stderr
        self.min_interval = float(min_interval)
        self.t0 = time.monotonic()
        self.n = 0
        self._last = None
        self._closed = False

    def update(self, n=1, extra=''):
        """Advance by ``n`` and redraw (``extra``: text after the bar)."""
        self.n += n
        if not self.enabled:
            return
        now = time.monotonic()
        done = self.n >= self.total
        if not done and self._last is not None and now - self._last < self.min_interval:
            return
        self._last = now
        frac = min(self.n / self.total, 1.0)
        bar = '#' * int(30 * frac) + '.' * (30 - int(30 * frac))
        el = now - self.t0
        eta = el / frac - el if frac > 0 else 0.0
        tail = f' {extra}' if extra else ''
        self.stream.write(f'\r{self.label} [{bar}] {100 * frac:5.1f}% {el:6.1f}s '
                          f'eta {eta:6.1f}s{tail}')
        self.stream.flush()

    def close(self):
        """End the bar's line."""
        if self.enabled and not self._closed:
            self.stream.write('\n')
            self.stream.flush()
        self._closed = True
