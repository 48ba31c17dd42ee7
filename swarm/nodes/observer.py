"""The observer node: the paper's tracking system (docs/architecture.md, "The observer").

It keeps the newest state of each live robot (one that holds a liveliness token), and at
its own rate computes each group's abstract state from its live, fresh members (never
from fewer than 3, docs/math.md section 1) and publishes it.

With each abstract state it publishes the group's clearance stress (docs/math.md
section 6, "Clearance"), computed from the same positions, so that the robots' pushes
apart leave the abstract state alone.

It also tells where the silent bodies are.  A robot that lost its token (killed, or
frozen past its lease) stays where it stopped, an obstacle.  A robot that heard it keeps
it as one; a robot that hears only the cells around it and comes near it later never
heard it.  So every :data:`BODIES_PERIOD_S` the observer publishes the last position of
each body (:class:`swarm.nodes.bodies.GoneTracker`).  An observer that starts (or
restarts) after a robot died never heard of it: it asks the robots what bodies they hold,
and again whenever it misses the last state of a body.
"""

from __future__ import annotations

import statistics

import numpy as np

from swarm.core.abstraction import abstract_state, body_coordinates
from swarm.core.clearance import stress_tensor
from swarm.core.trajectory import reach_sigmas
from swarm.nodes.base import Clock, Node, Put, Query, Subscription
from swarm.nodes.bodies import BODY_GRACE_S, GoneTracker
from swarm.wire import abstract_msg, bodies_msg, bodies_request, keys

__all__ = ["ObserverNode", "BODIES_PERIOD_S", "ASK_EVERY_S", "ASK_TIMEOUT_S"]

#: How often the list of bodies is published while there is one.
BODIES_PERIOD_S = 0.5
#: At most this often the robots are asked what bodies they hold.
ASK_EVERY_S = 5.0
ASK_TIMEOUT_S = 1.0


class ObserverNode(Node):
    """Args:
        prefix: key prefix.
        rate_hz: how often it publishes the abstract states.
        noise_m: standard deviation of Gaussian tracking noise on each position.
        seed: seed of the noise.
        stale_s: a robot whose newest state is older than this is left out, if its token
            is gone too (None, the default: only a robot whose token went is left out; a
            live robot is never counted gone, however late its states come).
        start_ns: the time of its first step.
        clearance: (gain 1/s, reach m) of the robots' clearance pushes
            (:func:`swarm.core.params.clearance_reach`); a gain of 0: no stress published.
    """

    def __init__(self, prefix: str = "swarm", rate_hz: float = 20.0, noise_m: float = 0.0,
                 seed: int = 0, stale_s: float | None = None, start_ns: int = 0,
                 clearance: tuple[float, float] = (0.0, 1.0)) -> None:
        super().__init__("observer", 0, prefix)
        self.watches = ("agent",)
        self.period_ns = max(1, round(1e9 / rate_hz))
        self.next_ns = start_ns
        self.noise_m = noise_m
        self.clearance = clearance
        self.rng = np.random.default_rng([seed, 2])
        self.stale_ns = None if stale_s is None else round(stale_s * 1e9)
        self.states: dict[int, tuple[float, float, int, int]] = {}  # id -> (x, y, group, t_ns)
        self.alive: set[int] = set()
        self.tracker = GoneTracker()
        self.seqs: dict[int, int] = {}
        self.published = 0
        self.bodies_seq = 0
        self._lat_in: list[float] = []
        self._next_bodies = start_ns
        self._asked_at: int | None = None
        self._asks = 0
        self._asking = False
        self._qid = 0
        self._hub_since: int | None = None
        self._subs = (Subscription(keys.robot_states(prefix), "robot_state_brief",
                                   on_arrival=True, capacity=1 << 14),)

    def subscriptions(self) -> tuple[Subscription, ...]:
        return self._subs

    def next_step_ns(self) -> int:
        return self.next_ns

    # -- inputs ------------------------------------------------------------------------
    def on_brief(self, f: tuple, recv_ns: int) -> None:
        rid, group, t_ns = f[0], f[1], f[2]
        old = self.states.get(rid)
        if old is None or t_ns > old[3]:
            self.states[rid] = (f[3], f[4], group, t_ns)
        if len(self._lat_in) < 100000:
            self._lat_in.append(max(0.0, (recv_ns - t_ns) * 1e-6))

    def on_alive(self, role: str, ident: str, up: bool, now_ns: int) -> None:
        if role != "agent" or not ident.isdigit():
            return
        rid = int(ident)
        (self.alive.add if up else self.alive.discard)(rid)
        self.tracker.token(rid, up, now_ns * 1e-9)

    def on_link(self, connected: bool, now_ns: int) -> None:
        self.tracker.hub(connected, now_ns * 1e-9)

    def on_replies(self, qid: int, replies: list[dict], now_ns: int) -> None:
        """Merge the bodies the robots hold (the answer to :meth:`_ask`)."""
        self._asking = False
        now = now_ns * 1e-9
        for m in replies:
            for b in m["bodies"]:
                rid, t_ns = b["id"], b["t_ns"]
                old = self.states.get(rid)
                if old is None or old[3] < t_ns:
                    self.states[rid] = (b["x"], b["y"], -1, t_ns)  # no group: never counted
                if rid not in self.alive:
                    # the robots hold it as a body (or its token gone), and we see no token
                    # either, with the hub up for a second: a body now
                    self.tracker.told(rid, now)
                    self._next_bodies = now_ns  # tell the robots at the next step

    # -- the step ----------------------------------------------------------------------
    def abstract_states(self, now_ns: int
                        ) -> dict[int, tuple[np.ndarray, list[int], tuple | None, float]]:
        """Each group's abstract state from its live members (3 or more), their ids,
        the group's clearance stress (None without clearance) and how far out its
        farthest robot is, in standard deviations (:func:`reach_sigmas`)."""
        groups: dict[int, list[tuple[int, float, float]]] = {}
        alive, stale = self.alive, self.stale_ns
        for rid, (x, y, g, t_ns) in self.states.items():
            # only live robots (a token): a spoofed id without a token, a dead robot or one
            # frozen past its lease is left out; a late one is not (on an overloaded
            # machine every state is late: the group would fall apart)
            if g < 0 or rid not in alive or (stale is not None and now_ns - t_ns > stale):
                continue
            groups.setdefault(g, []).append((rid, x, y))
        out = {}
        for g, members in sorted(groups.items()):
            if len(members) < 3:
                continue
            members.sort()
            pts = np.array([(x, y) for _, x, y in members])
            if self.noise_m > 0:
                pts = pts + self.rng.normal(0.0, self.noise_m, pts.shape)
            stress = stress_tensor(pts, *self.clearance) if self.clearance[0] > 0 else None
            x = abstract_state(pts)
            out[g] = (x, [rid for rid, _, _ in members], stress,
                      reach_sigmas(body_coordinates(pts, x), x))
        return out

    def step(self, now_ns: int, clock: Clock) -> list[Put | Query]:
        self.next_ns += self.period_ns
        if self.next_ns < now_ns - self.period_ns:
            self.next_ns = now_ns + self.period_ns  # fell behind: do not burst
        return self.publish(now_ns) + self._bodies(now_ns)

    def publish(self, now_ns: int) -> list[Put]:
        """The abstract state of every group, now (the step's work; the twin's ideal
        observer calls it at every robot tick)."""
        lat = float(statistics.median(self._lat_in)) if self._lat_in else -1.0
        self._lat_in = []
        out: list[Put] = []
        for g, (x, members, stress, reach) in self.abstract_states(now_ns).items():
            self.seqs[g] = self.seqs.get(g, 0) + 1
            extra = {"reach": reach} if stress is None else {"stress": list(stress),
                                                              "reach": reach}
            out.append(Put(keys.abstract(self.prefix, g),
                           abstract_msg(g, self.seqs[g], now_ns, x, members, lat_in_ms=lat,
                                        invalid=self.link.invalid, **extra), "abstract"))
            self.published += 1
        return out

    def _bodies(self, now_ns: int) -> list[Put | Query]:
        """The bodies, if any, every BODIES_PERIOD_S; ask the robots once the hub has been
        up for a second, and again when a body's last state is missing."""
        if now_ns < self._next_bodies:
            return []
        self._next_bodies = now_ns + round(BODIES_PERIOD_S * 1e9)
        now = now_ns * 1e-9
        ids = self.tracker.bodies(now)
        bodies = [(rid, self.states[rid][0], self.states[rid][1], self.states[rid][3])
                  for rid in ids if rid in self.states]
        missing = len(bodies) < len(ids)
        out: list[Put | Query] = []
        # once the hub has been up for a second, and again once every token has had the
        # grace to come back and the robots to be sure of their bodies
        up = self.tracker.hub_up_for(now)
        due = self._asked_at is None or (
            missing and now_ns - self._asked_at >= ASK_EVERY_S * 1e9) or (
            self._asks == 1 and up >= BODY_GRACE_S + 1.0)
        if not self._asking and up >= 1.0 and due:
            self._asks += 1
            self._asked_at = now_ns
            self._asking = True
            self._qid += 1
            out.append(Query(self._qid, keys.robots_bodies(self.prefix),
                             bodies_request(now_ns), "bodies", ASK_TIMEOUT_S))
        if bodies:
            self.bodies_seq += 1
            out.append(Put(keys.bodies(self.prefix), bodies_msg(now_ns, self.bodies_seq, bodies),
                           "bodies"))
        return out
