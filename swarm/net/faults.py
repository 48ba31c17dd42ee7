"""Injected network faults of one sender: latency, jitter and loss (docs/architecture.md,
"Faults").  One model for both transports: the Zenoh host delays and drops a robot's
outgoing states with it, the in-memory bus of the twin does the same with the same draws.
"""

from __future__ import annotations

import numpy as np

#: What injected latency and loss act on: a robot's states and its estimates.
FAULTED_KINDS = ("robot_state", "estimate")

__all__ = ["FAULTED_KINDS", "LinkFaults"]


def link_faults_for(net, seed: int, rid: int) -> LinkFaults:
    """A robot's outgoing link faults (its :class:`swarm.mission.faults.NetFault`), with its
    own generator drawn from the run's seed and its id: the twin and the robot process
    draw the same losses and delays for the same seed."""
    return LinkFaults(net.latency_ms / 1e3, net.jitter_ms / 1e3, net.loss,
                      np.random.default_rng([seed, rid, 7]))


class LinkFaults:
    """Whether each outgoing message is lost, and how long it is delayed.

    Args:
        latency_s: mean one-way delay added to every message.
        jitter_s: the delay is uniform in latency +- jitter (never negative).
        loss: probability that a message is dropped.
        rng: the sender's own generator (seeded: the twin's runs are reproducible).
    """

    def __init__(self, latency_s: float = 0.0, jitter_s: float = 0.0, loss: float = 0.0,
                 rng: np.random.Generator | None = None) -> None:
        self.latency_s, self.jitter_s, self.loss = latency_s, jitter_s, loss
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.lost = 0

    @property
    def delays(self) -> bool:
        """True when messages are delayed at all."""
        return self.latency_s > 0 or self.jitter_s > 0

    @property
    def active(self) -> bool:
        return self.delays or self.loss > 0

    def delay(self) -> float | None:
        """The delay of the next message in seconds, or None if it is lost (and counted)."""
        if self.loss > 0 and self.rng.random() < self.loss:
            self.lost += 1
            return None
        if not self.delays:
            return 0.0
        d = self.latency_s
        if self.jitter_s > 0:
            d += self.rng.uniform(-self.jitter_s, self.jitter_s)
        return max(0.0, d)
