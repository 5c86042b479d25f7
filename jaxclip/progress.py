"""Progress bars on a terminal, plain lines in a log.

tqdm redraws its bar with carriage returns, which a log file keeps as one frame per redraw.
When the stream is not a terminal, ``progress`` returns a ``LineProgress`` instead: the same
calls, one line per update (at most one a second, and always the last), no control codes.
"""

import sys
import time

from tqdm import tqdm

LINE_INTERVAL_S = 1.0  # A log gets a line per update, but no more than one a second.


def progress(iterable=None, *, file=None, **options):
    """``tqdm(iterable, **options)`` on a terminal, ``LineProgress`` anywhere else."""
    file = file or sys.stderr
    is_terminal = getattr(file, "isatty", lambda: False)()
    bar = tqdm if is_terminal else LineProgress
    return bar(iterable, file=file, **options)


class LineProgress:
    """tqdm's interface (iteration, ``update``, ``set_postfix``, ``close``, use in ``with``) as
    lines like ``train-clip: 3/100 epoch, 2.0 s, loss=0.41``."""

    def __init__(
        self,
        iterable=None,
        *,
        file,
        total=None,
        initial=0,
        desc="",
        unit="it",
        disable=False,
        leave=True,
        **_ignored,  # tqdm's drawing options (dynamic_ncols, ...) mean nothing on a line.
    ):
        del leave
        self.iterable, self.file, self.desc, self.unit = iterable, file, desc, unit
        if total is None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.total, self.n, self.disable = total, initial, disable
        self.postfix: dict = {}
        self.started = time.perf_counter()
        self.printed_at: float | None = None
        self.printed_n = initial

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update(1)

    def __enter__(self):
        return self

    def __exit__(self, *exception):
        self.close()

    def set_postfix(self, values=None, refresh=True, **more):
        del refresh
        self.postfix = {**(values or {}), **more}

    def update(self, n=1):
        self.n += n
        now = time.perf_counter()
        finished = self.total is not None and self.n >= self.total
        if finished or self.printed_at is None or now - self.printed_at >= LINE_INTERVAL_S:
            self._print(now)

    def close(self):
        if self.n != self.printed_n:  # The last update was held back by the interval.
            self._print(time.perf_counter())

    def _print(self, now: float) -> None:
        self.printed_at, self.printed_n = now, self.n
        if self.disable:
            return
        count = f"{self.n}/{self.total}" if self.total is not None else f"{self.n}"
        fields = [f"{count} {self.unit}", f"{now - self.started:.1f} s"]
        fields += [f"{key}={value}" for key, value in self.postfix.items()]
        label = f"{self.desc}: " if self.desc else ""
        print(label + ", ".join(fields), file=self.file, flush=True)
