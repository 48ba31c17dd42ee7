"""The supervisor node: the mission (docs/architecture.md, "The supervisor").

It waits until the expected robots are alive (or a start timeout), announces the start,
then runs :class:`swarm.mission.groups.Mission` on the abstract states it hears (the
observer's; with the consensus estimator, the robots' own estimates, from their neighbour
briefs: :func:`group_of_estimates`): it
publishes each group's goal (periodically, so that late joiners and restarted processes
get it, and at once when it changes), announces memberships, splits a group by a market
auction run as rounds of queries to the robots' bid queryables
(:class:`swarm.mission.auction.AuctionRounds`) or by the stochastic rule, and merges
groups.
"""

from __future__ import annotations

import math

import numpy as np

from swarm.core.abstraction import body_coordinates, wrap_angle
from swarm.core.consensus import abstract_of_moments
from swarm.core.control import lyapunov
from swarm.core.trajectory import reach_sigmas
from swarm.mission.auction import AuctionRounds, stochastic_choice
from swarm.mission.groups import Mission, SplitRequest, StallWatch
from swarm.mission.scenario import Goal, Scenario
from swarm.nodes.base import Clock, Node, Put, Query, Subscription
from swarm.wire import bid_request, event_msg, goal_msg, keys, members_msg, trajectory_msg

__all__ = ["SupervisorNode", "GOAL_PERIOD_S", "WAIT_PERIOD_S", "TRAJECTORY_PERIOD_S",
           "group_of_estimates"]

#: How often the goals are published once the mission runs.
GOAL_PERIOD_S = 0.2
#: The supervisor starts the mission when every expected robot is alive, or after this
#: long anyway (s; ``--start-timeout``).
START_TIMEOUT_S = 60.0
#: A trajectory is sent again this often (a robot that starts late, or lost it, has it
#: within this long; until then it steers by the goals, the reference of the moment).
TRAJECTORY_PERIOD_S = 1.0
#: How often the robots' tokens are counted before the start.
WAIT_PERIOD_S = 0.05
#: With the consensus estimator, a robot's estimate older than this is not counted.
ESTIMATE_STALE_S = 1.0


def group_of_estimates(xs: list[np.ndarray]) -> np.ndarray:
    """What the supervisor takes for a group's abstract state from its robots' estimates
    (consensus mode): the median of each component, theta's about the first estimate mod
    pi (docs/math.md section 0: the ellipse's angle is defined mod pi).

    Args:
        xs: the robots' estimates, each (5,), at least one.

    Returns:
        (5,) abstract state, theta in (-pi/2, pi/2].
    """
    a = np.asarray(xs, dtype=float)
    out = np.median(a, axis=0)
    ref = float(a[0, 2])
    th = ref + float(np.median(wrap_angle(a[:, 2] - ref)))
    th = float(wrap_angle(th))
    out[2] = math.pi / 2 if th <= -math.pi / 2 + 1e-15 else th
    return out


class SupervisorNode(Node):
    """Args:
        sc: the scenario (its goals, plan, split and merge).
        goals0: the first group's goals when they were planned (None: the scenario's).
        expected: robots to wait for before the start (default: the scenario's).
        start_timeout_s: start anyway after this long.
        start_ns: the time of its first step.
    """

    def __init__(self, sc: Scenario, goals0: tuple[Goal, ...] | None = None,
                 expected: int | None = None, start_timeout_s: float = START_TIMEOUT_S,
                 prefix: str = "swarm", start_ns: int = 0) -> None:
        super().__init__("supervisor", 0, prefix)
        self.watches = ("agent",)
        self.sc = sc
        self.mission = Mission(sc, goals0)
        self.expected = sc.robots if expected is None else expected
        self.start_timeout_ns = round(start_timeout_s * 1e9)
        self.wait_from_ns = start_ns
        self.next_ns = start_ns
        self.t0_ns: int | None = None  # the start of the mission
        self.alive: set[str] = set()
        self.latest_x: dict[int, np.ndarray] = {}
        self.seq = 0
        self.auctions = 0
        self._auction: AuctionRounds | None = None
        self._request: SplitRequest | None = None
        self._auction_t0 = 0
        self._round_qid = 0
        self._waiting_qid: int | None = None
        self.consensus = sc.estimator == "consensus"
        # rid -> (group, t_ns, x): each robot's newest usable estimate (consensus mode)
        self.estimates: dict[int, tuple[int, int, np.ndarray]] = {}
        self._subs = (Subscription(keys.robot_states(prefix), "robot_state_brief",
                                   capacity=1024),) if self.consensus else \
            (Subscription(keys.abstracts(prefix), "abstract", capacity=256),)
        self._watch: dict[int, StallWatch] = {}  # group -> is it stuck? (deadlock)
        self._traj_sent: dict[int, tuple[int, int]] = {}  # group -> (version, t_ns) sent
        # group -> how far out its farthest robot is (observer mode: the observer's word;
        # consensus mode: from the robots' positions and their group's state)
        self.reach: dict[int, float] = {}
        self._where: dict[int, tuple[int, int, float, float]] = {}  # rid -> (g, t, x, y)
        self._gains = sc.control.gain_matrix()

    @property
    def started(self) -> bool:
        return self.t0_ns is not None

    def subscriptions(self) -> tuple[Subscription, ...]:
        return self._subs

    def next_step_ns(self) -> int:
        return self.next_ns

    # -- inputs ------------------------------------------------------------------------
    def on_alive(self, role: str, ident: str, up: bool, now_ns: int) -> None:
        if role == "agent":
            (self.alive.add if up else self.alive.discard)(ident)

    def on_message(self, kind: str, key: str, m: dict, recv_ns: int) -> None:
        g = self.mission.groups.get(m["group"])
        if kind == "abstract" and g is not None and not g.retired:
            self.latest_x[m["group"]] = np.asarray(m["x"], dtype=float)
            if "reach" in m:
                self.reach[m["group"]] = m["reach"]

    def on_brief(self, f: tuple, recv_ns: int) -> None:
        """A robot's state as its brief: with an estimator tail, its own estimate of its
        group, ``(z, n)`` turned into x as the robot does."""
        if len(f) < 8 or f[7] is None:
            return
        self._where[f[0]] = (f[1], f[2], f[3], f[4])
        z, _eta, _d, ids, _beats = f[7]
        x = abstract_of_moments(z, len(ids), self.sc.estimator_params.s_min)
        old = self.estimates.get(f[0])
        if x is not None and (old is None or f[2] > old[1]):
            self.estimates[f[0]] = (f[1], f[2], x)

    def _from_estimates(self, now_ns: int) -> None:
        """Each active group's state from its robots' estimates heard within
        ESTIMATE_STALE_S (consensus mode)."""
        by_group: dict[int, list[np.ndarray]] = {}
        stale = now_ns - round(ESTIMATE_STALE_S * 1e9)
        for g, t_ns, x in self.estimates.values():
            if t_ns >= stale:
                by_group.setdefault(g, []).append(x)
        for g in self.mission.active:
            xs = by_group.get(g.gid)
            if xs:
                x = self.latest_x[g.gid] = group_of_estimates(xs)
                pts = [(px, py) for gg, t, px, py in self._where.values()
                       if gg == g.gid and t >= stale]
                if len(pts) >= 3:
                    self.reach[g.gid] = reach_sigmas(body_coordinates(np.array(pts), x), x)

    def on_replies(self, qid: int, replies: list[dict], now_ns: int) -> None:
        if self._auction is None or qid != self._waiting_qid:
            return
        self._waiting_qid = None
        self._auction.replies(replies)
        self.next_ns = now_ns  # the next round at once

    # -- messages ------------------------------------------------------------------------
    def _event(self, now_ns: int, kind: str, text: str, **details) -> Put:
        return Put(keys.event(self.prefix, kind), event_msg(now_ns, kind, text, **details),
                   "event")

    def _goals(self, now_ns: int, gids) -> list[Put]:
        """The goal of each group (a trajectory's reference now, and the trajectory
        itself when it is new or once a TRAJECTORY_PERIOD_S, docs/math.md section 12);
        none for a group whose trajectory waits for its first state."""
        out = []
        for gid in gids:
            g = self.mission.groups[gid]
            if g.retired:
                continue
            timed = g.timed
            if timed is not None and not timed.ready:
                continue
            if timed is not None:
                out += self._trajectory(now_ns, gid, timed)
            self.seq += 1
            out.append(Put(keys.goal(self.prefix, gid), goal_msg(
                gid, self.seq, now_ns, g.seq.current, self.sc.control.gains, g.seq.index,
                self.mission.is_final(gid), invalid=self.link.invalid), "goal"))
        return out

    def _trajectory(self, now_ns: int, gid: int, timed) -> list[Put]:
        sent = self._traj_sent.get(gid)
        if sent is not None and sent[0] == timed.version and \
                now_ns - sent[1] < TRAJECTORY_PERIOD_S * 1e9:
            return []
        self._traj_sent[gid] = (timed.version, now_ns)
        self.seq += 1
        tr = timed.traj
        t0_ns = self.t0_ns + round(timed.t0_s * 1e9)
        return [Put(keys.trajectory(self.prefix, gid), trajectory_msg(
            gid, self.seq, now_ns, t0_ns, tr.t, tr.x, tr.m, self.sc.control.gains,
            timed.lead_s),
            "trajectory")]

    def _members(self, now_ns: int, changes) -> list[Put]:
        out = []
        for gid, mem in changes:
            self.seq += 1
            out.append(Put(keys.members(self.prefix, gid),
                           members_msg(gid, self.seq, now_ns, mem), "members"))
            if not mem:
                self.latest_x.pop(gid, None)
        return out + self._goals(now_ns, [gid for gid, mem in changes if mem])

    # -- the step ----------------------------------------------------------------------
    def step(self, now_ns: int, clock: Clock) -> list[Put | Query]:
        if not self.started:
            if len(self.alive) < self.expected and \
                    now_ns - self.wait_from_ns <= self.start_timeout_ns:
                self.next_ns = now_ns + round(WAIT_PERIOD_S * 1e9)
                return []
            self.t0_ns = now_ns
            self.next_ns = now_ns + round(GOAL_PERIOD_S * 1e9)
            out: list[Put | Query] = [self._event(
                now_ns, "start", f"mission started with {len(self.alive)} of {self.expected} "
                                 "robots alive", robots=len(self.alive))]
            return out + self._members(now_ns, [(g.gid, g.members)
                                                for g in self.mission.active])
        if self._auction is not None:
            return self._auction_step(now_ns, clock)
        self.next_ns += round(GOAL_PERIOD_S * 1e9)
        if self.next_ns <= now_ns:
            self.next_ns = now_ns + round(GOAL_PERIOD_S * 1e9)
        out = []
        t_s = (now_ns - self.t0_ns) * 1e-9
        if self.consensus:
            self._from_estimates(now_ns)
        changed, mchanges, request = self.mission.update(t_s, dict(self.latest_x),
                                                         dict(self.reach))
        out += self._stalls(now_ns, t_s, set(changed) | {gid for gid, _ in mchanges})
        if mchanges:
            out.append(self._event(now_ns, "merge", "groups merged", groups=len(mchanges) - 1))
            out += self._members(now_ns, mchanges)
        if request is not None:
            self.auctions += 1
            if request.rule == "auction":
                self._request = request
                self._auction_t0 = now_ns
                self._auction = AuctionRounds(self.auctions, request.gid, request.members,
                                              request.capacities, request.centres,
                                              request.eps)
                return out + self._auction_step(now_ns, clock)
            out += self._stochastic_split(now_ns, request)
        return out + self._goals(now_ns, [g.gid for g in self.mission.active])

    def _stalls(self, now_ns: int, t_s: float, changed: set[int]) -> list[Put]:
        """A "stall" event when a group's L stops falling short of its goal, "stall-end"
        when it falls again (docs/math.md section 5, "Deadlock")."""
        sc = self.sc
        out = []
        for g in self.mission.active:
            x = self.latest_x.get(g.gid)
            w = self._watch.get(g.gid)
            if w is None:
                w = self._watch[g.gid] = StallWatch(sc.stall_window_s, sc.stall_fraction)
            if g.gid in changed or (g.timed is not None and not g.seq.final):
                w.reset()  # (a trajectory under way: its L tracks, it need not fall)
            if x is None or (g.timed is not None and not g.seq.final):
                continue
            big_l = lyapunov(x, g.seq.current, self._gains)
            if w.update(t_s, big_l, g.seq.reached(x)):
                if w.stalled:
                    out.append(self._event(
                        now_ns, "stall", f"group {g.gid} stalled: L = {big_l:.3g} has not "
                        f"fallen {sc.stall_fraction:.0%} in {sc.stall_window_s:g} s",
                        group=g.gid, L=round(big_l, 6)))
                else:
                    out.append(self._event(now_ns, "stall-end", f"group {g.gid} moves "
                                           f"again: L = {big_l:.3g}", group=g.gid,
                                           L=round(big_l, 6)))
        for gid in [gid for gid in self._watch if self.mission.groups[gid].retired]:
            w = self._watch.pop(gid)
            if w.stalled:
                out.append(self._event(now_ns, "stall-end", f"group {gid} retired",
                                       group=gid))
        return out

    def _stochastic_split(self, now_ns: int, request: SplitRequest) -> list[Put]:
        """Each robot draws its subgroup (the event tells them the odds); the supervisor
        makes the same draws to know the members."""
        probs = request.capacities / request.capacities.sum()
        new_ids = [max(self.mission.groups) + 1 + k for k in range(len(probs))]
        out = [self._event(now_ns, "split-rule", "stochastic split: each robot draws its "
                           "subgroup", group=request.gid, probs=probs.tolist(),
                           new_groups=new_ids, members=list(request.members))]
        choice = {r: stochastic_choice(probs, self.sc.seed, r) for r in request.members}
        parts = [[r for r in request.members if choice[r] == k] for k in range(len(probs))]
        out.append(self._event(now_ns, "split", f"group {request.gid} split by stochastic "
                               f"into {[len(p) for p in parts]}", rule="stochastic",
                               rounds=0, messages=1, time_s=0.0))
        return out + self._members(now_ns, self.mission.apply_split(request, parts))

    def _auction_step(self, now_ns: int, clock: Clock) -> list[Put | Query]:
        """The next round of the auction, or its end: the split."""
        auction, request = self._auction, self._request
        assert auction is not None and request is not None
        if self._waiting_qid is not None:  # a round is out: wait for its replies
            self.next_ns = now_ns + round(GOAL_PERIOD_S * 1e9)
            return self._goals(now_ns, [g.gid for g in self.mission.active])
        if not auction.finished:
            self._round_qid += 1
            self._waiting_qid = self._round_qid
            self.next_ns = now_ns + round(self.sc.split.round_timeout_s * 2e9)
            return [Query(self._round_qid, keys.robot_bids(self.prefix),
                          auction.request(bid_request), "bid_reply",
                          self.sc.split.round_timeout_s)]
        parts, stats = auction.result()
        self._auction = self._request = None
        stats["time_s"] = round(max(0, clock() - self._auction_t0) * 1e-9, 4)
        self.next_ns = now_ns + round(GOAL_PERIOD_S * 1e9)
        out = [self._event(now_ns, "split", f"group {request.gid} split by auction into "
                           f"{[len(p) for p in parts]}", rule="auction", group=request.gid,
                           **stats)]
        return out + self._members(now_ns, self.mission.apply_split(request, parts))
