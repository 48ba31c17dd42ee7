"""The lockstep twin: every node of a run in one process, on the in-memory bus and a
simulated clock (docs/architecture.md, "The twin").

The nodes are the very objects the processes run (:mod:`swarm.nodes`): the supervisor,
the observer and one :class:`swarm.nodes.robot.RobotNode` per robot, each with its own
period and phase drawn from the seed.  The clock only visits times at which something
happens (a node's step, a check of the true bodies, a fault), and each robot integrates
its own body exactly in between.  At one time the supervisor steps first, then the
observer, then every robot due, all robots from the same snapshot of what had arrived,
their messages published afterwards in robot order: a run is a pure function of the
scenario, its seed and its faults.

Faults have the meaning they have for ``swarm launch``: latency, jitter and loss of the
robots' states (the bus draws them from each robot's own generator), dropped robots
(their node leaves the bus, their token goes, their body stays), frozen robots (their node
stops; their token goes when its lease of 2 s runs out), stalled robots (their node stops
for a while, its body driving on, and goes on: what was sent to it meanwhile waits for
it, its token lapses with its lease and comes back), and the observer killed and
restarted.  The summary is computed from the messages the nodes publish
(:class:`swarm.log.summary.SummaryBuilder`, as for the emulator and the analysis), plus
what only the twin knows: the true closest approach.
"""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from swarm.core.abstraction import abstract_state
from swarm.core.control import lyapunov
from swarm.core.drive import integrate_unicycle, reference_point
from swarm.core.neighbors import candidate_pairs
from swarm.core.tick import obstacle_edges
from swarm.log.summary import SummaryBuilder, stopped_because, truth_of
from swarm.mission.faults import FaultError, FaultPlan, TimedFault
from swarm.mission.scenario import Scenario
from swarm.net.faults import link_faults_for
from swarm.net.memory import Endpoint, MemoryBus
from swarm.nodes.base import AliveQuery, Node, Put, Query
from swarm.nodes.from_scenario import observer_node, robot_configs, supervisor_node
from swarm.nodes.robot import RobotNode
from swarm.wire import event_msg, keys

__all__ = ["run_twin", "TwinResult", "Sink", "LEASE_S"]

#: A message sink: (key expression, message dict, receive time ns); the recorder is one.
Sink = Callable[[str, dict, int], None]

#: How long a frozen robot's token outlives it (the lease the agents announce).
LEASE_S = 2.0
_SMALL_N = 64  # below this, the true closest approach looks at every pair
_CHECK_S = 0.01  # closest-approach check on the true bodies every 10 ms
_REBUILD_S = 0.2  # Verlet list rebuild period


@dataclass
class TwinResult:
    summary: dict
    trace: dict = field(default_factory=dict)
    final_poses: np.ndarray | None = None


class _World:
    """The nodes of one twin run and their endpoints on the bus."""

    def __init__(self, sc: Scenario, prefix: str, t0_ns: int, scope: str,
                 plan: FaultPlan) -> None:
        self.sc, self.prefix, self.t0_ns, self.plan = sc, prefix, t0_ns, plan
        self.bus = MemoryBus()
        configs = robot_configs(sc, scope, prefix=prefix, dt_s=sc.dt_s)
        self.robots = [RobotNode(c, start_ns=t0_ns) for c in configs]
        self.robot_ep: list[Endpoint | None] = []
        for r in self.robots:  # tokens first, so that the supervisor starts at once
            net = plan.net_for(r.cfg.rid)
            faults = link_faults_for(net, sc.seed, r.cfg.rid)
            self.robot_ep.append(self.bus.attach(r, t0_ns, faults if faults.active else None))
        self.observer = observer_node(sc, prefix, t0_ns)
        self.observer_ep: Endpoint | None = self.bus.attach(self.observer, t0_ns)
        self.supervisor = supervisor_node(sc, prefix, t0_ns)
        self.supervisor_ep = self.bus.attach(self.supervisor, t0_ns)
        self.stopped: set[int] = set()  # dropped or frozen robots: bodies now
        self.heap = [(r.next_step_ns(), r.cfg.rid) for r in self.robots]
        heapq.heapify(self.heap)
        self.robot_ticks = 0
        # every body, as arrays (the nodes' own, copied after each step): the true
        # positions at any time in a few numpy calls
        n = len(self.robots)
        self._pose = np.array([r.pose for r in self.robots], dtype=float).reshape(n, 3)
        self._cmd = np.zeros((n, 2))
        self._since = np.full(n, float(t0_ns))
        self._drive_ns = np.array([float(r.drive_ns) for r in self.robots]).reshape(n)
        self._offset = sc.robot.offset_m

    def _keep(self, r: RobotNode) -> None:
        i = r.cfg.rid
        self._pose[i] = r.pose
        self._cmd[i] = r.cmd
        self._since[i] = r.last_ns if r.last_ns is not None else self.t0_ns

    def positions(self, t_ns: int) -> np.ndarray:
        """(N, 2) true reference points of every robot at ``t_ns`` (the exact arc of each
        body's command since its last tick, docs/math.md section 8, for as long as its
        drive watchdog lets it run)."""
        dt = np.minimum(t_ns - self._since, self._drive_ns) * 1e-9
        return reference_point(integrate_unicycle(self._pose, self._cmd[:, 0], self._cmd[:, 1],
                                                  dt), self._offset)

    def run_node(self, node: Node, ep: Endpoint, t_ns: int) -> None:
        """Deliver, step and publish one node; a query is answered at once and the node
        steps again if it wants to (the rounds of an auction)."""
        bus = self.bus
        for _ in range(100000):
            if node.next_step_ns() > t_ns:
                return
            bus.deliver(ep, t_ns)
            outs = node.step(t_ns, lambda: t_ns)
            bus.sync(ep)
            for o in outs:
                if isinstance(o, Put):
                    bus.publish(ep, o, t_ns)
                elif isinstance(o, AliveQuery):
                    bus.answer_alive(node, o, t_ns)
                else:
                    node.on_replies(o.qid, bus.query(ep, o, t_ns), t_ns)
        raise RuntimeError(f"{node.role} stepped 100000 times at one instant")

    def step_robots(self, t_ns: int) -> list[RobotNode]:
        """Every robot due at ``t_ns``, from one snapshot; then their messages, in order."""
        heap, due = self.heap, []
        while heap and heap[0][0] <= t_ns:
            _, rid = heapq.heappop(heap)
            if rid not in self.stopped:
                due.append(rid)
        due.sort()
        bus, clock = self.bus, (lambda: t_ns)
        outs: list[tuple[Endpoint, list[Put | Query]]] = []
        for rid in due:
            r, ep = self.robots[rid], self.robot_ep[rid]
            bus.deliver(ep, t_ns)
            outs.append((ep, r.step(t_ns, clock)))
            self._keep(r)
            heapq.heappush(heap, (r.next_step_ns(), rid))
        for ep, puts in outs:
            bus.sync(ep)
            for o in puts:
                if isinstance(o, Put):
                    bus.publish(ep, o, t_ns)
                elif isinstance(o, AliveQuery):
                    bus.answer_alive(ep.node, o, t_ns)
        self.robot_ticks += len(due)
        return [self.robots[rid] for rid in due]

    def feed_ideal_observer(self, t_ns: int) -> None:
        """The ideal observer: the true positions of every robot, now."""
        q = self.positions(t_ns)
        obs = self.observer
        for r, (x, y) in zip(self.robots, q, strict=True):
            if r.cfg.rid not in self.stopped:
                obs.on_brief((r.cfg.rid, r.group, t_ns, float(x), float(y), 0.0, 0.0), t_ns)
        if self.observer_ep is not None:
            for o in obs.publish(t_ns):
                self.bus.publish(self.observer_ep, o, t_ns)

    def inject(self, f: TimedFault, t_ns: int) -> None:
        """Carry out one fault, announced as an event like the launcher's."""
        details = {"robot": f.target} if f.target >= 0 else {}
        self.bus.publish(None, Put(keys.event(self.prefix, "fault"),
                                   event_msg(t_ns, f.action, f.describe(), **details),
                                   "event"), t_ns)
        if f.action in ("drop", "freeze"):
            r = self.robots[f.target]
            if f.target in self.stopped:
                return
            self.stopped.add(f.target)
            # the body stays where its last state put it: a robot process's body moves only
            # in its ticks, and a killed or stopped process ticks no more
            r.cmd = (0.0, 0.0)
            self._keep(r)
            ep = self.robot_ep[f.target]
            self.robot_ep[f.target] = None
            until = None if f.action == "drop" else t_ns + round(LEASE_S * 1e9)
            self.bus.detach(ep, t_ns, until)
        elif f.action == "stall-robot":
            ep = self.robot_ep[f.target]
            if ep is None or ep.suspended:  # (dropped or frozen already)
                return
            # out of the tick schedule until it resumes; its body drives on with the
            # command it had (the node integrates it at its next tick), what is sent to
            # it waits, its token lapses with its lease
            self.heap = [e for e in self.heap if e[1] != f.target]
            heapq.heapify(self.heap)
            self.bus.suspend(ep, t_ns, t_ns + round(LEASE_S * 1e9))
        elif f.action == "resume-robot":
            ep = self.robot_ep[f.target]
            if ep is None or not ep.suspended:
                return
            self.bus.resume(ep, t_ns)
            heapq.heappush(self.heap, (t_ns, f.target))  # its next tick: now
        elif f.action == "kill-observer" and self.observer_ep is not None:
            self.bus.detach(self.observer_ep, t_ns)
            self.observer_ep = None
        elif f.action == "restart-observer" and self.observer_ep is None:
            self.observer = observer_node(self.sc, self.prefix, t_ns)
            self.observer_ep = self.bus.attach(self.observer, t_ns)


def _pairwise_min(points: np.ndarray, pairs: np.ndarray):
    """Smallest distance and the (K, 2) index pairs with their distances."""
    if pairs.shape[0] == 0:
        return math.inf, pairs, np.zeros(0)
    d = points[pairs[:, 0]] - points[pairs[:, 1]]
    dv = np.hypot(d[:, 0], d[:, 1])
    return float(dv.min()), pairs, dv


def run_twin(
    sc: Scenario,
    sink: Sink | None = None,
    progress: Callable[[float, dict], None] | None = None,
    trace: bool = False,
    stop_when_converged: bool = True,
    prefix: str = "swarm",
    t0_ns: int = 0,
    faults: FaultPlan | None = None,
    scope: str = "cells",
) -> TwinResult:
    """Run a scenario in lockstep.

    Args:
        sc: the scenario (with overrides applied).
        sink: receives every message as it arrives (key, dict, receive time), e.g. a
            recorder's ``write_message``.
        progress: called about every simulated second with (t_s, partial status).
        trace: keep per-tick traces (true abstract state, L, relaxations) in the result.
        stop_when_converged: stop once converged and held for ``hold_s``.
        prefix: key-expression prefix.
        t0_ns: the twin clock's origin in ns.
        faults: faults to inject (``swarm sim --drop ...``); a hub fault is refused.
        scope: what each robot hears, "cells" or "all" (as for ``swarm launch``).

    Returns:
        TwinResult with the summary dict (the keys of ``swarm launch``) and the traces.
    """
    wall0 = time.perf_counter()
    plan = faults or FaultPlan()
    if any(f.action.endswith("-hub") for f in plan.timed):
        raise FaultError("--kill-hub has no meaning in the twin: it has no hub")
    if plan.clock_skew:
        raise FaultError("--clock-skew has no meaning in the twin: its nodes share one "
                         "simulated clock")
    if plan.cpu_load:
        raise FaultError("--cpu-load has no meaning in the twin: its nodes run in one "
                         "process, on a simulated clock")
    world = _World(sc, prefix, t0_ns, scope, plan)
    robot = sc.robot
    walls = obstacle_edges(sc.obstacles)
    builder = SummaryBuilder(robot.rho, sc.tolerance, sc.hold_s, t0_ns, walls,
                             truth_of(sc.estimator))
    feed = builder.feed

    def tap(kind: str, key: str, msg: dict, recv_ns: int) -> None:
        feed(kind, msg)
        if sink is not None:
            sink(key, msg, recv_ns)

    world.bus.tap(tap)
    for text in plan.net_descriptions():  # announced like the launcher does
        world.bus.publish(None, Put(keys.event(prefix, "fault"),
                                    event_msg(t0_ns, "net-fault", text), "event"), t0_ns)
    ideal = sc.observer_mode == "ideal"
    end_ns = t0_ns + round(sc.duration_s * 1e9)
    bodies = _TrueBodies(sc, t0_ns)
    tracer = _Trace(sc.control.gain_matrix()) if trace else None
    schedule = sorted(plan.timed)
    fault_i = 0
    next_progress = t0_ns + 1_000_000_000
    sup, t = world.supervisor, t0_ns
    stopped = "duration"
    while True:
        t = _next_event_ns(world, end_ns, bodies.check_next, schedule[fault_i:], t0_ns)
        if t > end_ns:
            break
        world.bus.expire_tokens(t)
        while fault_i < len(schedule) and t0_ns + round(schedule[fault_i].t_s * 1e9) <= t:
            world.inject(schedule[fault_i], t)
            fault_i += 1
        world.run_node(sup, world.supervisor_ep, t)
        if world.observer_ep is not None:
            world.run_node(world.observer, world.observer_ep, t)
        if ideal and world.heap and world.heap[0][0] <= t:
            world.feed_ideal_observer(t)
        ticked = world.step_robots(t)
        if t >= bodies.check_next:
            bodies.check(t, world.positions(t))
        world.bus.deliver_taps(t)
        if tracer is not None and ticked and len(sup.mission.active) == 1:
            tracer.record((t - t0_ns) * 1e-9, world.positions(t), sup, ticked)
        if progress is not None and t >= next_progress:
            next_progress += 1_000_000_000
            g = builder.main_group()
            progress((t - t0_ns) * 1e-9, {"error": None if g is None or not g.error_trace
                                          else g.error_trace[-1][1]})
        if stop_when_converged and builder.converged():
            stopped = "converged"
            break
    summary = _summary(builder, bodies, world, sc, scope, stopped, wall0)
    t_last = min(t, end_ns)
    result = TwinResult(summary, final_poses=np.array([r.pose_at(max(t_last, r.last_ns or 0))
                                                       for r in world.robots]))
    if tracer is not None:
        result.trace = tracer.arrays()
    return result


def _next_event_ns(world: _World, end_ns: int, check_ns: int, faults_left: list,
                   t0_ns: int) -> int:
    """The time of the twin's next event: a node's step, a delivery, a fault, a token
    that lapses, the next check of the true bodies, or the end (end_ns + 1)."""
    cands = [end_ns + 1, check_ns, world.supervisor.next_step_ns()]
    if world.heap:
        cands.append(world.heap[0][0])
    if world.observer_ep is not None:
        cands.append(world.observer.next_step_ns())
    if faults_left:
        cands.append(t0_ns + round(faults_left[0].t_s * 1e9))
    tok = world.bus.next_token_drop_ns()
    if tok is not None:
        cands.append(tok)
    return min(cands)


class _TrueBodies:
    """The true bodies' closest approach and collisions, every _CHECK_S: all pairs for a
    few robots, a Verlet list of candidate pairs (rebuilt every _REBUILD_S) for many."""

    def __init__(self, sc: Scenario, t0_ns: int) -> None:
        robot = sc.robot
        self.two_rho = 2 * robot.rho
        self.check_ns = round(_CHECK_S * 1e9)
        self.check_next = t0_ns
        self.big = sc.robots > _SMALL_N
        self.list_radius = 2 * robot.rho + 2 * robot.top_speed_mps * _REBUILD_S + 0.1
        self.rebuild_ns = round(_REBUILD_S * 1e9)
        self.rebuild_next = t0_ns
        self.pairs: np.ndarray = np.column_stack(np.triu_indices(sc.robots, 1))
        self.min_true = math.inf
        self.collisions: set[tuple[int, int]] = set()

    def check(self, t: int, q: np.ndarray) -> None:
        self.check_next = t + self.check_ns
        if self.big and t >= self.rebuild_next:
            self.pairs = candidate_pairs(q, self.list_radius)
            self.rebuild_next = t + self.rebuild_ns
        m, pr, dv = _pairwise_min(q, self.pairs)
        self.min_true = min(self.min_true, m)
        if m < self.two_rho:
            for a, b in pr[dv < self.two_rho]:
                self.collisions.add((int(a), int(b)))


class _Trace:
    """Per-tick traces of a one-group run (``run_twin(trace=True)``): the true abstract
    state, L against the active goal, relaxed convergence rows, detours."""

    def __init__(self, gains: np.ndarray) -> None:
        self.gains = gains
        self.t: list[float] = []
        self.x: list[np.ndarray] = []
        self.L: list[float] = []
        self.relaxed: list[bool] = []
        self.detour: list[bool] = []

    def record(self, t_s: float, q: np.ndarray, sup, ticked: list) -> None:
        x_true = abstract_state(q)
        self.t.append(t_s)
        self.x.append(x_true)
        self.L.append(lyapunov(x_true, sup.mission.active[0].seq.current, self.gains))
        self.relaxed.append(any(r.last_tick.report.convergence_relaxed for r in ticked))
        self.detour.append(any(r.last_tick.mode == "detour" for r in ticked))

    def arrays(self) -> dict:
        return {"t": np.array(self.t), "L": np.array(self.L),
                "convergence_relaxed": np.array(self.relaxed),
                "detour": np.array(self.detour), "x": np.array(self.x)}


def _summary(builder: SummaryBuilder, bodies: _TrueBodies, world: _World, sc: Scenario,
             scope: str, stopped: str, wall0: float) -> dict:
    """The summary of the messages, with what only the twin knows."""
    summary = builder.summary()
    m = bodies.min_true
    summary["min_separation_true_m"] = None if math.isinf(m) else round(m, 4)
    summary["collisions_true"] = len(bodies.collisions)
    summary["robot_ticks"] = world.robot_ticks
    summary["wall_time_s"] = round(time.perf_counter() - wall0, 3)
    summary["seed"] = sc.seed
    summary["scenario"] = sc.name
    summary["scope"] = scope
    summary["stopped_because"] = stopped_because(stopped, summary)
    return summary
