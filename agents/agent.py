"""``swarm agent``: one robot as its own OS process (docs/architecture.md, "Processes").

A thin shell: the robot node (:class:`swarm.nodes.robot.RobotNode`, the same object the
twin runs), a Zenoh bus, the swarm's clock, and the loop of :func:`swarm.net.host.run_node`.
"""

from __future__ import annotations

import logging
import threading

from swarm.mission.faults import NetFault
from swarm.net.faults import link_faults_for
from swarm.net.host import WallClock, open_clocked, run_node
from swarm.net.profile import install_from_env
from swarm.net.security import Identity
from swarm.net.signals import stop_on_signals
from swarm.net.zenoh_bus import ONE_THREAD_RUNTIME, use_runtime
from swarm.nodes.robot import RobotConfig, RobotNode

__all__ = ["run_agent"]

_log = logging.getLogger("swarm.agent")


def run_agent(cfg: RobotConfig, connect: list[str], net: NetFault | None = None,
              io_nice: int = 5, stop: threading.Event | None = None,
              duration_s: float | None = None, clock: WallClock | None = None,
              identity: Identity | None = None, overrides: dict | None = None,
              skew_ms: float = 0.0) -> dict:
    """Run one robot until ``stop`` is set (SIGINT/SIGTERM set it too) or ``duration_s``.

    Args:
        cfg: the robot (:func:`swarm.nodes.from_scenario.robot_config`).
        connect: the hub's endpoints.
        net: injected latency, jitter and loss of its outgoing states.
        io_nice: Zenoh's threads run this many nice levels below the control loop.
        clock: a clock of the caller's (tests); by default the swarm's clock, estimated
            against the hub (docs/security.md, "One clock").
        identity: the robot's certificate (a secure swarm).
        overrides: a user's Zenoh settings.
        skew_ms: an injected error of this process's wall clock (``--clock-skew``).

    Returns:
        counters: ``ticks``, ``missed``, ``invalid``, ``lost`` and the final ``pose``.

    Raises:
        HubRefused: the hub cannot be reached or refuses this robot (one line).
    """
    stop = stop_on_signals(stop)
    net = net or NetFault()
    faults = link_faults_for(net, cfg.seed, cfg.rid)
    use_runtime(ONE_THREAD_RUNTIME)
    install_from_env()  # where its CPU goes, for bench/bench_emulator.py --only profile
    bus, synced, sync = open_clocked(cfg.prefix, connect, identity, overrides,
                                     skew_ns=round(skew_ms * 1e6))
    clock = clock or synced
    try:
        node = RobotNode(cfg, start_ns=clock())
        _log.info("robot %d: connected to %s (prefix %s), %.1f Hz, scope %s", cfg.rid,
                  ", ".join(connect), cfg.prefix, 1.0 / cfg.period_s, cfg.scope)
        stats = run_node(node, bus, clock, stop, faults, io_nice, duration_s)
    finally:
        sync.stop()
        bus.close()
    _log.info("robot %d: stopped after %d ticks (%d missed, %d detours, %d invalid messages "
              "dropped)", cfg.rid, node.seq, node.missed, node.deadlock.detours, stats["invalid"])
    return {"ticks": node.seq, "missed": node.missed, "invalid": stats["invalid"],
            "lost": stats["lost"], "detours": node.deadlock.detours, "pose": list(node.pose)}
