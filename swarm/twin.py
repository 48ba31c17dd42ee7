"""The lockstep twin: every robot, the observer and the supervisor in one process.

A fixed time step ``dt`` (the twin's clock).  Each robot has its own control
rate and phase drawn from the seed, so robots tick at different steps and see
each other's last *published* state, as they do over the network.  The twin
only visits steps at which something happens (a robot tick, an observer tick,
a separation check) and integrates the unicycles exactly in between, so its
cost grows with the number of ticks, not of steps.  Ticks at one step are
computed from the same snapshot, then published, in robot order: the run is a
pure function of the scenario and its seed.

The robots call :func:`swarm.tick.control_tick`, the same function as the
agent processes; the summary is computed from the messages the twin publishes
(:class:`swarm.summary.SummaryBuilder`), as for the emulator and the analysis.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from swarm.abstraction import abstract_state
from swarm.control import lyapunov
from swarm.drive import integrate_unicycle, reference_point
from swarm.mission import GoalSequencer
from swarm.neighbors import adjacency, candidate_pairs
from swarm.qp import SafetyQP
from swarm.scenario import Scenario, initial_poses, robot_rates
from swarm.summary import SummaryBuilder
from swarm.tick import Neighbours, control_tick, stop_tick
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
    has_pub = np.zeros(n, dtype=bool)
    seq = np.zeros(n, dtype=np.int64)
    solvers = [SafetyQP(control.max_neighbours) for _ in range(n)]
    all_ids = np.arange(n)
    mission = GoalSequencer(sc.goals, sc.tolerance)
    builder = SummaryBuilder(robot.rho, sc.tolerance, sc.hold_s, t0_ns)
    abstract: np.ndarray | None = None
    abs_n = 0
    abs_t = -math.inf
    abs_seq = 0
    goal_seq = 0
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

    def publish_goal(t_ns: int) -> None:
        nonlocal goal_seq
        goal_seq += 1
        msg = {"schema": SCHEMA_VERSION, "group": 0, "seq": goal_seq, "t_ns": t_ns,
               "x": [float(v) for v in mission.current], "gains": list(control.gains),
               "index": mission.index, "final": mission.final}
        emit(keys.goal(prefix, 0), msg, "goal")

    publish_goal(t0_ns)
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
            ok = np.ones(n, dtype=bool) if ideal else has_pub
            if ok.sum() >= 3:
                pts = src[ok]
                if sc.observer_noise_m > 0:
                    pts = pts + noise_rng.normal(0.0, sc.observer_noise_m, pts.shape)
                abstract = abstract_state(pts)
                abs_n = int(ok.sum())
                abs_t = t
                abs_seq += 1
                emit(keys.abstract(prefix, 0), {
                    "schema": SCHEMA_VERSION, "group": 0, "seq": abs_seq, "t_ns": t_ns,
                    "x": [float(v) for v in abstract], "n": abs_n,
                    "members": [int(i) for i in all_ids[ok]]}, "abstract")
                if mission.update(t, abstract):
                    publish_goal(t_ns)

        if ticking.size:
            goal = mission.current
            results = []
            for i in ticking:
                own_dt = period_steps[i] * dt
                if abstract is None:
                    res = stop_tick("no-group")
                elif t - abs_t > control.watchdog_s:
                    res = stop_tick("watchdog")
                else:
                    others = cand[i] if big else np.delete(all_ids, i)
                    others = others[has_pub[others]]
                    nb = Neighbours(others, pub_p[others], pub_u[others], t - pub_t[others],
                                    np.zeros(others.shape[0], dtype=bool))
                    res = control_tick(poses[i], abstract, abs_n, goal, gains, nb, robot,
                                       control, solvers[i], own_dt)
                results.append(res)
            for i, res in zip(ticking, results, strict=True):
                cmd_v[i], cmd_w[i] = res.v, res.omega
                pub_p[i] = q_true[i]
                pub_u[i] = res.u
                pub_t[i] = t
                has_pub[i] = True
                seq[i] += 1
                dts = (step - last_tick[i]) * dt if last_tick[i] >= 0 else 0.0
                last_tick[i] = step
                msg = robot_state_msg(
                    int(i), int(seq[i]), t_ns, 0, poses[i], q_true[i], res,
                    period_steps[i] * dt, dts,
                    (t - abs_t) if abstract is not None else -1.0, res.neighbour_age_s)
                emit(keys.robot_state(prefix, int(i)), msg, "robot_state")
            next_tick[ticking] += period_steps[ticking]
            robot_ticks += ticking.size
            if trace:
                x_true = abstract_state(q_true)
                tr_t.append(t)
                tr_x.append(x_true)
                tr_L.append(lyapunov(x_true, mission.current, gains))
                tr_relaxed.append(any(r.report.convergence_relaxed for r in results))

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
    summary["wall_time_s"] = round(time.perf_counter() - wall0, 3)
    summary["seed"] = sc.seed
    summary["scenario"] = sc.name
    result = TwinResult(summary, final_poses=poses)
    if trace:
        result.trace = {"t": np.array(tr_t), "L": np.array(tr_L),
                        "convergence_relaxed": np.array(tr_relaxed),
                        "x": np.array(tr_x)}
    return result
