"""Several processes on one benchmark folder: a run is claimed before it starts, so none runs twice.

A claim is an exclusive ``flock`` on ``<run>/claim.lock``. The kernel drops it when its holder
ends, however it ends (an exception, SIGTERM, SIGKILL), so a dead holder never blocks a run and
there is no stale-claim logic to get wrong. The holder writes its host and process id into the
file, for people who look. The file is never deleted: deleting a lock file while another process
has it open would let two processes hold "the" lock on two different files.

Locks are those of one machine (or of a file system whose ``flock`` works across machines, as NFS
v4 on Linux); the Ray backend schedules runs itself and takes no claims.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from typing import IO, Any

from sb3_mattar.benchmark.spec import RESULT_FILE, RunFn, RunSpec, execute, load_finished, write_json

CLAIM_FILE = "claim.lock"


class RunClaim:
    """A non-blocking claim on one run folder; ``acquire()`` says whether this process now holds it.

    :param folder: the run's folder (created if missing).
    """

    def __init__(self, folder: str) -> None:
        self.path = os.path.join(folder, CLAIM_FILE)
        os.makedirs(folder, exist_ok=True)
        self._file: IO[str] | None = None

    def acquire(self) -> bool:
        """Take the claim if no live process holds it; never waits."""
        if self._file is not None:
            return True
        handle = open(self.path, "a+")  # noqa: SIM115 (held open for as long as the claim)
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            return False
        handle.truncate(0)
        handle.write(json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "since": time.time()}))
        handle.flush()
        self._file = handle
        return True

    def release(self) -> None:
        """Give the claim back (closing the file drops the lock)."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def holder(self) -> dict[str, Any] | None:
        """Who wrote the claim file last (the holder while the claim is held), or None."""
        try:
            with open(self.path) as f:
                return json.loads(f.read() or "null")
        except (OSError, ValueError):
            return None


def _locked_inodes() -> set[str] | None:
    """``major:minor:inode`` of every file with a lock on it now (Linux's ``/proc/locks``), or None elsewhere."""
    try:
        with open("/proc/locks") as f:
            lines = f.read().splitlines()
    except OSError:
        return None
    # "1: FLOCK  ADVISORY  WRITE 28165 fe:00:5408996 0 EOF" (blocked waiters have a "->" field first)
    return {fields[5] for fields in (line.replace("->", "").split() for line in lines) if len(fields) > 5}


def claim_holder(folder: str) -> dict[str, Any] | None:
    """Who holds the run's claim now (host, pid, since), without taking it; None if nobody does.

    Reads Linux's ``/proc/locks``; where that is missing, the last holder written in the file is
    returned if its process still lives on this host.
    """
    path = os.path.join(folder, CLAIM_FILE)
    try:
        stat = os.stat(path)
    except OSError:
        return None
    holder = RunClaim(folder).holder()
    locked = _locked_inodes()
    if locked is not None:
        held = f"{os.major(stat.st_dev):02x}:{os.minor(stat.st_dev):02x}:{stat.st_ino}" in locked
        return holder if held and holder else None
    if not holder or holder.get("host") != socket.gethostname():
        return None
    try:
        os.kill(int(holder["pid"]), 0)
    except (OSError, ValueError, KeyError):
        return None
    return holder


def execute_claimed(run_fn: RunFn, spec: RunSpec, folder: str, force: bool = False) -> dict[str, Any] | None:
    """Do one run unless another process holds it; return its result, or None while it is held elsewhere.

    Under the claim the run is looked up again (another process may have finished it since this one
    listed the grid) and its result is written before the claim is given back, so whoever takes the
    claim next finds it finished.

    :param run_fn: the run function.
    :param spec: the run.
    :param folder: the run's folder.
    :param force: run it again even where it finished (the first time this process gets the claim).
    """
    claim = RunClaim(folder)
    if not claim.acquire():
        return None
    try:
        finished = None if force else load_finished(folder, spec)
        if finished is not None:
            return finished
        result = execute(run_fn, spec, folder)
        write_json(os.path.join(folder, RESULT_FILE), result)
        return result
    finally:
        claim.release()
