"""Progress of the long stages (level builds, spectra, sweeps) on rank 0, with the time left.

`progress(items, what, comm)` iterates over `items` and shows how far it got, on rank 0 only:

* on a terminal (stderr is a tty): a tqdm bar, with tqdm's estimate of the time left;
* otherwise (a log file, a pipe, a batch job): plain lines through the ``peri_cg.app.progress``
  logger (so ``peri-cg: ...`` on stderr at the INFO level, silenced by ``--quiet``), one when an
  item is done at least `interval` seconds or a tenth of the items after the last line, and, while
  an item runs, one every `interval` seconds (a heartbeat from a timer thread: a 60 s level build
  shows 6 lines, not a silent minute):

      peri-cg: coarsen: 1/3 levels done, 12 s elapsed, about 24 s left
      peri-cg: coarsen: 1/3 levels done, the next running for 10 s, 22 s elapsed

`running(what, comm)` is the heartbeat alone, for a stage with no items to count (a dynamics run,
a sweep, one long factorization): off a terminal, ``peri-cg: stage dynamics: running for 20 s``
every `interval` seconds while it runs, silent while a `progress` inside it shows its own lines.

The timer threads only log (no MPI, no PETSc), and stop when the iteration or stage ends however it ends.
"""
from __future__ import annotations

import contextlib
import logging
import sys
import threading
import time

log = logging.getLogger(__name__)

INTERVAL = 10.0  # seconds between plain lines
_ACTIVE = [0]    # progress loops showing their own lines now (a stage's heartbeat is quiet meanwhile)


def progress(items, what: str, comm=None, unit: str = "level", interval: float | None = None, stream=None):
    """`items`, with their progress shown on rank 0 of `comm` (a bar on a terminal, else plain lines)."""
    stream = sys.stderr if stream is None else stream
    if comm is not None and comm.getRank() != 0:
        return Plain(items, what, unit, interval, quiet=True)
    if _is_terminal(stream):
        from tqdm import tqdm

        return tqdm(items, desc=f"peri-cg: {what}", unit=unit, leave=False, file=stream)
    return Plain(items, what, unit, interval)


@contextlib.contextmanager
def running(what: str, comm=None, interval: float | None = None, stream=None):
    """Off a terminal, on rank 0: a line every `interval` seconds while the block runs (see above)."""
    stream = sys.stderr if stream is None else stream
    if (comm is not None and comm.getRank() != 0) or _is_terminal(stream):
        yield
        return
    interval = INTERVAL if interval is None else float(interval)
    start, stop = time.perf_counter(), threading.Event()

    def heartbeat():
        while not stop.wait(interval):
            if _ACTIVE[0] == 0:
                log.info("%s: running for %s", what, _seconds(time.perf_counter() - start))

    thread = threading.Thread(target=heartbeat, name=f"peri-cg progress {what}", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a closed or a fake stream
        return False


def _seconds(t: float) -> str:
    return f"{t:.1f} s" if t < 10 else f"{t:.0f} s" if t < 120 else f"{t / 60:.1f} min"


class Plain:
    """Iterates over `items` and logs plain progress lines (see the module docstring); `disable`
    is True as tqdm's (no bar is drawn), `lines` keeps what it logged."""

    disable = True

    def __init__(self, items, what: str, unit: str = "level", interval: float | None = None, quiet: bool = False):
        self.items, self.what, self.unit = items, what, unit
        self.interval = INTERVAL if interval is None else float(interval)
        self.quiet = quiet
        self.lines: list[str] = []
        try:
            self.total = len(items)
        except TypeError:
            self.total = None

    def __len__(self) -> int:
        return len(self.items)

    def _emit(self, text: str) -> None:
        line = f"{self.what}: {text}"
        self.lines.append(line)
        log.info("%s", line)

    def _units(self, n) -> str:
        return self.unit if n == 1 else f"{self.unit}s"

    def __iter__(self):
        if self.quiet or self.total == 0:
            yield from self.items
            return
        start = last = time.perf_counter()
        state = {"done": 0, "item_start": start}
        lock, stop = threading.Lock(), threading.Event()

        def heartbeat():
            while not stop.wait(self.interval):
                with lock:
                    now = time.perf_counter()
                    if now - state["last"] < 0.5 * self.interval:  # a line went out just now
                        continue
                    of = f"/{self.total} {self._units(self.total)}" if self.total is not None else \
                        f" {self._units(state['done'])}"
                    self._emit(f"{state['done']}{of} done, the next running for "
                               f"{_seconds(now - state['item_start'])}, {_seconds(now - start)} elapsed")
                    state["last"] = now

        state["last"] = last
        thread = threading.Thread(target=heartbeat, name=f"peri-cg progress {self.what}", daemon=True)
        thread.start()
        step = max(1, (self.total or 10) // 10)
        _ACTIVE[0] += 1
        try:
            for item in self.items:
                yield item
                with lock:
                    now = time.perf_counter()
                    state["done"] += 1
                    done = state["done"]
                    state["item_start"] = now
                    if done == self.total or now - state["last"] >= self.interval or done % step == 0:
                        elapsed = now - start
                        if self.total is not None:
                            left = elapsed / done * (self.total - done)
                            tail = f", about {_seconds(left)} left" if done < self.total else ""
                            self._emit(f"{done}/{self.total} {self._units(self.total)} done, "
                                       f"{_seconds(elapsed)} elapsed{tail}")
                        else:
                            self._emit(f"{done} {self._units(done)} done, {_seconds(elapsed)} elapsed")
                        state["last"] = now
        finally:
            _ACTIVE[0] -= 1
            stop.set()
            thread.join()
