"""Where a robot process's CPU goes, measured inside it (docs/architecture.md, "Cost of a
robot").

``bench/bench_emulator.py --only profile`` sets :data:`PROFILE_ENV` to a directory for
the agents it starts.  Each agent then wraps the functions of :data:`FUNCTIONS` (the
control loop's phases and what they call) with an accumulator of this thread's CPU time
(``time.thread_time_ns``: inclusive, so a caller's figure holds its callees'), and at
exit writes ``{pid}.json`` there: per function, the nanoseconds and the calls; per
thread of the process (``/proc``), its name and CPU ticks; and the process's ticks.

Without the variable nothing is wrapped and nothing is written.  A wrapped call costs
about 1 us more (two clock reads), so the totals run a few per cent high; the shares are
what to read.
"""

from __future__ import annotations

import atexit
import functools
import importlib
import json
import os
import threading
import time
from pathlib import Path
from typing import Any

from swarm.net.sched import ZENOH_POOLS, thread_names

__all__ = ["PROFILE_ENV", "FUNCTIONS", "install_from_env", "thread_ticks"]

#: The environment variable that names the directory profiles are written to.
PROFILE_ENV = "SWARM_PROFILE_DIR"

#: ``(module, attribute path)`` of each function measured: the host loop's phases, what
#: a robot's step is made of, and the bus's receive and send paths.
FUNCTIONS: tuple[tuple[str, str], ...] = (
    ("swarm.net.host", "_Host._wait"),
    ("swarm.net.host", "_Host._deliver"),
    ("swarm.net.host", "_Host._step"),
    ("swarm.net.host", "_Host._send"),
    ("swarm.net.host", "Outbox.send"),
    ("swarm.net.host", "encode"),
    ("swarm.net.zenoh_bus", "Bus.put_bytes"),
    ("swarm.net.zenoh_bus", "Bus._brief"),
    ("swarm.net.zenoh_bus", "Bus._receive"),
    ("swarm.nodes.robot", "RobotNode.step"),
    ("swarm.nodes.robot", "RobotNode.on_brief"),
    ("swarm.nodes.robot", "RobotNode.on_message"),
    ("swarm.nodes.robot", "RobotNode._group_view"),
    ("swarm.nodes.robot", "RobotNode._publish"),
    ("swarm.nodes.robot", "control_tick"),
    ("swarm.nodes.robot", "robot_state_msg"),
    ("swarm.nodes.table", "NeighbourTable.snapshot"),
    ("swarm.nodes.deadlock", "Deadlock.update"),
    ("swarm.core.tick", "_nominal"),
    ("swarm.core.tick", "safety_rows"),
    ("swarm.core.qp", "SafetyQP.solve"),
    ("swarm.core.qp", "_Dense.run"),
)

_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def thread_ticks(pid: int | str = "self", main_tid: int | None = None) -> dict[str, int]:
    """CPU clock ticks (utime + stime) of each thread of a process, summed by thread
    name (Linux ``/proc``; empty elsewhere): Zenoh's pools by their thread names, the
    thread ``main_tid`` as ``main``, and the other threads as ``python`` (Python's
    threads all bear the interpreter's name)."""
    out: dict[str, int] = {}
    for tid, name in thread_names(pid).items():
        try:
            f = Path(f"/proc/{pid}/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # the thread ended
        if tid == main_tid:
            name = "main"
        elif name.split("-")[0] not in ZENOH_POOLS:
            name = "python"
        out[name] = out.get(name, 0) + int(f[11]) + int(f[12])
    return out


def _wrap(owner: Any, attr: str, label: str, acc: dict[str, list[int]]) -> None:
    f = getattr(owner, attr)
    rec = acc.setdefault(label, [0, 0])
    clock = time.thread_time_ns

    @functools.wraps(f)
    def measured(*args: Any, **kwargs: Any) -> Any:
        t0 = clock()
        try:
            return f(*args, **kwargs)
        finally:
            rec[0] += clock() - t0
            rec[1] += 1

    setattr(owner, attr, measured)


def install_from_env() -> bool:
    """Wrap :data:`FUNCTIONS` and write the profile at exit, if :data:`PROFILE_ENV` is
    set; returns whether it was.  Call it once, before the node is made."""
    out_dir = os.environ.get(PROFILE_ENV)
    if not out_dir:
        return False
    acc: dict[str, list[int]] = {}
    for mod_name, path in FUNCTIONS:
        try:
            owner: Any = importlib.import_module(mod_name)
        except ImportError:  # (a module renamed since is left out, as a function is)
            continue
        *parents, attr = path.split(".")
        for p in parents:
            owner = getattr(owner, p, None)
        if owner is not None and callable(getattr(owner, attr, None)):
            _wrap(owner, attr, path, acc)  # (a function renamed since is left out)
    # the window starts at the first step after the start-up (imports, the session, the
    # first estimates of the clock), on the loop's own thread
    start: list[Any] = []
    open_at = time.monotonic() + float(os.environ.get(PROFILE_ENV + "_WARMUP_S", "3"))
    robot = importlib.import_module("swarm.nodes.robot").RobotNode
    main_tid = threading.get_native_id()
    step = robot.step

    @functools.wraps(step)
    def windowed(self: Any, now_ns: int, clock: Any) -> Any:
        if not start and time.monotonic() >= open_at:
            for rec in acc.values():
                rec[0] = rec[1] = 0
            start[:] = [time.thread_time_ns(), thread_ticks(main_tid=main_tid)]
        return step(self, now_ns, clock)

    robot.step = windowed

    def write() -> None:
        if not start:
            return  # it never ran long enough
        doc = {"functions": acc, "main_thread_ns": time.thread_time_ns() - start[0],
               "threads": {k: v - start[1].get(k, 0)
                           for k, v in thread_ticks(main_tid=main_tid).items()},
               "clock_ticks_per_s": _TICK}
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / f"{os.getpid()}.json").write_text(json.dumps(doc))

    atexit.register(write)
    return True
