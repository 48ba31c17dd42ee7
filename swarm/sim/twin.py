"""The lockstep twin: every robot, the observer and the supervisor in one process.

A fixed time step ``dt`` (the twin's clock).  Each robot has its own control
rate and phase drawn from the seed, so robots tick at different steps and see
each other's last *published* state, as they do over the network.  The twin
only visits steps at which something happens (a robot tick, an observer tick,
a separation check) and integrates the unicycles exactly in between, so its
cost grows with the number of ticks, not of steps.  Ticks at one step are
computed from the same snapshot, then published, in robot order: the run is a
pure function of the scenario and its seed.

The robots call :func:`swarm.core.tick.control_tick`, the same function as the
agent processes; the summary is computed from the messages the twin publishes
(:class:`swarm.log.summary.SummaryBuilder`), as for the emulator and the analysis.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from swarm.core.abstraction import abstract_state
from swarm.core.control import lyapunov
from swarm.core.drive import integrate_unicycle, reference_point
from swarm.core.neighbors import adjacency, candidate_pairs
from swarm.core.qp import SafetyQP
from swarm.core.tick import Neighbours, control_tick, obstacle_edges, stop_tick
from swarm.log.summary import SummaryBuilder
from swarm.mission.auction import (
    AuctionState,
    eps_start_for,
    run_rounds,
    split_benefit,
    stochastic_choice,
)
from swarm.mission.groups import Mission, SplitRequest, planned_goals
from swarm.mission.scenario import Scenario, initial_poses, robot_rates
from swarm.wire import SCHEMA_VERSION, keys, robot_state_msg

__all__ = ["run_twin", "TwinResult", "Sink"]

#: A message sink: (key expression, message dict); the recorder is one.
Sink = Callable[[str, dict], None]

_SMALL_N = 64  # below this, every robot is a candidate neighbour of every other
_CHECK_S = 0.01  # closest-approach check on the true bodies every 10 ms
_REBUILD_S = 0.2  # Verlet list rebuild period


@dataclass
class TwinResult:
    summary: dict
    trace: dict = field(default_factory=dict)
    final_poses: np.ndarray | None = None


def _pairwise_min(points: np.ndarray, pairs: np.ndarray | None) -> tuple[float, np.ndarray]:
    """Smallest distance and the (K, 2) index pairs closer than it matters to report."""
    if pairs is None:
        d = points[:, None, :] - points[None, :, :]
        dist = np.hypot(d[..., 0], d[..., 1])
        iu = np.triu_indices(points.shape[0], 1)
        dv = dist[iu]
        return float(dv.min()), np.column_stack(iu), dv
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
) -> TwinResult:
    """Run a scenario in lockstep.

    Args:
        sc: the scenario (with overrides applied).
        sink: receives every message the twin publishes (key, dict), e.g. a recorder.
        progress: called about every simulated second with (t_s, partial status).
        trace: keep per-step traces (true abstract state, L, relaxations) in the result.
        stop_when_converged: stop once converged and held for ``hold_s``.
        prefix: key-expression prefix for the sink.
        t0_ns: the twin clock's origin in ns.

    Returns:
        TwinResult with the summary dict (keys of DESIGN/README) and optional traces.
    """
    wall0 = time.perf_counter()
    rng = np.random.default_rng(sc.seed)
    n = sc.robots
    dt = sc.dt_s
    robot, control = sc.robot, sc.control
    gains = control.gain_matrix()
    poses = initial_poses(sc, rng)
    rates, phases = robot_rates(sc, rng)
    noise_rng = np.random.default_rng([sc.seed, 1])
    period_steps = np.maximum(1, np.round(1.0 / (rates * dt))).astype(np.int64)
    next_tick = np.floor(phases * period_steps).astype(np.int64)
    last_tick = np.full(n, -1, dtype=np.int64)
    obs_steps = max(1, round(1.0 / (sc.observer_rate_hz * dt)))
    obs_next = 0
    check_steps = max(1, round(_CHECK_S / dt))
    check_next = 0
    end_step = int(round(sc.duration_s / dt))
    cmd_v = np.zeros(n)
    cmd_w = np.zeros(n)
    pub_p = np.zeros((n, 2))
    pub_u = np.zeros((n, 2))
    pub_t = np.full(n, -np.inf)
    pub_group = np.full(n, -1, dtype=np.int64)
    has_pub = np.zeros(n, dtype=bool)
    seq = np.zeros(n, dtype=np.int64)
    solvers = [SafetyQP(control.max_neighbours) for _ in range(n)]
    all_ids = np.arange(n)
    others_of = None if n > _SMALL_N else [np.delete(all_ids, i) for i in range(n)]
    walls = obstacle_edges(sc.obstacles)
    goals0 = None
    if sc.plan is not None:
        q0 = reference_point(poses, robot.offset_m)
        goals0, _ = planned_goals(sc, abstract_state(q0))
    mission = Mission(sc, goals0)
    group_of = np.full(n, -1, dtype=np.int64)
    for g in mission.active:
        group_of[list(g.members)] = g.gid
    builder = SummaryBuilder(robot.rho, sc.tolerance, sc.hold_s, t0_ns, walls)
    abstracts: dict[int, tuple[np.ndarray, int, float]] = {}  # gid -> (x, n, t)
    abs_seq: dict[int, int] = {}
    goal_seq = 0
    members_seq = 0
    big = n > _SMALL_N
    max_period = float(period_steps.max() * dt)
    top = robot.top_speed_mps
    list_radius = robot.epsilon + 4 * top * max_period + 2 * top * _REBUILD_S + 0.2
    rebuild_steps = max(1, round(_REBUILD_S / dt))
    rebuild_next = 0
    pairs: np.ndarray | None = None
    cand: list[np.ndarray] = []
    min_true = math.inf
    true_collisions: set[tuple[int, int]] = set()
    tr_t: list[float] = []
    tr_L: list[float] = []
    tr_relaxed: list[bool] = []
    tr_x: list[np.ndarray] = []
    robot_ticks = 0
    next_progress = 1.0

    def emit(key: str, msg: dict, kind: str) -> None:
        builder.feed(kind, msg)
        if sink is not None:
            sink(key, msg)

    def publish_goal(gid: int, t_ns: int) -> None:
        nonlocal goal_seq
        goal_seq += 1
        sq = mission.groups[gid].seq
        msg = {"schema": SCHEMA_VERSION, "group": gid, "seq": goal_seq, "t_ns": t_ns,
               "x": [float(v) for v in sq.current], "gains": list(control.gains),
               "index": sq.index, "final": mission.is_final(gid)}
        emit(keys.goal(prefix, gid), msg, "goal")

    def publish_members(changes, t_ns: int) -> None:
        nonlocal members_seq
        for gid, mem in changes:
            members_seq += 1
            emit(keys.members(prefix, gid), {"schema": SCHEMA_VERSION, "group": gid,
                                             "seq": members_seq, "t_ns": t_ns,
                                             "members": list(mem)}, "members")
            if mem:
                group_of[list(mem)] = gid
                publish_goal(gid, t_ns)
            else:
                abstracts.pop(gid, None)

    def event(kind: str, t_ns: int, text: str, **extra) -> None:
        emit(keys.event(prefix, kind), {"schema": SCHEMA_VERSION, "t_ns": t_ns, "kind": kind,
                                        "text": text, **extra}, "event")

    def run_split(req: SplitRequest, t_ns: int) -> None:
        """The split in process: the same auction as the supervisor, or the stochastic
        rule with each robot's own generator (as the agents draw it)."""
        w0 = time.perf_counter()
        mem = np.array(req.members)
        if req.rule == "auction":
            benefit = split_benefit(pub_p[mem], req.centres)
            state = AuctionState.initial(req.capacities, len(mem))
            run_rounds(state, benefit, req.eps, eps_start=eps_start_for(req.centres, req.eps))
            assign = state.groups()
            rounds, messages = state.rounds, 2 * state.rounds * len(mem)
        else:
            probs = req.capacities / req.capacities.sum()
            assign = np.array([stochastic_choice(probs, sc.seed, int(r)) for r in mem])
            rounds, messages = 0, 0
        parts = [[int(r) for r in mem[assign == k]] for k in range(len(req.capacities))]
        event("split", t_ns, f"group {req.gid} split by {req.rule} into "
              f"{[len(p) for p in parts]}", rule=req.rule, rounds=rounds, messages=messages,
              time_s=round(time.perf_counter() - w0, 6))
        publish_members(mission.apply_split(req, parts), t_ns)

    event("start", t0_ns, f"twin started with {n} robots", robots=n)
    for g in mission.active:
        publish_members([(g.gid, g.members)], t0_ns)
    step = 0
    while step <= end_step:
        k_next = min(int(next_tick.min()), obs_next, check_next, end_step + 1)
        if k_next > step:
            poses = integrate_unicycle(poses, cmd_v, cmd_w, (k_next - step) * dt)
            step = k_next
        if step > end_step:
            break
        t = step * dt
        t_ns = t0_ns + int(round(t * 1e9))
        q_true = reference_point(poses, robot.offset_m)

        if big and step >= rebuild_next:
            pairs = candidate_pairs(q_true, list_radius)
            cand = adjacency(pairs, n)
            rebuild_next = step + rebuild_steps

        if step == check_next:
            check_next += check_steps
            m, pr, dv = _pairwise_min(q_true, pairs if big else None)
            min_true = min(min_true, m)
            if m < 2 * robot.rho:
                for a, b in pr[dv < 2 * robot.rho]:
                    true_collisions.add((int(a), int(b)))

        ticking = np.flatnonzero(next_tick == step)
        ideal = sc.observer_mode == "ideal"
        if step == obs_next or (ideal and ticking.size):
            if step == obs_next:
                obs_next += obs_steps
            src = q_true if ideal else pub_p
            grp = group_of if ideal else pub_group
            ok = np.ones(n, dtype=bool) if ideal else has_pub
            for g in mission.active:
                sel = ok & (grp == g.gid)
                cnt = int(sel.sum())
                if cnt < 3:
                    continue
                pts = src[sel]
                if sc.observer_noise_m > 0:
                    pts = pts + noise_rng.normal(0.0, sc.observer_noise_m, pts.shape)
                x = abstract_state(pts)
                abstracts[g.gid] = (x, cnt, t)
                abs_seq[g.gid] = abs_seq.get(g.gid, 0) + 1
                emit(keys.abstract(prefix, g.gid), {
                    "schema": SCHEMA_VERSION, "group": g.gid, "seq": abs_seq[g.gid],
                    "t_ns": t_ns, "x": [float(v) for v in x], "n": cnt,
                    "members": [int(i) for i in all_ids[sel]]}, "abstract")
            changed, mchanges, request = mission.update(
                t, {gid: a[0] for gid, a in abstracts.items()})
            for gid in changed:
                if not mission.groups[gid].retired and gid not in {c[0] for c in mchanges}:
                    publish_goal(gid, t_ns)
            if mchanges:
                event("merge", t_ns, "groups merged", groups=len(mchanges) - 1)
                publish_members(mchanges, t_ns)
            if request is not None:
                run_split(request, t_ns)

        if ticking.size:
            results = []
            for i in ticking:
                own_dt = period_steps[i] * dt
                gid = int(group_of[i])
                ab = abstracts.get(gid)
                if ab is None or gid < 0:
                    res = stop_tick("no-group")
                elif t - ab[2] > control.watchdog_s:
                    res = stop_tick("watchdog")
                else:
                    gs = mission.groups[gid].seq
                    others = cand[i] if big else others_of[i]
                    others = others[has_pub[others]]
                    nb = Neighbours(others, pub_p[others], pub_u[others], t - pub_t[others],
                                    np.zeros(others.shape[0], dtype=bool))
                    res = control_tick(poses[i], ab[0], ab[1], gs.current, gains, nb,
                                       robot, control, solvers[i], own_dt, walls)
                results.append((res, gid, ab))
            for i, (res, gid, ab) in zip(ticking, results, strict=True):
                cmd_v[i], cmd_w[i] = res.v, res.omega
                pub_p[i] = q_true[i]
                pub_u[i] = res.u
                pub_t[i] = t
                pub_group[i] = gid
                has_pub[i] = True
                seq[i] += 1
                dts = (step - last_tick[i]) * dt if last_tick[i] >= 0 else 0.0
                last_tick[i] = step
                msg = robot_state_msg(
                    int(i), int(seq[i]), t_ns, gid, poses[i], q_true[i], res,
                    period_steps[i] * dt, dts, (t - ab[2]) if ab is not None else -1.0,
                    res.neighbour_age_s)
                emit(keys.robot_state(prefix, int(i)), msg, "robot_state")
            next_tick[ticking] += period_steps[ticking]
            robot_ticks += ticking.size
            if trace and len(mission.active) == 1:
                g0 = mission.active[0]
                x_true = abstract_state(q_true)
                tr_t.append(t)
                tr_x.append(x_true)
                tr_L.append(lyapunov(x_true, g0.seq.current, gains))
                tr_relaxed.append(any(r[0].report.convergence_relaxed for r in results))

        if progress is not None and t >= next_progress:
            next_progress += 1.0
            g = builder.main_group()
            progress(t, {"error": None if g is None or not g.error_trace
                         else g.error_trace[-1][1]})
        if stop_when_converged and builder.converged():
            break

    summary = builder.summary()
    summary["min_separation_true_m"] = None if math.isinf(min_true) else round(min_true, 4)
    summary["collisions_true"] = len(true_collisions)
    summary["robot_ticks"] = robot_ticks
    summary["splits"] = mission.splits
    summary["merges"] = mission.merges
    summary["wall_time_s"] = round(time.perf_counter() - wall0, 3)
    summary["seed"] = sc.seed
    summary["scenario"] = sc.name
    result = TwinResult(summary, final_poses=poses)
    if trace:
        result.trace = {"t": np.array(tr_t), "L": np.array(tr_L),
                        "convergence_relaxed": np.array(tr_relaxed),
                        "x": np.array(tr_x)}
    return result
