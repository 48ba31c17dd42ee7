"""``swarm supervisor``: the mission as its own process (docs/architecture.md, "Processes").
A thin shell around :class:`swarm.nodes.supervisor.SupervisorNode`."""

from __future__ import annotations

import threading

from swarm.mission.scenario import Scenario
from swarm.net.host import WallClock, run_node
from swarm.net.zenoh_bus import Bus, stop_on_signals
from swarm.nodes.from_scenario import supervisor_node

__all__ = ["run_supervisor"]


def run_supervisor(sc: Scenario, prefix: str, connect: list[str],
                   expected_robots: int | None = None, start_timeout_s: float = 30.0,
                   stop: threading.Event | None = None,
                   duration_s: float | None = None) -> dict:
    """Run until ``stop`` is set (or SIGINT/SIGTERM) or ``duration_s``; returns counters."""
    stop = stop_on_signals(stop)
    clock = WallClock()
    node = supervisor_node(sc, prefix, clock(), expected_robots, start_timeout_s)
    with Bus(prefix, connect=connect) as bus:
        stats = run_node(node, bus, clock, stop, duration_s=duration_s)
    return {"goals_published": node.seq, "splits": node.mission.splits,
            "merges": node.mission.merges, "invalid": stats["invalid"]}
