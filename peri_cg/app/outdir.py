"""The output directory of a run as one unit: checked, locked, staged and swapped in at the end.

    with OutputDir(out_dir, comm) as out:      # checked writable, locked, leftovers cleaned
        ... stages write into out.staging ...
        out.commit(files)                       # the staging directory replaces out_dir

* `check` (before any work): the location must be a directory or creatable: not an existing file,
  not under a file, on a writable file system. An `OutputError` (exit code 2) otherwise.
* A symbolic link (the location, or a directory on its path) is followed: the run writes into the
  directory the link points to, and the link stays as it was (the swap renames the target, never
  the link, so no `.<name>.old-*` link is left behind).
* A lock, ``fcntl.flock`` on ``.<name>.lock`` next to the directory, keeps two runs out of one
  directory: the second is refused at once, naming the lock.
* The run writes into ``.<name>.staging-<pid>-<token>`` (a sibling: same file system, so the swap
  is two renames). `commit` renames the previous directory aside, the staging directory onto its
  name, and then removes the previous one: a run killed at any point leaves the previous complete
  set (or, between the two renames, the previous set under ``.<name>.old-*``, which the next run
  restores), never a mix. Files of the previous set the new run lists without writing them (a
  reused hierarchy.npz) are carried over; files no run of peri-cg wrote (not in the previous
  report.json's "files") are kept.
* Leftovers of dead runs (staging and old directories, ``.part`` files) are removed once the lock
  is held: a holder of the lock is the only live run.

Under MPI rank 0 does all of it and broadcasts the outcome, so that every rank raises the same
error (collective: no rank waits for another that stopped).
"""
from __future__ import annotations

import contextlib
import fcntl
import glob
import json
import os
import secrets
import shutil
import tempfile

from peri_cg.errors import InputError


class OutputError(InputError):
    """The output location cannot be used: the message names it and the fix."""

    def __init__(self, message: str):
        super().__init__(message, field="--out")


def collective(comm, action):
    """`action()` on rank 0; its result, or its error, raised on every rank (an OSError as an
    OutputError naming the file): no rank is left waiting for one that stopped."""
    outcome = None
    if comm is None or comm.getRank() == 0:
        try:
            outcome = ("ok", action())
        except OSError as error:
            outcome = ("error", OutputError(f"{error.filename or ''}: cannot write: {error.strerror or error}"))
        except Exception as error:  # noqa: BLE001 - re-raised on every rank below
            outcome = ("error", error)
    if comm is not None and comm.getSize() > 1:
        outcome = comm.tompi4py().bcast(outcome, root=0)
    if outcome[0] == "error":
        raise outcome[1]
    return outcome[1]


def check_writable(target: str) -> None:
    """OutputError unless `target` is, or can be made, a directory this process can write."""
    target = os.path.realpath(target)  # a symbolic link: its target is the output directory
    if os.path.exists(target) and not os.path.isdir(target):
        raise OutputError(f"{target}: the output location is an existing file, not a directory; give --out a "
                          f"directory")
    ancestor = os.path.dirname(target)
    while not os.path.exists(ancestor):
        ancestor = os.path.dirname(ancestor)
    if not os.path.isdir(ancestor):
        raise OutputError(f"{target}: the output location is under {ancestor}, which is a file; give --out a "
                          f"directory path")
    try:  # a real probe: os.access says yes to root on a read-only file system
        with tempfile.TemporaryFile(dir=ancestor, prefix=".peri-cg-probe-"):
            pass
    except OSError as error:
        raise OutputError(f"{target}: cannot write in {ancestor} ({error.strerror}); choose a writable --out "
                          f"directory") from None


class OutputDir:
    def __init__(self, target: str, comm=None):
        self.target = os.path.realpath(target)  # through symbolic links: the link itself is never replaced
        self.comm = comm
        parent, name = os.path.split(self.target)
        self.parent, self.name = parent, name
        self.lock_path = os.path.join(parent, f".{name}.lock")
        self.staging: str | None = None
        self._lock = None

    def __enter__(self) -> OutputDir:
        self.staging = collective(self.comm, self._open)
        return self

    def __exit__(self, *exc) -> None:
        collective(self.comm, self._close)

    def _open(self) -> str:
        check_writable(self.target)
        os.makedirs(self.parent, exist_ok=True)
        lock = open(self.lock_path, "a")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.close()
            raise OutputError(f"{self.target}: another run is writing to this output directory (it holds "
                              f"{self.lock_path}); wait for it to finish or give another --out") from None
        self._lock = lock
        self.clean()
        staging = os.path.join(self.parent, f".{self.name}.staging-{os.getpid()}-{secrets.token_hex(4)}")
        os.mkdir(staging)
        return staging

    def clean(self) -> None:
        """Leftovers of dead runs (the lock is held: no other run is live)."""
        old = sorted(glob.glob(os.path.join(glob.escape(self.parent), f".{glob.escape(self.name)}.old-*")))
        if old and not os.path.exists(self.target):  # killed between the two renames of a commit
            os.rename(old.pop(), self.target)
        for path in old + glob.glob(os.path.join(glob.escape(self.parent), f".{glob.escape(self.name)}.staging-*")):
            if os.path.islink(path):  # left by a version that swapped a linked --out (rmtree refuses links)
                os.unlink(path)
            else:
                shutil.rmtree(path, ignore_errors=True)
        if os.path.isdir(self.target):
            for part in glob.glob(os.path.join(glob.escape(self.target), ".*.part")):
                with contextlib.suppress(OSError):
                    os.unlink(part)

    def commit(self, files) -> None:
        """The staging directory becomes the output directory (listed `files` not written are carried over)."""
        collective(self.comm, lambda: self._commit(list(files)))

    def _commit(self, files: list) -> None:
        if os.path.isdir(self.target):
            ours = set(files) | set(_previous_files(self.target))
            for entry in os.listdir(self.target):
                carried = entry in files or entry not in ours
                destination = os.path.join(self.staging, entry)
                if carried and not os.path.lexists(destination) and not entry.endswith(".part"):
                    _link_or_copy(os.path.join(self.target, entry), destination)
            old = os.path.join(self.parent, f".{self.name}.old-{os.getpid()}-{secrets.token_hex(4)}")
            os.rename(self.target, old)
            os.rename(self.staging, self.target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(self.staging, self.target)
        self.staging = None

    def _close(self) -> None:
        if self.staging is not None:  # not committed: the run failed, the previous set stays
            shutil.rmtree(self.staging, ignore_errors=True)
            self.staging = None
        if self._lock is not None:
            self._lock.close()  # releases the flock
            self._lock = None


def _previous_files(directory: str) -> list:
    try:
        with open(os.path.join(directory, "report.json"), encoding="utf-8") as f:
            files = json.load(f).get("files", [])
        return [name for name in files if isinstance(name, str)]
    except (OSError, ValueError, AttributeError):
        return []


def _link_or_copy(source: str, destination: str) -> None:
    if os.path.isdir(source):
        shutil.copytree(source, destination, symlinks=True)
        return
    try:
        os.link(source, destination)
    except OSError:
        shutil.copy2(source, destination)
