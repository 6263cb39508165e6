"""Time and peak resident memory of named stages, per MPI rank (the benchmarks' meter).

    stages = Stages(comm)
    with stages("assembly"):
        ...
    stages.rows["assembly"]  # {"seconds": max over ranks, "peak_mb": [per rank], "own_mb": [...], "grown_mb": [...]}

Before each stage every rank resets the kernel's peak-RSS counter (``echo 5 >
/proc/self/clear_refs``, Linux) and after it reads VmHWM: "peak" is the process's peak during the
stage (all that is live, the stage's transient included), "own" that peak less the resident set
at the stage's start (what the stage itself needs), "grown" what it leaves behind. Each stage is
also a PETSc log stage (-log_view breaks the cost down by stage).
"""
from __future__ import annotations

import time


def status(key: str) -> float:
    """A memory line of /proc/self/status (VmRSS, VmHWM) in MB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key):
                return float(line.split()[1]) / 1024.0  # MB
    return float("nan")


class Stages:
    """Times and per-rank peaks of the stages run inside `with stages(name):`."""

    def __init__(self, comm, before=None):
        self.comm, self.rows, self.before = comm, {}, before  # before(): called as each stage starts

    def __call__(self, name):
        return _Stage(self, name)


class _Stage:
    def __init__(self, owner, name):
        self.owner, self.name = owner, name

    def __enter__(self):
        from petsc4py import PETSc

        if self.owner.before is not None:
            self.owner.before()
        self.owner.comm.barrier()
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # reset VmHWM to the current RSS
        self.rss0 = status("VmRSS")
        self.log = PETSc.Log.Stage(self.name)  # -log_view: the cost of each stage
        self.log.push()
        self.t0 = time.perf_counter()

    def __exit__(self, *exc):
        seconds = time.perf_counter() - self.t0
        self.log.pop()
        self.owner.comm.barrier()
        mpi = self.owner.comm.tompi4py()
        peak = status("VmHWM")
        self.owner.rows[self.name] = {"seconds": mpi.allreduce(seconds, op=max_op()), "peak_mb": mpi.allgather(peak),
                                      "own_mb": mpi.allgather(peak - self.rss0),
                                      "grown_mb": mpi.allgather(status("VmRSS") - self.rss0)}
        return False


def max_op():
    from mpi4py import MPI

    return MPI.MAX
