"""``swarm observer``: the paper's tracking system as its own process (docs/architecture.md,
"Processes").  A thin shell around :class:`swarm.nodes.observer.ObserverNode`."""

from __future__ import annotations

import logging
import threading

from swarm.net.host import open_clocked, run_node
from swarm.net.security import Identity
from swarm.net.signals import stop_on_signals
from swarm.nodes.observer import ObserverNode

__all__ = ["run_observer"]

_log = logging.getLogger("swarm.observer")


def run_observer(prefix: str, connect: list[str], rate_hz: float = 20.0, noise_m: float = 0.0,
                 seed: int = 0, stale_s: float | None = None,
                 stop: threading.Event | None = None,
                 duration_s: float | None = None, identity: Identity | None = None,
                 overrides: dict | None = None,
                 clearance: tuple[float, float] = (0.0, 1.0)) -> dict:
    """Run until ``stop`` is set (or SIGINT/SIGTERM) or ``duration_s``; returns counters.
    HubRefused (one line) if the hub cannot be reached or refuses the observer.
    ``clearance``: (gain, reach) of the robots' clearance pushes
    (:func:`swarm.nodes.from_scenario.observer_clearance`)."""
    stop = stop_on_signals(stop)
    bus, clock, sync = open_clocked(prefix, connect, identity, overrides)
    try:
        node = ObserverNode(prefix, rate_hz, noise_m, seed, stale_s, start_ns=clock(),
                            clearance=clearance)
        _log.info("observer: connected to %s (prefix %s), %.0f Hz", ", ".join(connect), prefix,
                  rate_hz)
        stats = run_node(node, bus, clock, stop, duration_s=duration_s)
    finally:
        sync.stop()
        bus.close()
    _log.info("observer: stopped after %d abstract states and %d lists of bodies (%d invalid "
              "messages dropped)", node.published, node.bodies_seq, stats["invalid"])
    return {"published": node.published, "bodies_published": node.bodies_seq,
            "invalid": stats["invalid"]}
