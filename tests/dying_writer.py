"""Kill-mid-write helper for the atomic-write tests (imported by subprocesses they start).

`kill_savez_after(limit)` makes every later np.savez write through a file wrapper that SIGKILLs the
process once `limit` bytes of the archive are out: the write stops in the middle, as in a crash.
"""
import os
import signal

import numpy as np


class Dying:
    """The file np.savez writes to: SIGKILL once `limit` bytes are out."""

    def __init__(self, f, limit: int):
        self.f, self.limit, self.written = f, limit, 0

    def write(self, b):
        b = bytes(b)
        if self.written + len(b) > self.limit:
            self.f.write(b[:self.limit - self.written])
            self.f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        self.written += len(b)
        return self.f.write(b)

    def __getattr__(self, name):
        return getattr(self.f, name)


def kill_savez_after(limit: int) -> None:
    real_savez = np.savez
    np.savez = lambda f, **arrays: real_savez(Dying(f, limit), **arrays)
