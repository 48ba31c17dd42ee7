"""The supervisor process: the mission (DESIGN.md section 2).

Waits until the expected robots are alive (or a start timeout), announces the
start, then publishes each group's goal: periodically, so that late joiners and
restarted processes get it, and at once when it changes (a goal list is
followed with :class:`swarm.mission.GoalSequencer`, the twin's logic).
"""

from __future__ import annotations

import signal
import threading
import time

import numpy as np

from swarm.bus import Bus
from swarm.mission import GoalSequencer
from swarm.scenario import Scenario
from swarm.wire import SCHEMA_VERSION, keys

__all__ = ["run_supervisor"]

GOAL_PERIOD_S = 0.2


def run_supervisor(
    sc: Scenario,
    prefix: str,
    connect: list[str],
    expected_robots: int | None = None,
    start_timeout_s: float = 30.0,
    stop: threading.Event | None = None,
) -> dict:
    """Run until ``stop`` is set (or SIGINT/SIGTERM); returns counters."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    expected = sc.robots if expected_robots is None else expected_robots
    alive: set[str] = set()
    lock = threading.Lock()
    latest_x: dict[int, list[float]] = {}
    mission = GoalSequencer(sc.goals, sc.tolerance)
    seq = 0

    def on_alive(ident: str, up: bool) -> None:
        with lock:
            (alive.add if up else alive.discard)(ident)

    def on_abstract(key: str, m: dict, recv_ns: int) -> None:
        latest_x[m["group"]] = m["x"]

    with Bus(prefix, connect=connect) as bus:
        bus.watch_alive("agent", on_alive)
        bus.subscribe(f"{prefix}/group/*/abstract", on_abstract, "abstract")
        bus.declare_alive("supervisor", 0)
        t_wait = time.monotonic()
        while not stop.is_set():
            with lock:
                n_alive = len(alive)
            if n_alive >= expected or time.monotonic() - t_wait > start_timeout_s:
                break
            stop.wait(0.05)
        t0 = time.monotonic()
        bus.put(keys.event(prefix, "start"), {
            "schema": SCHEMA_VERSION, "t_ns": time.time_ns(), "kind": "start",
            "text": f"mission started with {n_alive} of {expected} robots alive",
            "robots": n_alive})

        def publish_goal() -> None:
            nonlocal seq
            seq += 1
            bus.put(keys.goal(prefix, 0), {
                "schema": SCHEMA_VERSION, "group": 0, "seq": seq, "t_ns": time.time_ns(),
                "x": [float(v) for v in mission.current], "gains": list(sc.control.gains),
                "index": mission.index, "final": mission.final, "invalid": bus.invalid.total})

        publish_goal()
        next_pub = time.monotonic() + GOAL_PERIOD_S
        while not stop.wait(max(0.0, next_pub - time.monotonic())):
            next_pub += GOAL_PERIOD_S
            x = latest_x.get(0)
            mission.update(time.monotonic() - t0, None if x is None else np.asarray(x))
            publish_goal()
        return {"goals_published": seq, "invalid": bus.invalid.total}
