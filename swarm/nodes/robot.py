"""The robot node: one differential-drive robot, its body, its view of the others and its
control loop (docs/architecture.md, "The robot node").

It owns its emulated body (a unicycle integrated exactly between ticks, docs/math.md
section 8) and its clock (its own period and phase).  What it hears between two ticks
(neighbour states as their briefs, the abstract state and goal of its group, memberships,
events, the observer's list of bodies, liveliness) is handed to it before its tick; the
tick calls :func:`swarm.core.tick.control_tick`, the one control law, and returns its
state message.  It answers two queries: a round of a split auction (its bid) and the
bodies it holds.

The same object runs in a robot process (``swarm agent``) and in the lockstep twin.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from swarm.core.consensus import EstimatorParams, Frame, frame_of
from swarm.core.control import lyapunov
from swarm.core.drive import body_state_after, reference_point_of, unicycle_step
from swarm.core.params import ControlParams, RobotParams, drive_limit_s
from swarm.core.qp import SafetyQP
from swarm.core.tick import Neighbours, TickResult, control_tick, segment_distances, stop_tick
from swarm.core.trajectory import Trajectory
from swarm.mission.auction import bid, slot_values, split_benefit, stochastic_choice
from swarm.nodes.base import AliveQuery, Clock, Node, Put, Subscription
from swarm.nodes.bodies import GoneTracker
from swarm.nodes.deadlock import ESCAPE_MARGIN_M, Deadlock
from swarm.nodes.estimate import GroupEstimate
from swarm.nodes.table import NeighbourTable
from swarm.wire import bid_reply, bodies_msg, estimate_msg, event_msg, keys, robot_state_msg

__all__ = ["RobotConfig", "RobotNode", "cell_of", "block_of", "GOAL_WATCHDOG_S"]

#: A goal older than max(watchdog_s, this) stops the robot: the supervisor publishes its
#: goals five times a second, so this many seconds of silence mean it is gone.
GOAL_WATCHDOG_S = 2.0
_RENEW_BODIES_NS = 500_000_000  # how often rows whose token went are checked for bodies
#: With cells, a neighbour silent this long is asked about (does it hold its token?):
#: four periods of the slowest robots (8 Hz) ...
ASK_SILENT_S = 0.5
#: ... (silences are looked for this often) ...
_ASK_EVERY_NS = 100_000_000
#: ... and each neighbour at most once in this long: on an overloaded machine robots fall
#: silent now and then, and must not answer with a storm of queries.
ASK_AGAIN_S = 1.0
#: A robot silent this long is kept when this robot moves to other cells (it may be
#: frozen there, and will never say so) ...
KEEP_SILENT_S = 0.5
#: ... until it has been silent this long with its token up: then it lives, elsewhere
#: (a frozen robot loses its token when its lease of 2 s runs out).
FORGET_SILENT_S = 4.0
#: A robot that has heard no goal at all this long after its start (a launch still
#: starting its other robots) ticks only every IDLE_PERIOD_S: a hundred robots waiting at
#: full rate starve the imports of those still starting.  Its state still goes out, its
#: token stands.
IDLE_AFTER_S = 1.0
IDLE_PERIOD_S = 0.25
#: A robot's next tick comes at least this many periods of the swarm's fastest robot
#: after it sent its state: so that every state's velocity is driven for at least that
#: long, which bounds the error of dead reckoning it (docs/math.md section 6, "Under any
#: load").  On time, a robot's next tick is a whole period away: this only holds back a
#: tick after a late one, on an overloaded machine.
MIN_GAP_PERIODS = 0.95
#: A robot that moves to another cell says so in the old one with this many states (the
#: one of the move and the next ones): each could be lost.
LEAVE_REPEATS = 3


@dataclass
class RobotConfig:
    """Everything a robot node is made of (see :func:`swarm.nodes.from_scenario.robot_config`)."""

    rid: int
    pose: tuple[float, float, float]  # axle x, y, heading psi at the start
    period_s: float
    phase: float  # fraction of a period in [0, 1) before the first tick
    robot: RobotParams = field(default_factory=RobotParams)
    control: ControlParams = field(default_factory=ControlParams)
    group: int = 0
    prefix: str = "swarm"
    walls: np.ndarray | None = None  # (E, 4) obstacle edges: safety rows of their own
    scope: str = "cells"  # "cells": the 3 x 3 cells around; "all": every robot's state
    cell_m: float = 1.0  # cell size (>= the activation reach, about 0.85 m)
    latency_probe: bool = False  # stamp the abstract state on arrival, to time it
    seed: int = 0
    #: "observer": steer by the observer's abstract state; "consensus": by the robot's
    #: own estimate (docs/consensus.md), never reading the observer's
    estimator: str = "observer"
    estimator_params: EstimatorParams = field(default_factory=EstimatorParams)


def cell_of(p, cell_m: float) -> tuple[int, int]:
    """Integer cell of a point for spatially scoped subscriptions."""
    return int(math.floor(p[0] / cell_m)), int(math.floor(p[1] / cell_m))


def block_of(cell: tuple[int, int]) -> frozenset[tuple[int, int]]:
    """The 3 x 3 cells around a cell: a robot anywhere in the centre cell sees at least
    one cell size in every direction."""
    return frozenset((cell[0] + i, cell[1] + j) for i in (-1, 0, 1) for j in (-1, 0, 1))


class RobotNode(Node):
    """One robot (see the module's docstring).

    Args:
        cfg: the robot's configuration.
        start_ns: the time its clock starts; the first tick comes ``phase`` periods later.
    """

    def __init__(self, cfg: RobotConfig, start_ns: int = 0) -> None:
        super().__init__("agent", cfg.rid, cfg.prefix)
        # liveliness scoped as the states are: with cells, a robot asks about the
        # neighbours it holds that fell silent (AliveQuery), instead of hearing every
        # robot's token (N^2 deliveries at start)
        self.watches = ("agent",) if cfg.scope == "all" else ()
        self._ask_at = start_ns
        self._ask: tuple[str, ...] = ()
        self._asked: dict[str, int] = {}  # id -> when it may be asked about again
        self.cfg = cfg
        self.period_ns = max(1, round(cfg.period_s * 1e9))
        # the drive watchdog: the body drives a command this long at most, then stops
        self.drive_ns = max(1, round(drive_limit_s(cfg.control, cfg.period_s) * 1e9))
        self.cut = 0  # ticks that came after the watchdog had stopped the wheels
        self._start_ns = start_ns
        self.idle = False  # waiting for a goal, at IDLE_PERIOD_S
        # the least time from a state sent to the next tick: half the dead-reckoning horizon
        self.min_gap_ns = min(self.period_ns,
                              round(cfg.control.max_extrapolation_s * 0.5e9))
        self.next_ns = start_ns + round(cfg.phase * self.period_ns)
        self.qp = SafetyQP(cfg.control.max_neighbours)
        self.pose = tuple(float(v) for v in cfg.pose)  # (x, y, psi) of the axle
        self.cmd = (0.0, 0.0)  # (v, omega) driven since the last tick
        self.last_ns: int | None = None
        self.seq = 0
        self.missed = 0
        self.group = cfg.group
        self._member_t = -1  # t_ns of the membership we follow
        self.table = NeighbourTable(cfg.rid)
        # g -> (x, n, t_ns, clearance stress or None): the observer's abstract states
        self.abstract: dict[int, tuple[np.ndarray, int, int, list | None]] = {}
        self.goal: dict[int, tuple[np.ndarray, np.ndarray, int]] = {}  # g -> (x, K, t_ns)
        # g -> (t0_ns, Trajectory, t_ns of its newest message): a group's timed reference
        # (docs/math.md section 12)
        self.traj: dict[int, tuple[int, Trajectory, int]] = {}
        self._frames: dict[int, Frame | None] = {}  # t_ns -> the reference's frame
        self._frames_of: Trajectory | None = None
        self.bodies_told: list[tuple[int, float, float, int]] = []  # the observer's list
        self.gone = GoneTracker()
        self._bodies_at = start_ns
        self._last_seen_ns = start_ns  # the latest time this node was told
        self.own_p = reference_point_of(self.pose, cfg.robot.offset_m)
        self.last_tick: TickResult | None = None
        self.consensus = cfg.estimator == "consensus"
        self.est = GroupEstimate(cfg.rid, cfg.estimator_params, self.own_p, start_ns) \
            if self.consensus else None
        self._first_goal_ns: dict[int, int] = {}  # g -> t_ns of the first goal heard
        # estimate messages between the control ticks ([estimator] rate_hz)
        rate = cfg.estimator_params.rate_hz
        self._est_period_ns = round(1e9 / rate) if self.consensus and rate > 0 else 0
        self.next_est_ns = self.next_ns
        # estimate messages in cells of the estimator's own ([estimator] cell_m), heard
        # from the 3 x 3 of them around this robot (docs/consensus.md section 8)
        est_cell = cfg.estimator_params.cell_m
        self._est_area = bool(self._est_period_ns) and cfg.scope == "cells" and \
            est_cell > 0 and est_cell != cfg.cell_m
        self._area: tuple[int, int] | None = None
        self._area_block: set[tuple[int, int]] = set()
        # the estimator's cell rule
        self._est_cell_m = None if cfg.scope != "cells" else \
            est_cell if self._est_area else cfg.cell_m
        # deadlock (docs/math.md section 5, "Deadlock"): stuck spells, detours, escapes
        self.deadlock = Deadlock(cfg.rid, cfg.control, cfg.robot)
        self._events: list[dict] = []  # this robot's own events, sent with its next state
        self._cut_off = False  # consensus: cut off from its group, heading for its goal
        self._lat_abstract: list[float] = []
        self._lat_neighbour: list[float] = []
        self._drain_ns = start_ns
        self._block: frozenset[tuple[int, int]] = frozenset()
        self._cell: tuple[int, int] | None = None
        self._left_keys: list[tuple[str, int]] = []  # (old cell's key, states still to say)
        self._subs: tuple[Subscription, ...] = ()
        self._subs_version = 0
        p = cfg.prefix
        # goals, memberships and abstract states in one ring (each subscription costs a
        # drain every tick); a latency probe stamps the abstract state on arrival instead
        if self.consensus:  # never the observer's abstract states
            group_subs: tuple[Subscription, ...] = (
                Subscription(keys.goals(p), "goal", capacity=64),
                Subscription(keys.trajectories(p), "trajectory", capacity=8),
                Subscription(keys.all_members(p), "members", capacity=64))
        elif cfg.latency_probe:
            group_subs = (
                Subscription(keys.goals(p), "goal", capacity=64),
                Subscription(keys.trajectories(p), "trajectory", capacity=8),
                Subscription(keys.all_members(p), "members", capacity=64),
                Subscription(keys.abstracts(p), "abstract_brief", on_arrival=True,
                             capacity=16))
        else:
            group_subs = (Subscription(keys.groups(p), None, capacity=128),)
        self._mission_subs = group_subs + (
            Subscription(keys.events(p), "event", capacity=256),
            Subscription(keys.bodies(p), "bodies", capacity=4),
        )
        self._queryables = {keys.robot_bid(p, cfg.rid): "bid_request",
                            keys.robot_bodies(p, cfg.rid): "bodies_request"}
        if cfg.scope == "cells":
            self._rescope(self.own_p)
        elif self._est_period_ns:
            self._set_subs((Subscription(keys.robot_states(p), "robot_state_brief"),
                            Subscription(keys.robot_estimates(p), "robot_state_brief")))
        else:
            self._set_subs((Subscription(keys.robot_states(p), "robot_state_brief"),))
        self.state_key = keys.robot_state(p, cfg.rid, self._cell)

    # -- what it listens to ----------------------------------------------------------
    def subscriptions(self) -> tuple[Subscription, ...]:
        return self._subs

    @property
    def subs_version(self) -> int:
        return self._subs_version

    def queryables(self) -> dict[str, str]:
        return self._queryables

    def _set_subs(self, states: tuple[Subscription, ...]) -> None:
        self._subs = states + self._mission_subs
        self._subs_version += 1

    def _inside(self, p) -> bool:
        return not self._block or cell_of(p, self.cfg.cell_m) in self._block

    def _rescope(self, q) -> None:
        """Listen to the 3 x 3 cells around P (the transport subscribes to the new cells
        before it lets the old ones go, and hands over what they still hold)."""
        c = cell_of(q, self.cfg.cell_m)
        self._cell = c
        self._block = block_of(c)
        p = self.cfg.prefix
        # (with estimate messages in the same cells: one subscription a cell for both)
        cell_key = keys.cell_updates if self._est_period_ns and not self._est_area \
            else keys.cell_states
        subs = tuple(Subscription(cell_key(p, cc), "robot_state_brief")
                     for cc in sorted(self._block))
        if self._est_area:
            self._area = cell_of(q, self._est_cell_m)
            self._area_block = block_of(self._area)
            subs += tuple(Subscription(keys.area_estimates(p, a), "robot_state_brief")
                          for a in sorted(self._area_block))
        self._set_subs(subs)
        self._prune(self._last_seen_ns)
        self._apply_bodies()

    def _prune(self, now_ns: int) -> None:
        token_up = lambda rid: not self.gone.gone(rid)  # noqa: E731
        self.table.prune_outside(self._inside, now_ns, round(KEEP_SILENT_S * 1e9), token_up,
                                 round(FORGET_SILENT_S * 1e9))
        self.table.forget_ghosts(now_ns, round(FORGET_SILENT_S * 1e9),
                                 round(ASK_SILENT_S * 1e9), token_up)

    def _apply_bodies(self) -> None:
        """Keep the silent bodies in our cells as obstacles (on each list, and after each
        move to other cells: a robot that never heard a body learns of it here)."""
        for rid, x, y, t_ns in self.bodies_told:
            if self._inside((x, y)):
                self.table.set_body(rid, x, y, t_ns)

    # -- inputs ------------------------------------------------------------------------
    def on_brief(self, f: tuple, recv_ns: int) -> None:
        rid, t_ns = f[0], f[2]
        if self._block and cell_of(f[3:5], self.cfg.cell_m) not in self._block:
            self.table.remove(rid, t_ns)  # it left our cells (its last state says where to)
            if self.est is None:
                return
            if self._area_block and len(f) > 7 and f[7] is not None and \
                    cell_of(f[3:5], self._est_cell_m) in self._area_block:
                self.est.hear(rid, f[1], t_ns, f[3], f[4], f[5], f[6], f[7])
            else:
                self.est.forget(rid)
            return
        self.table.update_fields(f)
        if not self.watches and self.gone.gone(rid):
            self.gone.token(rid, True, recv_ns * 1e-9)  # it speaks: its token is back
        if self.est is not None and len(f) > 7 and f[7] is not None:
            self.est.hear(rid, f[1], t_ns, f[3], f[4], f[5], f[6], f[7])
        if rid != self.cfg.rid and len(self._lat_neighbour) < 10000:
            self._lat_neighbour.append(max(0.0, (recv_ns - t_ns) * 1e-6))

    def on_message(self, kind: str, key: str, m: dict, recv_ns: int) -> None:
        if kind == "abstract_brief" or kind == "abstract":
            if self.consensus:
                return  # (a ring of {prefix}/group/** would hold them: not read)
            g = m["group"]
            old = self.abstract.get(g)
            if old is None or m["t_ns"] > old[2]:
                self.abstract[g] = (np.asarray(m["x"], dtype=float), m["n"], m["t_ns"],
                                    m.get("stress"))
            if self.cfg.latency_probe and len(self._lat_abstract) < 10000:
                self._lat_abstract.append(max(0.0, (recv_ns - m["t_ns"]) * 1e-6))
        elif kind == "goal":
            g = m["group"]
            old = self.goal.get(g)
            if old is None or m["t_ns"] >= old[2]:
                self.goal[g] = (np.asarray(m["x"], dtype=float),
                                np.diag(np.asarray(m["gains"], dtype=float)), m["t_ns"])
            self._first_goal_ns.setdefault(g, m["t_ns"])
        elif kind == "trajectory":
            g = m["group"]
            old_t = self.traj.get(g)
            # the newest by the swarm's clock (a restarted supervisor counts seq from 0)
            if old_t is None or m["t_ns"] > old_t[2]:
                same = old_t is not None and old_t[0] == m["t0_ns"]
                self.traj[g] = (m["t0_ns"], old_t[1] if same else Trajectory.of_message(m),
                                m["t_ns"])
        elif kind == "members":
            if self.cfg.rid in m["members"] and m["t_ns"] >= self._member_t:
                self._join(m["group"], m["t_ns"])
        elif kind == "event":
            self._on_event(m)
        elif kind == "bodies":
            self.bodies_told = [(b["id"], b["x"], b["y"], b["t_ns"]) for b in m["bodies"]]
            self._apply_bodies()

    def _on_event(self, m: dict) -> None:
        """The stochastic split rule: the robot draws its own subgroup, no reply."""
        if m["kind"] != "split-rule" or m.get("group") != self.group:
            return
        mem, probs, new = m.get("members"), m.get("probs"), m.get("new_groups")
        if mem is None or self.cfg.rid not in mem or probs is None or new is None or \
                len(probs) != len(new) or not probs:
            return
        self._join(new[stochastic_choice(np.asarray(probs, dtype=float), self.cfg.seed,
                                         self.cfg.rid)], m["t_ns"])

    def _join(self, group: int, t_ns: int) -> None:
        """Follow a membership told at ``t_ns``.  With the consensus estimator, a new group
        starts its estimate again from the robot's own moments (docs/consensus.md section
        5), and the group's robots hold still for the warm-up from ``t_ns`` (a time all of
        them share: the sender's)."""
        if self.est is not None and group != self.group:
            self.est.reset(self.own_p, self._last_seen_ns)
        self.group = group
        self._member_t = t_ns

    def on_alive(self, role: str, ident: str, up: bool, now_ns: int) -> None:
        if role != "agent" or not ident.isdigit():
            return
        rid = int(ident)
        self.gone.token(rid, up, now_ns * 1e-9)
        (self.table.mark_alive if up else self.table.mark_dead)(rid)

    def on_link(self, connected: bool, now_ns: int) -> None:
        self.gone.hub(connected, now_ns * 1e-9)

    def on_query(self, key: str, req: dict, now_ns: int) -> dict | None:
        if key.endswith("/bid"):
            return self.bid(req)
        return bodies_msg(now_ns, 0, self.table.bodies(gone_too=True))

    def bid(self, req: dict) -> dict | None:
        """One auction round (docs/architecture.md, "Splits"): bid for the best slot, or
        hold (an answer, so that the supervisor knows this robot is here)."""
        rid = self.cfg.rid
        if rid not in req["members"]:
            return None
        if rid not in req["unassigned"]:
            return bid_reply(rid, req["auction"], req["round"], -1, 0.0)
        c = req["centres"]
        centres = np.asarray(c, dtype=float).reshape(-1, 2)
        benefit = split_benefit(np.array([self.own_p]), centres)[0]
        slot, price = bid(slot_values(benefit, np.asarray(req["slot_group"], dtype=np.int64)),
                          np.asarray(req["prices"], dtype=float), req["eps"])
        return bid_reply(rid, req["auction"], req["round"], int(slot), float(price))

    # -- the tick ----------------------------------------------------------------------
    def next_step_ns(self) -> int:
        if self._est_period_ns and self.next_est_ns < self.next_ns:
            return self.next_est_ns
        return self.next_ns

    def _estimate_only(self, now_ns: int) -> list[Put]:
        """An estimator step between two control ticks, and its estimate message
        (consensus mode at [estimator] rate_hz; docs/consensus.md section 2)."""
        self.next_est_ns = max(self.next_est_ns + self._est_period_ns, now_ns + 1)
        self._last_seen_ns = now_ns
        cfg = self.cfg
        since_s = 0.0 if self.last_ns is None else self._driven_s(now_ns)
        _, q, u = body_state_after(self.pose, self.cmd[0], self.cmd[1], cfg.robot.offset_m,
                                   since_s)
        est = self.est
        est.step(now_ns, q, self.group, self._est_cell_m, self._frame_fn())
        if self._est_area:
            key = keys.robot_estimate_area(cfg.prefix, cfg.rid, cell_of(q, self._est_cell_m))
        else:
            key = keys.robot_estimate(cfg.prefix, cfg.rid, None if self._est_cell_m is None
                                      else cell_of(q, self._est_cell_m))
        return [Put(key, estimate_msg(cfg.rid, est.beats, now_ns, self.group, q, u,
                                      est.wire()), "estimate", brief=True)]

    def _frame_fn(self) -> Callable[[int], Frame | None] | None:
        """The frame of the group's reference at a time, on the swarm's clock
        (docs/consensus.md section 8); None while the group has no trajectory, or with
        ``[estimator] moving_frame = false``.  Frames are kept by time: an estimator step
        asks for those of its neighbours' send times, which recur."""
        tr = self.traj.get(self.group)
        if tr is None or not self.cfg.estimator_params.moving_frame:
            return None
        t0_ns, traj, _ = tr
        if self._frames_of is not traj:
            self._frames_of, self._frames = traj, {}
        cache = self._frames

        def frame(t_ns: int) -> Frame | None:
            f = cache.get(t_ns)
            if f is None:
                if len(cache) >= 256:
                    cache.clear()
                f = cache[t_ns] = frame_of(traj.at((t_ns - t0_ns) * 1e-9)[0])
            return f
        return frame

    def _driven_s(self, t_ns: int) -> float:
        """How long the body has driven its command at ``t_ns`` (>= the last tick): the
        time since the tick, up to the drive watchdog's limit (then its wheels stopped)."""
        return min(t_ns - self.last_ns, self.drive_ns) * 1e-9

    def position_at(self, t_ns: int) -> tuple[float, float]:
        """P at ``t_ns`` (>= the last tick) under the command being driven."""
        if self.last_ns is None:
            return reference_point_of(self.pose, self.cfg.robot.offset_m)
        x, y, psi = unicycle_step(*self.pose, self.cmd[0], self.cmd[1], self._driven_s(t_ns))
        off = self.cfg.robot.offset_m
        return x + off * math.cos(psi), y + off * math.sin(psi)

    def pose_at(self, t_ns: int) -> tuple[float, float, float]:
        """The axle pose at ``t_ns`` (>= the last tick)."""
        if self.last_ns is None:
            return self.pose
        return unicycle_step(*self.pose, self.cmd[0], self.cmd[1], self._driven_s(t_ns))

    def _near_obstacle(self, nb: Neighbours) -> bool:
        """A body (a dead or silent robot) or a wall within epsilon (and the escape's
        margin: the barrier holds a robot at epsilon from a body) of this robot's P."""
        q, robot = self.own_p, self.cfg.robot
        if q is None:
            return False
        eps = robot.epsilon + ESCAPE_MARGIN_M
        qx, qy = float(q[0]), float(q[1])
        for (px, py), still in zip(nb.positions, nb.static, strict=True):
            if still and math.hypot(px - qx, py - qy) <= eps:
                return True
        walls = self.cfg.walls
        if walls is not None and len(walls):
            dist, _ = segment_distances(np.array([qx, qy]), walls)
            return bool(dist.min() <= eps)
        return False

    def step(self, now_ns: int, clock: Clock) -> list[Put | AliveQuery]:
        if self._est_period_ns and now_ns < self.next_ns:
            return self._estimate_only(now_ns)
        dt_actual = self._advance(now_ns)
        cfg, control, robot = self.cfg, self.cfg.control, self.cfg.robot
        gl = self.goal.get(self.group)
        ab, age_abs, seek, why = self._group_view(now_ns, gl)
        nb = self.table.snapshot(now_ns)
        if why is None and self._deaf(now_ns):
            why = "watchdog"  # nothing fresh from the robots around: no driving on old news
        if why is not None:
            res = stop_tick(why)
        else:
            prev = self.last_tick
            wish = prev.u_star if prev is not None else (0.0, 0.0)
            steer = self.deadlock.steer(now_ns, self.own_p, wish, nb)
            # the rows cover the longest the command may run: the drive watchdog's limit,
            # however late the next tick comes (docs/math.md section 6, "Under any load")
            goal, rate = self._reference(now_ns, gl)
            res = control_tick(self.pose, ab[0], ab[1], goal, gl[1], nb, robot, control,
                               self.qp, self.period_ns * 1e-9, cfg.walls,
                               steer, self.group, ab[3], seek, rate)

        # the group's L, for the stuck rule (None: detour at once, next to a body or a wall)
        def big_l() -> float | None:  # asked only of a robot that is slow
            return None if self._near_obstacle(nb) else lyapunov(ab[0], gl[0], gl[1])

        self._events += self.deadlock.update(res, now_ns, dt_actual, self.own_p,
                                             res.u_star, nb, big_l)
        if self.est is not None:
            self.est.own_stress = res.own_stress
        self.last_tick = res
        self.cmd = (res.v, res.omega)
        self.seq += 1
        self.idle = gl is None and not self._first_goal_ns and \
            now_ns - self._start_ns >= IDLE_AFTER_S * 1e9
        out = self._publish(now_ns, clock, res, dt_actual, age_abs)
        if self.idle:
            self.next_ns = max(self.next_ns, now_ns + round(IDLE_PERIOD_S * 1e9))
        return out

    def _reference(self, now_ns: int, gl) -> tuple[np.ndarray, np.ndarray | None]:
        """The goal of this tick and its velocity: the group's trajectory x_d, xdot_d at
        this tick's time on the swarm's clock, while it runs (docs/math.md section 12);
        else the goal message's set point (a trajectory not heard yet: the reference of the
        moment the supervisor sent, five times a second)."""
        tr = self.traj.get(self.group)
        if tr is None:
            return gl[0], None
        t0_ns, traj, _ = tr
        t_s = (now_ns - t0_ns) * 1e-9
        if t_s >= traj.end:
            return gl[0], None
        return traj.at(t_s)

    def _advance(self, now_ns: int) -> float:
        """The clock and the body to the tick; returns the time since the last tick."""
        period = self.period_ns
        late = now_ns - self.next_ns
        if late > period:  # skip ticks we are too late for (a late tick is worse)
            skipped = late // period
            self.missed += skipped
            self.next_ns += skipped * period
        self.next_ns += period
        if self._est_period_ns:  # the next estimate a step after this tick's
            self.next_est_ns = now_ns + self._est_period_ns
        dt_actual = 0.0
        if self.last_ns is not None:
            dt_actual = (now_ns - self.last_ns) * 1e-9
            if now_ns - self.last_ns > self.drive_ns and self.cmd != (0.0, 0.0):
                self.cut += 1  # the watchdog stopped the wheels before this tick
            self.pose = unicycle_step(*self.pose, self.cmd[0], self.cmd[1],
                                      self._driven_s(now_ns))
        self.last_ns = now_ns
        self._last_seen_ns = now_ns
        if not self.watches and now_ns >= self._ask_at:
            self._ask = self._due_asks(now_ns)
            self._ask_at = now_ns + _ASK_EVERY_NS
        if now_ns >= self._bodies_at:  # robots whose token went long enough ago: bodies
            self.table.confirm_bodies(self.gone.bodies(now_ns * 1e-9))
            if self._block:
                self._prune(now_ns)
            self._bodies_at = now_ns + _RENEW_BODIES_NS
        return dt_actual

    def _deaf(self, now_ns: int) -> bool:
        """True when the robot holds live neighbours and their states are, at the median,
        older than ``deaf_s``: its own loop or its link was stalled, or every message
        comes late, and what it knows of the robots around is old news; a robot entering
        its cells unheard may be closer than its cells promise (docs/math.md section 6,
        "Under any load")."""
        median = self.table.median_live_ns()
        return median is not None and now_ns - median > self.cfg.control.deaf_s * 1e9

    def _due_asks(self, now_ns: int) -> tuple[str, ...]:
        """The silent neighbours to ask about now (each :data:`ASK_AGAIN_S` apart)."""
        asked, due = self._asked, []
        for ident in self.table.silent(now_ns, round(ASK_SILENT_S * 1e9)):
            if now_ns >= asked.get(ident, 0):
                due.append(ident)
                asked[ident] = now_ns + round(ASK_AGAIN_S * 1e9)
        return tuple(due)

    def _group_view(self, now_ns: int, gl):
        """What the tick steers by: ``(abstract, age_s, seek, why_stopped)``.

        ``abstract`` is (x, n, t_ns, stress) of the robot's group: the observer's, or in
        consensus mode its own estimate.  A robot of consensus mode whose estimate is
        unusable after the warm-up (it counts fewer than 3 robots: cut off from its
        group) heads for its goal's centroid, where the rest of its group goes
        (``seek``; docs/consensus.md, "Graphs that split").  ``why_stopped`` is None, or
        the reason the robot stands still this tick (the mode of its state).
        """
        cfg, control = self.cfg, self.cfg.control
        goal_fresh = gl is not None and (now_ns - gl[2]) * 1e-9 <= max(
            control.watchdog_s, GOAL_WATCHDOG_S)
        if self.est is not None:
            q_now = reference_point_of(self.pose, cfg.robot.offset_m)
            x_est = self.est.step(now_ns, q_now, self.group, self._est_cell_m,
                                   self._frame_fn())
            ab = None if x_est is None else (x_est, self.est.n, now_ns, self.est.stress())
            since = self._member_t if self._member_t >= 0 else \
                self._first_goal_ns.get(self.group, now_ns)
            warm = now_ns < since + cfg.estimator_params.warmup_s * 1e9
            cut_off = gl is not None and not warm and ab is None and goal_fresh
            self._tell_cut_off(cut_off, now_ns)
            if cut_off:
                return (gl[0], 3, now_ns, None), 0.0, gl[0][:2], None
            if gl is not None and (warm or ab is None):
                return ab, -1.0, None, "warmup"  # its own estimate settling, or unusable
        else:
            ab = self.abstract.get(self.group)
        age_abs = -1.0 if ab is None else (now_ns - ab[2]) * 1e-9
        if ab is None or gl is None:
            return ab, age_abs, None, "no-group"
        if age_abs > control.watchdog_s or not goal_fresh:
            return ab, age_abs, None, "watchdog"
        return ab, age_abs, None, None

    def _tell_cut_off(self, cut_off: bool, now_ns: int) -> None:
        """Events when the robot finds itself cut off from its group, and back in it."""
        if cut_off == self._cut_off:
            return
        self._cut_off = cut_off
        rid = self.cfg.rid
        text = (f"robot {rid} counts {self.est.n} of its group: cut off, heading for its goal"
                if cut_off else f"robot {rid} back in its group ({self.est.n} counted)")
        self._events.append(event_msg(now_ns, "cut-off" if cut_off else "rejoined", text,
                                      robot=rid, group=self.group))

    def _publish(self, now_ns: int, clock: Clock, res: TickResult, dt_actual: float,
                 age_abs: float) -> list[Put | AliveQuery]:
        """The tick's state message (and the robot's events)."""
        cfg, robot = self.cfg, self.cfg.robot
        # the state is sent as of the moment of sending, not of the start of the tick: its
        # t_ns is the time of the state it carries, and receive minus t_ns is the
        # network's latency alone
        sent_ns = max(now_ns, clock())
        busy_s = min(sent_ns - now_ns, self.drive_ns) * 1e-9
        # the velocity sent is driven until the next tick: at least min_gap_ns from now
        self.next_ns = max(self.next_ns, sent_ns + self.min_gap_ns)
        pose_s, q, u_s = body_state_after(self.pose, res.v, res.omega, robot.offset_m, busy_s)
        self.own_p = q
        la, ln = self._lat_abstract, self._lat_neighbour
        link = self.link
        extra = {"tick_ms": busy_s * 1e3,
                 "stuck_s": self.deadlock.stuck_for_s(now_ns),
                 "detours": self.deadlock.detours,
                 "lat_abstract_ms": float(statistics.median(la)) if la else -1.0,
                 "lat_neighbour_ms": float(statistics.median(ln)) if ln else -1.0,
                 "missed": self.missed, "cut": self.cut, "invalid": link.invalid,
                 "lost": link.lost}
        if link.pid:
            extra["pid"] = link.pid
        if self.idle:
            extra["idle"] = True
        if self.est is not None:
            extra["est"] = self.est.wire()
        if link.clock_offset_ns is not None:
            extra["clock_offset_ms"] = link.clock_offset_ns * 1e-6
            extra["clock_rtt_ms"] = (link.clock_rtt_ns or 0) * 1e-6
        self._lat_abstract = []
        self._lat_neighbour = []
        msg = robot_state_msg(cfg.rid, self.seq, sent_ns, self.group, pose_s, q, res,
                              self.period_ns * 1e-9, dt_actual, age_abs, res.neighbour_age_s,
                              u_s, extra)
        out = []
        if cfg.scope == "cells":
            c = cell_of(q, cfg.cell_m)
            if c != self._cell:
                # tell the robots of the old cell where we went (they drop us), then publish
                # in the new one and listen around it; the old cell hears it again with the
                # next LEAVE_REPEATS states (a lost one would leave a ghost there)
                self._left_keys = [(self.state_key, LEAVE_REPEATS)] + [
                    (k, n) for k, n in self._left_keys if k != self.state_key]
                self._rescope(q)
                self.state_key = keys.robot_state(cfg.prefix, cfg.rid, self._cell)
            elif self._est_area and cell_of(q, self._est_cell_m) != self._area:
                self._rescope(q)  # a new cell of the estimator's, in the same 1 m cell
        if self._left_keys:
            out += [Put(k, msg, "robot_state", brief=True) for k, _ in self._left_keys
                    if k != self.state_key]
            self._left_keys = [(k, n - 1) for k, n in self._left_keys if n > 1]
        out.append(Put(self.state_key, msg, "robot_state", brief=True))
        if self._events:
            key = keys.robot_event(cfg.prefix, cfg.rid)
            out += [Put(key, e, "event") for e in self._events]
            self._events = []
        if self._ask:
            out.append(AliveQuery("agent", self._ask))
            self._ask = ()
        return out
