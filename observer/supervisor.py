"""``swarm supervisor``: the mission as its own process (docs/architecture.md, "Processes").
A thin shell around :class:`swarm.nodes.supervisor.SupervisorNode`."""

from __future__ import annotations

import logging
import threading

from swarm.mission.scenario import Scenario
from swarm.net.host import open_clocked, run_node
from swarm.net.security import Identity
from swarm.net.signals import stop_on_signals
from swarm.nodes.from_scenario import supervisor_node
from swarm.nodes.supervisor import START_TIMEOUT_S

__all__ = ["run_supervisor"]

_log = logging.getLogger("swarm.supervisor")


def run_supervisor(sc: Scenario, prefix: str, connect: list[str],
                   expected_robots: int | None = None, start_timeout_s: float = START_TIMEOUT_S,
                   stop: threading.Event | None = None,
                   duration_s: float | None = None, identity: Identity | None = None,
                   overrides: dict | None = None) -> dict:
    """Run until ``stop`` is set (or SIGINT/SIGTERM) or ``duration_s``; returns counters.
    HubRefused (one line) if the hub cannot be reached or refuses the supervisor."""
    stop = stop_on_signals(stop)
    bus, clock, sync = open_clocked(prefix, connect, identity, overrides)
    try:
        node = supervisor_node(sc, prefix, clock(), expected_robots, start_timeout_s)
        _log.info("supervisor: connected to %s (prefix %s), waiting for %d robots",
                  ", ".join(connect), prefix, node.expected)
        stats = run_node(node, bus, clock, stop, duration_s=duration_s)
    finally:
        sync.stop()
        bus.close()
    _log.info("supervisor: stopped after %d goals and memberships, %d splits, %d merges (%d "
              "invalid messages dropped)", node.seq, node.mission.splits, node.mission.merges,
              stats["invalid"])
    return {"started": node.started, "goals_published": node.seq,
            "splits": node.mission.splits, "merges": node.mission.merges,
            "invalid": stats["invalid"]}
