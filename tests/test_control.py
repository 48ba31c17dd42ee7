"""The minimum-energy law, the per-robot convergence row and the control tick
(docs/math.md sections 3, 5, 6 and 7; docs/math.md section 6).

The control tick (swarm/core/tick.py) is tested here too, at the end of the file.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import null_space

from swarm.core.abstraction import (
    abstract_error,
    abstract_state,
    body_coordinates,
    jacobian,
    normalize_goal,
)
from swarm.core.control import (
    commanded_zeta,
    convergence_rows,
    lyapunov,
    min_energy_velocities,
    min_energy_velocity_body,
)
from swarm.core.drive import drive_to_velocity, reference_point, speed_set
from swarm.core.params import ControlParams, RobotParams
from swarm.core.qp import SafetyQP
from swarm.core.tick import (
    NO_NEIGHBOURS,
    Neighbours,
    barrier_rate,
    control_tick,
    safety_rows,
    stop_tick,
)

PAPER_K = np.diag([1.0, 1.0, 0.8, 0.8, 0.8])
PAPER_GOAL = np.array([3.0, 3.0, 0.5, 1.5, 1.0])
SEEDS = [0, 1, 2, 3]
SIZES = [4, 20]


def _random_goal(rng: np.random.Generator) -> np.ndarray:
    return normalize_goal(np.array([*rng.uniform(-3, 3, 2), rng.uniform(-1.5, 1.5),
                                    *rng.uniform(0.2, 2.0, 2)]))


def _random_spd(rng: np.random.Generator) -> np.ndarray:
    m = rng.normal(0, 1, (5, 5))
    return m @ m.T + 0.5 * np.eye(5)


def _gains(rng, kind):
    return PAPER_K if kind == "paper" else _random_spd(rng)


def _setup(seed, n, spread_configuration, kind="paper"):
    rng = np.random.default_rng(seed)
    q = spread_configuration(rng, n)
    goal = _random_goal(rng)
    k = _gains(rng, kind)
    x = abstract_state(q)
    # keep clear of the guard band, where the angle error is zeroed on purpose
    assert x[3] - x[4] > 0.1 * (x[3] + x[4])
    return rng, q, x, goal, k


# --- the minimum-energy law against the pseudo-inverse -----------------------------------

@pytest.mark.parametrize("kind", ["paper", "spd"])
@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("seed", SEEDS)
def test_min_energy_is_the_pseudo_inverse(seed, n, kind, fd_jacobian, spread_configuration):
    _, q, x, goal, k = _setup(seed, n, spread_configuration, kind)
    xdot = k @ abstract_error(goal, x)
    ref = np.linalg.pinv(fd_jacobian(q)) @ xdot
    u = min_energy_velocities(q, goal, k).ravel()
    assert np.abs(u - ref).max() <= 1e-7 * np.abs(ref).max()


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("seed", SEEDS)
def test_min_energy_realises_the_command_and_avoids_the_null_space(seed, n,
                                                                    spread_configuration):
    _, q, x, goal, k = _setup(seed, n, spread_configuration)
    u = min_energy_velocities(q, goal, k).ravel()
    jac = jacobian(q, "inertial")
    xdot = k @ abstract_error(goal, x)
    assert np.allclose(jac @ u, xdot, rtol=1e-10, atol=1e-12 * np.abs(xdot).max())
    kernel = null_space(jac)
    assert kernel.shape[1] == 2 * n - 5  # docs/math.md section 5: null(J) has dimension 2N - 5
    assert np.abs(kernel.T @ u).max() <= 1e-10 * np.abs(u).max()


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("seed", SEEDS)
def test_kinetic_energy_of_nu_star(seed, n, spread_configuration):
    # 1/2 sum |nu_i*|^2 = 1/2 zeta^T D^-1 zeta (docs/math.md section 3)
    _, q, x, goal, k = _setup(seed, n, spread_configuration)
    zeta = commanded_zeta(x, goal, k)
    nu = min_energy_velocity_body(body_coordinates(q, x), x, zeta)
    s1, s2 = x[3], x[4]
    d_inv = np.array([n, n, (n - 1) * (s1 - s2) ** 2 / (s1 + s2), (n - 1) / (4 * s1),
                      (n - 1) / (4 * s2)])
    assert (nu * nu).sum() == pytest.approx(zeta @ (d_inv * zeta), rel=1e-10)


def test_commanded_zeta_is_gamma_transpose_k_error(rot):
    x = np.array([0.5, -1.0, 0.7, 1.2, 0.3])
    w = PAPER_K @ abstract_error(PAPER_GOAL, x)
    zeta = commanded_zeta(x, PAPER_GOAL, PAPER_K)
    assert np.allclose(zeta[:2], rot(x[2]).T @ w[:2])
    assert np.allclose(zeta[2:], w[2:])


# --- the convergence row a_i --------------------------------------------------------------

@pytest.mark.parametrize("kind", ["paper", "spd"])
@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("seed", SEEDS)
def test_per_robot_split_identity(seed, n, kind, fd_jacobian, spread_configuration, rot):
    # For any nu: sum_i a_i . nu_i = x~^T K xdot, xdot = J u, u_i = R(theta) nu_i (docs/math.md 5)
    rng, q, x, goal, k = _setup(seed, n, spread_configuration, kind)
    zeta = commanded_zeta(x, goal, k)
    a = convergence_rows(body_coordinates(q, x), x, zeta, n)
    err = abstract_error(goal, x)
    jac = fd_jacobian(q)
    for _ in range(5):
        nu = rng.normal(0, 1, (n, 2))
        u = nu @ rot(x[2]).T
        lhs = float(np.einsum("ij,ij->", a, nu))
        rhs = float(err @ k @ (jac @ u.ravel()))
        assert lhs == pytest.approx(rhs, rel=1e-7, abs=1e-9)


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("seed", SEEDS)
def test_sum_of_rows_at_nu_star_is_zeta_squared(seed, n, spread_configuration):
    _, q, x, goal, k = _setup(seed, n, spread_configuration)
    zeta = commanded_zeta(x, goal, k)
    p = body_coordinates(q, x)
    a = convergence_rows(p, x, zeta, n)
    nu = min_energy_velocity_body(p, x, zeta)
    total = float(np.einsum("ij,ij->", a, nu))
    assert total == pytest.approx(zeta @ zeta, rel=1e-10)
    w = k @ abstract_error(goal, x)
    assert total == pytest.approx(w @ w, rel=1e-10)  # |zeta| = |K x~|: Gamma is orthogonal


def test_lyapunov_is_half_error_k_error():
    x = np.array([0.1, 0.2, -1.2, 0.9, 0.4])
    g = PAPER_GOAL.copy()
    g[2] += math.pi  # the same ellipse: L must not see the pi
    e = abstract_error(PAPER_GOAL, x)
    assert lyapunov(x, g, PAPER_K) == pytest.approx(0.5 * e @ PAPER_K @ e, rel=1e-12)
    assert lyapunov(PAPER_GOAL, PAPER_GOAL, PAPER_K) == 0.0


# --- closed-form reference trajectory (docs/math.md section 7) -----------------------------------

def test_unconstrained_law_decays_exponentially():
    rng = np.random.default_rng(2024)
    q = rng.uniform(-1.5, 1.5, (20, 2))
    k = PAPER_K
    dt, steps = 1e-3, 4000
    e0 = abstract_error(PAPER_GOAL, abstract_state(q))
    # docs/math.md section 7 gives x~(0) for this draw
    assert np.allclose(e0, [3.006, 3.256, 0.867, 0.557, 0.361], atol=1e-3)
    rates = np.diag(k)
    worst = 0.0
    last_l = lyapunov(abstract_state(q), PAPER_GOAL, k)
    for step in range(1, steps + 1):
        q = q + dt * min_energy_velocities(q, PAPER_GOAL, k)
        x = abstract_state(q)
        e = abstract_error(PAPER_GOAL, x)
        ref = e0 * np.exp(-rates * step * dt)
        worst = max(worst, float((np.abs(e - ref) / np.abs(e0)).max()))
        cur_l = lyapunov(x, PAPER_GOAL, k)
        assert cur_l < last_l
        last_l = cur_l
    # Euler's own error is about k^2 dt / 2 in the rate, i.e. <= 2.7e-4 |x~_k(0)| (docs/math.md 7)
    assert worst <= 5e-4


# --- Proposition 1 is false (docs/math.md section 5) -------------------------------------------

@pytest.mark.parametrize("n", SIZES)
def test_proposition_1_counterexample(n, spread_configuration, rot):
    # zeta = (xi1, 0, 0, sigma1, 0): a_i . nu_i* = (xi1/N + 2 kappa x_i sigma1)
    # (xi1 + x_i sigma1/(2 s1)), negative for xi1 between the two roots.
    q = spread_configuration(np.random.default_rng(11), n)
    x = abstract_state(q)
    p = body_coordinates(q, x)
    i = int(np.argmax(np.abs(p[:, 0])))
    xi, s1, kappa, sigma1 = p[i, 0], x[3], 1.0 / (n - 1), 1.0
    r1, r2 = -2 * kappa * n * xi * sigma1, -xi * sigma1 / (2 * s1)
    xi1 = 0.5 * (r1 + r2)
    predicted = (xi1 / n + 2 * kappa * xi * sigma1) * (xi1 + xi * sigma1 / (2 * s1))
    assert predicted < 0
    zeta = np.array([xi1, 0.0, 0.0, sigma1, 0.0])
    a = convergence_rows(p, x, zeta, n)
    nu = min_energy_velocity_body(p, x, zeta)
    assert a[i] @ nu[i] == pytest.approx(predicted, rel=1e-10)
    assert np.einsum("ij,ij->", a, nu) == pytest.approx(zeta @ zeta, rel=1e-10)
    # The same through the public law: choose x_des so that Gamma^T K x~ = zeta.
    err = np.linalg.solve(PAPER_K, np.concatenate((rot(x[2]) @ zeta[:2], zeta[2:])))
    x_des = x + err
    assert np.allclose(commanded_zeta(x, x_des, PAPER_K), zeta, atol=1e-12)
    u = min_energy_velocities(q, x_des, PAPER_K)
    assert (rot(x[2]) @ a[i]) @ u[i] < 0


def test_nu_star_breaks_the_row_for_some_robots_in_random_trials(spread_configuration):
    violated = robots = 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        q = spread_configuration(rng, 20)
        goal = _random_goal(rng)
        x = abstract_state(q)
        zeta = commanded_zeta(x, goal, PAPER_K)
        p = body_coordinates(q, x)
        a = convergence_rows(p, x, zeta, 20)
        dots = np.einsum("ij,ij->i", a, min_energy_velocity_body(p, x, zeta))
        assert dots.sum() > 0  # only the sum has a guaranteed sign
        violated += int((dots < 0).sum())
        robots += dots.size
    assert violated > 0


# --- the control tick (swarm/core/tick.py) -----------------------------------------------------

ROBOT = RobotParams()
RECIPROCAL = ControlParams(safety="reciprocal")
PAPER_MODE = ControlParams(safety="paper")
BARRIER = ControlParams()  # the default
DT = 0.1


def _group(seed, n, spread_configuration, goal=PAPER_GOAL):
    """Reference points, axle poses with random headings, abstract state, goal."""
    rng = np.random.default_rng(seed)
    q = spread_configuration(rng, n)
    psi = rng.uniform(-np.pi, np.pi, n)
    poses = np.column_stack((q - ROBOT.offset_m * np.column_stack((np.cos(psi), np.sin(psi))),
                             psi))
    return rng, q, poses, abstract_state(q), normalize_goal(goal)


def _row(q_all, x, goal, i, n, rot):
    """Robot i's inertial convergence row, from convergence_rows."""
    zeta = commanded_zeta(x, goal, PAPER_K)
    p = body_coordinates(q_all[i:i + 1], x)
    return rot(x[2]) @ convergence_rows(p, x, zeta, n)[0]


def _in_limits(res) -> bool:
    return abs(res.v) <= ROBOT.v_max_mps + 1e-12 and \
        abs(res.omega) <= ROBOT.omega_max_radps + 1e-12


@pytest.mark.parametrize("seed", SEEDS)
def test_tick_without_neighbours_keeps_limits_and_the_convergence_row(seed,
                                                                      spread_configuration,
                                                                      rot):
    n = 20
    _, q, poses, x, goal = _group(seed, n, spread_configuration)
    qp = SafetyQP(RECIPROCAL.max_neighbours)
    assert np.allclose(reference_point(poses, ROBOT.offset_m), q)
    for i in range(n):
        res = control_tick(poses[i], x, n, goal, PAPER_K, NO_NEIGHBOURS, ROBOT, RECIPROCAL,
                           qp, DT)
        a = _row(q, x, goal, i, n, rot)
        assert _in_limits(res)
        assert res.mode == "run" and res.report.status == "solved"
        assert a @ res.u >= -1e-9 * np.hypot(*a)
        assert np.allclose(res.u, drive_to_velocity(res.v, res.omega, poses[i, 2],
                                                    ROBOT.offset_m), atol=1e-15)
        assert res.nu_star_violates == bool(a @ res.u_star < 0)
        assert res.convergence_value == pytest.approx(a @ res.u, abs=1e-15)
        assert np.allclose(res.u_star, min_energy_velocities(q, goal, PAPER_K)[i], atol=1e-12)
        assert np.allclose(rot(x[2]) @ res.nu, res.u, atol=1e-15)


def _departures(seed, spread_configuration, rot):
    """(tick u, expected u, u*, projected) for every robot whose expected answer is inside
    the speed set.

    A goal close to the current state keeps u* inside the speed set, so the QP's answer
    is u* where a . u* >= 0 and the projection onto a . u = 0 where it is not (Prop. 1).
    """
    n = 20
    rng, q, poses, x, _ = _group(seed, n, spread_configuration)
    goal = normalize_goal(x + rng.normal(0, 0.02, 5))
    qp = SafetyQP()
    out = []
    for i in range(n):
        res = control_tick(poses[i], x, n, goal, PAPER_K, NO_NEIGHBOURS, ROBOT, RECIPROCAL,
                           qp, DT)
        a = _row(q, x, goal, i, n, rot)
        projected = bool(a @ res.u_star < 0)
        target = res.u_star - (a @ res.u_star) / (a @ a) * a if projected else res.u_star
        rows, half = speed_set(poses[i, 2], ROBOT.v_max_mps, ROBOT.omega_max_radps,
                               ROBOT.offset_m)
        if np.all(np.abs(rows @ target) < half):
            out.append((res.u, target, res.u_star, projected))
    assert len(out) >= n // 2
    return out


def test_tick_departs_from_nu_star_only_as_the_rows_demand(spread_configuration, rot):
    """Where the convergence row cuts u* off, the answer is u*'s projection onto it."""
    got = [(u, target) for seed in SEEDS for u, target, _, projected in
           _departures(seed, spread_configuration, rot) if projected]
    assert got  # Proposition 1 fails for some robots (docs/math.md section 5)
    for u, target in got:
        assert np.allclose(u, target, atol=1e-6)


def test_tick_returns_nu_star_exactly_when_admissible(spread_configuration, rot):
    """Where u* meets the row, the QP hands back u* itself (no solver drift)."""
    n_free = 0
    for seed in SEEDS:
        for u, _, u_star, projected in _departures(seed, spread_configuration, rot):
            if not projected:
                assert np.allclose(u, u_star, atol=1e-7)
                n_free += 1
    assert n_free >= len(SEEDS)


def _neighbour(pos, vel, age=0.0, static=False):
    return Neighbours(np.array([1]), np.array([pos], dtype=float), np.array([vel], dtype=float),
                      np.array([age]), np.array([static]))


@pytest.mark.parametrize("dist", [0.52, 0.58])
@pytest.mark.parametrize("seed", SEEDS)
def test_tick_never_closes_on_an_approaching_neighbour(seed, dist, spread_configuration):
    # Put the neighbour straight along u*, inside epsilon, driving toward the robot.
    n = 20
    _, q, poses, x, goal = _group(seed, n, spread_configuration)
    qp = SafetyQP()
    for i in range(n):
        free = control_tick(poses[i], x, n, goal, PAPER_K, NO_NEIGHBOURS, ROBOT, RECIPROCAL,
                            qp, DT)
        direction = free.u_star / np.hypot(*free.u_star)
        qj = q[i] + dist * direction
        nb = _neighbour(qj, -0.2 * direction)
        res = control_tick(poses[i], x, n, goal, PAPER_K, nb, ROBOT, RECIPROCAL, qp, DT)
        assert (q[i] - qj) @ res.u >= -1e-9
        assert res.neighbours_in_range == 1 and res.report.safety_active == 1
        assert _in_limits(res)


def test_tick_backs_away_inside_the_footprint(spread_configuration):
    # Closer than 2 rho the row becomes n . u >= k (2 rho - d) (recovery, tick.py)
    n = 20
    _, q, poses, x, goal = _group(5, n, spread_configuration)
    qp = SafetyQP()
    d = 0.45
    for i in range(n):
        normal = np.array([math.cos(i), math.sin(i)])
        nb = _neighbour(q[i] - d * normal, (0.0, 0.0))
        res = control_tick(poses[i], x, n, goal, PAPER_K, nb, ROBOT, RECIPROCAL, qp, DT)
        assert normal @ res.u >= RECIPROCAL.recovery_gain * (2 * ROBOT.rho - d) - 1e-9


def test_safety_rows_activation_radius():
    # docs/math.md section 6, note (b): what a pair can close while a command runs, for
    # as long as the drive watchdog lets it
    run = RECIPROCAL.drive_watchdog_periods * DT
    reach = ROBOT.epsilon + 2 * ROBOT.top_speed_mps * run
    assert ROBOT.top_speed_mps >= ROBOT.v_max_mps
    q = np.array([1.0, -2.0])
    dists = np.array([0.3, ROBOT.epsilon, ROBOT.epsilon + 2 * ROBOT.v_max_mps * run,
                      reach - 1e-9, reach + 1e-9, 2.0, 50.0])
    ang = np.linspace(0, 2 * np.pi, dists.size, endpoint=False)
    pos = q + dists[:, None] * np.column_stack((np.cos(ang), np.sin(ang)))
    nb = Neighbours(np.arange(dists.size), pos, np.zeros_like(pos), np.zeros(dists.size),
                    np.zeros(dists.size, dtype=bool))
    normals, bounds, sel = safety_rows(q, nb, ROBOT, RECIPROCAL, DT)
    normals, bounds = np.array(normals), np.array(bounds)
    assert list(sel) == [0, 1, 2, 3]  # closest first, nothing beyond the radius
    expected = (q - pos[sel]) / dists[sel, None]
    assert np.allclose(normals, expected)
    assert np.allclose(np.hypot(normals[:, 0], normals[:, 1]), 1.0)
    # reciprocal: b = 0 outside 2 rho, the recovery term inside it
    assert bounds[0] == pytest.approx(RECIPROCAL.recovery_gain * (2 * ROBOT.rho - 0.3))
    assert np.all(bounds[1:] == 0.0)


def test_barrier_rows_let_a_pair_close_down_to_epsilon_and_push_apart_inside():
    assert BARRIER.safety == "barrier"
    alpha = barrier_rate(BARRIER, DT)
    assert alpha == BARRIER.barrier_rate == 4.0  # below 1 / (2 DT) = 5
    assert barrier_rate(BARRIER, 0.2) == pytest.approx(2.5)  # a slow robot: 1 / (2 dt)
    eps, top, apart = ROBOT.epsilon, ROBOT.top_speed_mps, ROBOT.offset_m * ROBOT.omega_max_radps
    reach = eps + top / alpha  # where the barrier can bind: b > -v_top
    q = np.zeros(2)
    dists = np.array([0.45, 0.55, 0.58, eps, 0.62, 0.65, reach - 1e-9, reach + 1e-9])
    pos = np.column_stack((dists, np.zeros_like(dists)))
    nb = Neighbours(np.arange(dists.size), pos, np.zeros_like(pos), np.zeros(dists.size),
                    np.zeros(dists.size, dtype=bool))
    normals, bounds, sel = safety_rows(q, nb, ROBOT, BARRIER, DT)
    assert list(sel) == list(range(dists.size - 1))  # nothing beyond the reach
    assert np.allclose(normals, [[-1.0, 0.0]] * len(sel))
    d = dists[:-1]
    expected = np.minimum(alpha * (eps - d), apart)
    inside = d < 2 * ROBOT.rho
    expected[inside] = np.maximum(expected[inside],
                                  BARRIER.recovery_gain * (2 * ROBOT.rho - d[inside]))
    assert np.allclose(bounds, expected)
    assert bounds[0] == bounds[1] == pytest.approx(apart)  # pushed apart, at l omega_max
    assert bounds[2] == pytest.approx(alpha * (eps - 0.58))
    assert bounds[3] == pytest.approx(0.0)  # at epsilon: no approach
    assert -top - 1e-9 <= bounds[-1] < -top + 1e-6  # at the reach it cannot bind
    # stale: the safety distance grows by what the neighbour may have moved unseen
    stale = Neighbours([1], [(0.7, 0.0)], [(0.0, 0.0)], [0.1], [False])
    _, b, _ = safety_rows(q, stale, ROBOT, BARRIER, DT)
    assert b[0] == pytest.approx(alpha * (eps + top * 0.1 - 0.7))


def test_a_barrier_tick_closes_on_a_pair_only_as_fast_as_the_barrier_lets_it(
        spread_configuration):
    n = 20
    _, q, poses, x, goal = _group(3, n, spread_configuration)
    qp = SafetyQP()
    alpha = barrier_rate(BARRIER, DT)
    for i in range(n):
        free = control_tick(poses[i], x, n, goal, PAPER_K, NO_NEIGHBOURS, ROBOT, BARRIER, qp,
                            DT)
        direction = free.u_star / np.hypot(*free.u_star)
        for dist in (0.58, 0.62, 0.66):
            qj = q[i] + dist * direction
            res = control_tick(poses[i], x, n, goal, PAPER_K, _neighbour(qj, (0.0, 0.0)),
                               ROBOT, BARRIER, qp, DT)
            closing = -((q[i] - qj) / dist) @ res.u
            assert closing <= alpha * (dist - ROBOT.epsilon) + 1e-7
            assert _in_limits(res)


def test_safety_rows_paper_mode_uses_the_neighbour_velocity():
    q = np.zeros(2)
    nb = _neighbour((0.55, 0.0), (-0.2, 0.1))
    normals, bounds, _ = safety_rows(q, nb, ROBOT, PAPER_MODE, DT)
    assert np.allclose(normals, [[-1.0, 0.0]])
    assert bounds[0] == pytest.approx(np.array(normals[0]) @ np.array([-0.2, 0.1]))
    _, bounds_r, _ = safety_rows(q, nb, ROBOT, RECIPROCAL, DT)
    assert bounds_r[0] == 0.0


def test_safety_rows_extrapolate_by_age():
    q = np.zeros(2)
    pos, vel = np.array([0.5, 0.0]), np.array([0.0, 0.3])
    n0, _, _ = safety_rows(q, _neighbour(pos, vel, age=0.0), ROBOT, RECIPROCAL, DT)
    assert np.allclose(n0, [[-1.0, 0.0]])
    n1, b1, _ = safety_rows(q, _neighbour(pos, vel, age=0.5), ROBOT, RECIPROCAL, DT)
    eff = pos + 0.5 * vel
    assert np.allclose(n1[0], -eff / np.hypot(*eff))
    # the age also grows the required separation by what the neighbour may have moved
    margin = ROBOT.top_speed_mps * 0.5
    assert b1[0] == pytest.approx(max(0.0, 2 * ROBOT.rho + margin - np.hypot(*eff)))
    # ages are capped
    cap = RECIPROCAL.max_extrapolation_s
    n_cap, _, _ = safety_rows(q, _neighbour(pos, vel, age=cap), ROBOT, RECIPROCAL, DT)
    n_big, _, _ = safety_rows(q, _neighbour(pos, vel, age=cap + 5.0), ROBOT, RECIPROCAL, DT)
    assert np.allclose(n_cap, n_big)
    # a static body is not extrapolated
    n_st, _, _ = safety_rows(q, _neighbour(pos, vel, age=0.5, static=True), ROBOT, RECIPROCAL,
                             DT)
    assert np.allclose(n_st, [[-1.0, 0.0]])


def test_extrapolation_brings_a_far_neighbour_into_range():
    # 1.0 m away (out of range when fresh) but seen 1 s ago driving toward us at 0.3 m/s
    q = np.zeros(2)
    pos, vel = np.array([1.0, 0.0]), np.array([-0.3, 0.0])
    _, _, sel = safety_rows(q, _neighbour(pos, vel, age=0.0), ROBOT, RECIPROCAL, DT)
    assert len(sel) == 0
    _, _, sel = safety_rows(q, _neighbour(pos, vel, age=1.0), ROBOT, RECIPROCAL, DT)
    assert len(sel) == 1
    # driving away, the same age leaves it out of range
    _, _, sel = safety_rows(q, _neighbour(pos, -vel, age=1.0), ROBOT, RECIPROCAL, DT)
    assert len(sel) == 0


def test_stop_tick_is_a_zero_command():
    res = stop_tick("watchdog")
    assert res.v == 0.0 and res.omega == 0.0 and np.all(res.u == 0.0)
    assert res.mode == "watchdog"
