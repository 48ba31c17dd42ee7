"""A central barrier-certificate reference: one QP over every robot, every step.

Not the project's controller: the yardstick ``bench/bench_converge.py --reference central``
holds the decentralized robots to.  It knows everything at once (the true positions, every
robot's velocity as it is chosen) and runs synchronously, so it has none of the
emulator's asynchrony or delays.

Per step of ``DT_S`` (docs/math.md sections 3, 6 and 8):

- the nominal is the min-energy law of each robot's group, u_i* = (J^+ K x~)_i, from the
  group's true abstract state, clipped to v_max;
- one QP over the 2N velocities v of the reference points: minimise sum |v_i - u_i*|^2
  subject to
  - a barrier row for every pair within reach: -2 e^T (v_i - v_j) <= gamma h^3, with
    e = q_i - q_j and h = |e|^2 - Ds^2, Ds = the scenario's epsilon (a body, a dropped
    robot, has v_j = 0);
  - a row for every wall edge within reach, the same barrier at Ds = rho + eps_s / 2;
  - the exact speed set of each robot, |e_i . v_i| <= v_max and |n_i . v_i| <= l omega_max
    (e_i its heading, n_i its normal): the turn-rate limit is inside the QP, so nothing is
    scaled after it, and the barrier holds for the velocities the robots drive;
- each v_i is driven through the off-axle point, (v, omega) from v_i exactly, and the
  unicycles are integrated exactly over the step.

PIQP (dense) with tight tolerances: Robotarium's own settings (loose tolerances, scaling
after the QP) let pairs inside epsilon.  Goals, plans, splits (the auction's assignment,
computed here at once) and merges come from the mission logic the supervisor runs
(:class:`swarm.mission.groups.Mission`); ``--drop`` faults stop robots where they are,
as bodies.  Converged: every group at its final goal, within tolerance for hold_s.
"""

from __future__ import annotations

import math

import numpy as np
import piqp

from swarm.core.abstraction import abstract_error, abstract_state, error_within
from swarm.core.control import min_energy_velocities
from swarm.core.drive import integrate_unicycle, reference_point
from swarm.core.tick import obstacle_edges, segment_distances
from swarm.mission.auction import auction, split_benefit, stochastic_choice
from swarm.mission.groups import Mission
from swarm.mission.scenario import Scenario, initial_poses
from swarm.nodes.from_scenario import first_goals

DT_S = 0.05
GAMMA = 100.0  # the barrier's gain (Robotarium's)
REACH_M = 1.5  # rows only for pairs closer than this (farther ones cannot bind in a step)
_INF = 1e30


def _solve(u_star: np.ndarray, q: np.ndarray, psi: np.ndarray, live: np.ndarray,
           sc: Scenario, edges: np.ndarray) -> np.ndarray:
    """The step's QP; returns (N, 2) velocities (0 for robots that are not live)."""
    n = q.shape[0]
    robot = sc.robot
    ds2 = robot.epsilon ** 2
    rows: list[np.ndarray] = []
    lo: list[float] = []
    idx = np.flatnonzero(live)
    col = {int(i): k for k, i in enumerate(idx)}
    m = idx.size
    for a in range(n):
        for b in range(a + 1, n):
            if not (live[a] or live[b]):
                continue
            e = q[a] - q[b]
            d2 = float(e @ e)
            if d2 > REACH_M ** 2:
                continue
            r = np.zeros(2 * m)
            if live[a]:
                r[2 * col[a]: 2 * col[a] + 2] = 2 * e
            if live[b]:
                r[2 * col[b]: 2 * col[b] + 2] = -2 * e
            rows.append(r)
            lo.append(-GAMMA * (d2 - ds2) ** 3)
    if edges.shape[0]:
        dw2 = (robot.rho + robot.safety_margin_m / 2) ** 2
        for i in idx:
            dist, d = segment_distances(q[i], edges)
            for k in np.flatnonzero(dist <= REACH_M):
                r = np.zeros(2 * m)
                r[2 * col[int(i)]: 2 * col[int(i)] + 2] = 2 * d[k]
                rows.append(r)
                lo.append(-GAMMA * (float(dist[k]) ** 2 - dw2) ** 3)
    half = (robot.v_max_mps, robot.offset_m * robot.omega_max_radps)
    box, blo, bhi = [], [], []
    for k, i in enumerate(idx):
        c, s = math.cos(psi[i]), math.sin(psi[i])
        for vec, h in (((c, s), half[0]), ((-s, c), half[1])):
            r = np.zeros(2 * m)
            r[2 * k: 2 * k + 2] = vec
            box.append(r)
            blo.append(-h)
            bhi.append(h)
    G = np.array(rows + box, dtype=float).reshape(-1, 2 * m)
    hl = np.array(lo + blo, dtype=float)
    hu = np.array([_INF] * len(lo) + bhi, dtype=float)
    target = u_star[idx].reshape(-1)
    solver = piqp.DenseSolver()
    st = solver.settings
    st.verbose = False
    st.eps_abs = 1e-9
    st.eps_rel = 0.0
    st.max_iter = 200
    solver.setup(np.asfortranarray(2.0 * np.eye(2 * m)), -2.0 * target, None, None,
                 np.asfortranarray(G), hl, hu, np.full(2 * m, -_INF), np.full(2 * m, _INF))
    status = solver.solve()
    out = np.zeros((n, 2))
    if status == piqp.PIQP_SOLVED:
        out[idx] = np.array(solver.result.x).reshape(-1, 2)
    return out


def _nominal(q: np.ndarray, members: dict[int, tuple[int, ...]], goals: dict[int, np.ndarray],
             gains: np.ndarray, live: np.ndarray, v_max: float) -> np.ndarray:
    u = np.zeros_like(q)
    for g, mem in members.items():
        ids = [i for i in mem if live[i]]
        if len(ids) < 3:
            continue
        u[ids] = min_energy_velocities(q[ids], goals[g], gains)
    speed = np.hypot(u[:, 0], u[:, 1])
    scale = np.where(speed > v_max, v_max / np.maximum(speed, 1e-12), 1.0)
    return u * scale[:, None]


def _split(mission: Mission, request, q: np.ndarray, seed: int):
    members = list(request.members)
    if request.rule == "stochastic":
        probs = request.capacities / request.capacities.sum()
        parts: list[list[int]] = [[] for _ in request.capacities]
        for r in members:
            parts[stochastic_choice(probs, seed, r)].append(r)
    else:
        groups = auction(split_benefit(q[members], request.centres), request.capacities,
                         request.eps)
        parts = [[r for r, g in zip(members, groups, strict=True) if g == k]
                 for k in range(len(request.capacities))]
    mission.apply_split(request, parts)


def run_central(sc: Scenario, drops: list[tuple[float, int]] | None = None) -> dict:
    """One run of the reference; the figures of ``bench_converge``'s table.

    Args:
        sc: the scenario (seed, duration and estimator applied; the estimator is moot).
        drops: (t_s, robot) robots that stop for good at t_s, bodies from then on.
    """
    poses = initial_poses(sc, np.random.default_rng(sc.seed))  # the twin's start poses
    n = sc.robots
    robot = sc.robot
    edges = obstacle_edges(sc.obstacles)
    gains = sc.control.gain_matrix()
    try:
        goals0 = first_goals(sc)
    except ValueError:
        return {"seed": sc.seed, "converged": False, "t": None, "min_sep": None,
                "collisions": 0, "stalls": 0, "detours": 0, "final_error": None}
    mission = Mission(sc, goals0)
    live = np.ones(n, dtype=bool)
    pending = sorted(drops or [])
    hold_steps = round(sc.hold_s / DT_S)
    streak: dict[int, int] = {}
    min_sep, collisions = math.inf, set()
    pairs = np.column_stack(np.triu_indices(n, 1))
    t, t_conv = 0.0, None
    final_err = None
    steps = round(sc.duration_s / DT_S)
    for k in range(steps + 1):
        t = k * DT_S
        while pending and pending[0][0] <= t:
            live[pending.pop(0)[1]] = False
        q = reference_point(poses, robot.offset_m)
        d = np.hypot(*(q[pairs[:, 0]] - q[pairs[:, 1]]).T)
        min_sep = min(min_sep, float(d.min()))
        for a, b in pairs[d < 2 * robot.rho]:
            collisions.add((int(a), int(b)))
        act = {g.gid: g for g in mission.active}
        states = {gid: abstract_state(q[[i for i in g.members if live[i]]])
                  for gid, g in act.items() if sum(live[i] for i in g.members) >= 3}
        _, _, request = mission.update(t, states)
        if request is not None:
            _split(mission, request, q, sc.seed)
            continue
        act = {g.gid: g for g in mission.active}
        done = True
        for gid, g in act.items():
            x = states.get(gid)
            final = mission.is_final(gid)
            if x is not None:
                final_err = abstract_error(g.seq.current, x)
            if final and x is not None and error_within(abstract_error(g.seq.current, x),
                                                         sc.tolerance):
                streak[gid] = streak.get(gid, 0) + 1
            else:
                streak[gid] = 0
            done = done and final and streak[gid] > hold_steps
        if done and act:
            t_conv = t - sc.hold_s
            break
        members = {gid: g.members for gid, g in act.items()}
        goals = {gid: g.seq.current for gid, g in act.items()}
        u_star = _nominal(q, members, goals, gains, live, robot.v_max_mps)
        v = _solve(u_star, q, poses[:, 2], live, sc, edges)
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        lin = c * v[:, 0] + s * v[:, 1]
        ang = (-s * v[:, 0] + c * v[:, 1]) / robot.offset_m
        poses = integrate_unicycle(poses, lin, ang, DT_S)
    return {"seed": sc.seed, "converged": t_conv is not None,
            "t": None if t_conv is None else round(t_conv, 3), "min_sep": round(min_sep, 4),
            "collisions": len(collisions), "stalls": 0, "detours": 0,
            "final_error": None if final_err is None else [float(e) for e in final_err]}
