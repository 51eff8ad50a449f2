"""A job's lease holder: who owns a job (`Owner`: a worker's name, pid, host and boot id), whether
that process is known gone (`owner_gone`), and the error of a worker that lost its job
(`LeaseLost`). No database here: the run folders of a job (`station.stage_runs`) are judged
by the same test as the queue's leases (`station.db.Store.claim`).
"""
from __future__ import annotations

import functools
import os
import socket
from dataclasses import dataclass


class LeaseLost(Exception):
    """The job is no longer this worker's: another one has taken it over (or it was handed
    back), so whatever this worker would still write about it is dropped."""


@functools.lru_cache(maxsize=1)
def boot_id() -> str:
    """This machine's boot id (Linux; empty elsewhere): a process id means something only
    within one boot."""
    try:
        with open("/proc/sys/kernel/random/boot_id") as fh:
            return fh.read().strip()
    except OSError:
        return ""


def pid_running(pid: int) -> bool:
    """Whether process ``pid`` of this machine still runs (an exited one not yet reaped does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rpartition(")")[2].split()[0] not in ("Z", "X")
    except (OSError, IndexError):
        return True


@dataclass(frozen=True)
class Owner:
    """Who holds a job's lease: the worker's name and the process it runs in (pid, host, boot id)."""

    name: str
    pid: int
    host: str
    boot: str

    @classmethod
    def here(cls, name: str) -> "Owner":
        """A worker ``name`` of this process."""
        return cls(name, os.getpid(), socket.gethostname(), boot_id())


def owner_gone(pid: int | None, host: str | None, boot: str | None) -> bool:
    """Whether a lease's owner is known to be dead: a process of this machine (same host name
    and boot id) that no longer runs. An owner elsewhere is never known dead: its lease expires."""
    return (pid is not None and bool(boot) and host == socket.gethostname() and boot == boot_id()
            and not pid_running(pid))
