"""Thread priorities: the one place the project sets a nice value (Linux only).

A nice value on Linux belongs to a thread: ``setpriority(PRIO_PROCESS, tid, ...)``
with a thread id changes that thread alone.  Elsewhere the same call would change the
whole process, so nothing is done there.  Raising a nice value needs no privilege;
lowering it again does, so a thread that starts processes must not be lowered (they
would inherit its value).

Who runs lower, and why (docs/architecture.md, "Priorities and load"): a robot started
alone runs its Zenoh threads 5 below its control loop (on a busy machine the loop then
gets the CPU first; on an idle one nothing changes).  The launcher starts the robots
themselves 5 below the hub, the observer, the supervisor, the recorder and its own
bookkeeping (``swarm.launch.launcher.ROBOT_NICE``), which serve them all, with their
Zenoh threads 5 below their loop there too (``ROBOT_IO_NICE``).
"""

from __future__ import annotations

import os
import sys
import threading

__all__ = ["lower_priority", "nice_at_least", "thread_names", "nice_of"]


def lower_priority(by: int, tid: int | None = None) -> bool:
    """Raise the nice value of thread ``tid`` (default: the calling thread) by ``by``,
    at most to 19.  True if done; False off Linux or if the thread is gone."""
    if by <= 0 or not sys.platform.startswith("linux"):
        return False
    tid = threading.get_native_id() if tid is None else tid
    try:
        return nice_at_least(nice_of(tid) + by, tid)
    except OSError:
        return False


def nice_at_least(value: int, tid: int) -> bool:
    """Make thread ``tid``'s nice value at least ``value`` (at most 19); True if it was
    changed.  Idempotent: a thread already at or above it is left alone."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        value = min(19, value)
        if os.getpriority(os.PRIO_PROCESS, tid) >= value:
            return False
        os.setpriority(os.PRIO_PROCESS, tid, value)
        return True
    except OSError:
        return False


#: Zenoh's runtime pools (zenoh-runtime's ZRuntime); their threads are named "{pool}-{i}".
ZENOH_POOLS = frozenset({"app", "acc", "tx", "rx", "net"})


def thread_names(pid: int | str = "self") -> dict[int, str]:
    """Thread id -> name (``comm``) of the threads of a process (Linux /proc; else {})."""
    out: dict[int, str] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for t in tids:
        try:
            with open(f"/proc/{pid}/task/{t}/comm") as f:
                out[int(t)] = f.read().strip()
        except (OSError, ValueError):
            pass
    return out


def nice_of(tid: int) -> int:
    """The nice value of a thread or process (Linux)."""
    return os.getpriority(os.PRIO_PROCESS, tid)
