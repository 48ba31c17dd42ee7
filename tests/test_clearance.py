"""Clearance in the null space of the abstraction map (docs/math.md section 6, "Clearance";
swarm/core/clearance.py and the tick's nominal in swarm/core/tick.py).

The pushes apart of a group's close pairs, with their abstract velocity taken out, move
no abstract state to first order and descend the clearance potential: checked against a
finite-difference Jacobian, and along a simulated null-space flow.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import spread_configuration_of

from swarm.core.abstraction import abstract_state, body_coordinates, in_guard_band
from swarm.core.clearance import (
    clearance_potential,
    clearance_push,
    pushes,
    stress_tensor,
    stress_zeta,
)
from swarm.core.control import min_energy_velocity_body
from swarm.core.params import ControlParams, RobotParams, clearance_reach
from swarm.core.qp import SafetyQP
from swarm.core.tick import Neighbours, control_tick

GAIN, REACH = 1.0, 1.3
SEEDS = range(6)


def _fd_jacobian(q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """d x / d q (5, 2N) by central differences, theta's column wrapped."""
    flat = q.reshape(-1)
    cols = []
    for k in range(flat.size):
        a, b = flat.copy(), flat.copy()
        a[k] += h
        b[k] -= h
        d = abstract_state(a.reshape(-1, 2)) - abstract_state(b.reshape(-1, 2))
        d[2] = (d[2] + math.pi / 2) % math.pi - math.pi / 2
        cols.append(d / (2 * h))
    return np.array(cols).T


def _tight(seed: int, n: int) -> np.ndarray:
    """n points spread over a small square, so that many pairs are within REACH."""
    return spread_configuration_of(np.random.default_rng(seed), n, half=0.9)


@pytest.mark.parametrize("n", [4, 7, 20])
@pytest.mark.parametrize("seed", SEEDS)
def test_the_stress_is_the_sum_of_each_robots_half_of_its_pairs(seed, n):
    q = _tight(seed, n)
    halves = np.zeros(3)
    r = np.zeros((n, 2))
    for i in range(n):
        others = [j for j in range(n) if j != i]
        rx, ry, half = clearance_push(q[i, 0], q[i, 1], q[others], [0] * len(others),
                                      [False] * len(others), 0, GAIN, REACH)
        halves += half
        r[i] = (rx, ry)
    assert np.allclose(halves, stress_tensor(q, GAIN, REACH), atol=1e-12)
    assert np.allclose(r, pushes(q, GAIN, REACH), atol=1e-12)
    assert np.allclose(r.sum(axis=0), 0.0, atol=1e-12)  # antisymmetric: no centroid motion


@pytest.mark.parametrize("n", [4, 7, 20])
@pytest.mark.parametrize("seed", SEEDS)
def test_the_stress_gives_the_abstract_velocity_of_the_pushes(seed, n):
    q = _tight(seed, n)
    x = abstract_state(q)
    r = pushes(q, GAIN, REACH)
    xdot = _fd_jacobian(q) @ r.reshape(-1)  # what the pushes do to x, to first order
    xi3, s1, s2 = stress_zeta(stress_tensor(q, GAIN, REACH), x, n, False)
    assert np.allclose(xdot, [0.0, 0.0, xi3, s1, s2], atol=1e-6 * (1 + np.abs(xdot).max()))


@pytest.mark.parametrize("n", [4, 20])
@pytest.mark.parametrize("seed", SEEDS)
def test_pushes_with_their_abstract_velocity_taken_out_move_no_abstract_state(seed, n):
    q = _tight(seed, n)
    x = abstract_state(q)
    zr = np.array([0.0, 0.0, *stress_zeta(stress_tensor(q, GAIN, REACH), x, n, False)])
    c, s = math.cos(x[2]), math.sin(x[2])
    rot = np.array([[c, -s], [s, c]])
    comp = min_energy_velocity_body(body_coordinates(q, x), x, zr) @ rot.T  # J^+ zeta_r
    null = pushes(q, GAIN, REACH) - comp
    assert np.abs(_fd_jacobian(q) @ null.reshape(-1)).max() < 1e-7
    assert np.abs(null).max() > 1e-3  # and they do move the robots


def test_in_the_guard_band_the_pushes_turn_nothing():
    q = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])  # s1 = s2
    x = abstract_state(q)
    assert in_guard_band(x[3], x[4])
    xi3, _, _ = stress_zeta(stress_tensor(q, GAIN, 2.0), x, 4, True)
    assert xi3 == 0.0


def test_bodies_and_other_groups_do_not_push():
    pos = [(0.5, 0.0), (0.0, 0.5), (-0.5, 0.0)]
    rx, ry, half = clearance_push(0.0, 0.0, pos, [0, 1, 0], [False, False, True], 0,
                                  GAIN, REACH)
    assert (rx, ry) == pytest.approx((-GAIN * (REACH - 0.5), 0.0))  # the first one only
    assert half == pytest.approx((0.5 * GAIN * (REACH - 0.5) * 0.5, 0.0, 0.0))
    assert clearance_push(0.0, 0.0, pos, [0, 0, 0], [False] * 3, 0, 0.0, REACH)[:2] == (0, 0)


@pytest.mark.parametrize("seed", range(4))
def test_the_null_space_flow_spreads_the_group_and_keeps_its_abstract_state(seed):
    # the paper-4 goal's fibre: start tight, follow the pushes' null-space part alone
    rng = np.random.default_rng(seed)
    q = rng.normal(0.0, 0.3, (4, 2)) + 2.0
    x0 = abstract_state(q)
    phi0 = clearance_potential(q, GAIN, REACH)
    dmin0 = min(np.hypot(*(q[i] - q[j])) for i in range(4) for j in range(i + 1, 4))
    last = phi0
    for _ in range(3000):
        x = abstract_state(q)
        zr = np.array([0.0, 0.0, *stress_zeta(stress_tensor(q, GAIN, REACH), x, 4, False)])
        c, s = math.cos(x[2]), math.sin(x[2])
        comp = min_energy_velocity_body(body_coordinates(q, x), x, zr) @ np.array(
            [[c, s], [-s, c]])
        q = q + 0.002 * (pushes(q, GAIN, REACH) - comp)
        phi = clearance_potential(q, GAIN, REACH)
        assert phi <= last + 1e-9  # a gradient flow: the potential never rises
        last = phi
    x1 = abstract_state(q)
    assert np.allclose(x1[:2], x0[:2], atol=1e-9) and abs(x1[2] - x0[2]) < 1e-3
    assert np.allclose(x1[3:], x0[3:], rtol=1e-2)  # Euler steps drift at second order
    dmin1 = min(np.hypot(*(q[i] - q[j])) for i in range(4) for j in range(i + 1, 4))
    assert last < phi0 and dmin1 > dmin0


def test_the_tick_adds_the_null_space_push_to_the_min_energy_law():
    robot = RobotParams()
    control = ControlParams()
    reach = clearance_reach(robot, control)
    q = _tight(3, 7)
    x = abstract_state(q)
    goal = x + np.array([0.05, -0.03, 0.02, 0.04, -0.02])
    k = control.gain_matrix()
    stress = stress_tensor(q, control.clearance_gain, reach)
    r = pushes(q, control.clearance_gain, reach)
    for i in range(7):
        others = [j for j in range(7) if j != i]
        psi = 0.3 * i
        pose = np.array([q[i, 0] - robot.offset_m * math.cos(psi),
                         q[i, 1] - robot.offset_m * math.sin(psi), psi])
        nb = Neighbours(others, q[others], np.zeros((6, 2)), np.zeros(6), np.zeros(6, bool),
                        [0] * 6)
        without = control_tick(pose, x, 7, goal, k, nb, robot, control, SafetyQP(), 0.1)
        with_ = control_tick(pose, x, 7, goal, k, nb, robot, control, SafetyQP(), 0.1,
                             stress=stress)
        c, s = math.cos(x[2]), math.sin(x[2])
        zr = np.array([0.0, 0.0, *stress_zeta(stress, x, 7, False)])
        comp = min_energy_velocity_body(body_coordinates(q, x)[i:i + 1], x, zr)[0]
        expected = without.u_star + r[i] - np.array([[c, -s], [s, c]]) @ comp
        assert np.allclose(with_.u_star, expected, atol=1e-12)
        assert with_.own_stress == pytest.approx(
            clearance_push(q[i, 0], q[i, 1], q[others], [0] * 6, [False] * 6, 0,
                           control.clearance_gain, reach)[2])


@pytest.mark.parametrize("n", [64, 300, 1200])
def test_grid_pairs_hold_every_close_pair_and_give_the_all_pairs_sums(n, monkeypatch):
    """A large group's close pairs come from a grid (O(N)): every pair closer than the
    reach is among them, each once with i < j, and the stress, the pushes and the
    potential are those of all pairs."""
    import swarm.core.clearance as cl

    rng = np.random.default_rng(n)
    q = rng.uniform(-0.4 * np.sqrt(n), 0.4 * np.sqrt(n), (n, 2))
    i, j = cl.close_pairs(q, 0.9)
    got = set(zip(i.tolist(), j.tolist(), strict=True))
    assert len(got) == len(i) and bool(np.all(i < j))
    ti, tj = np.triu_indices(n, 1)
    close = np.hypot(*(q[ti] - q[tj]).T) < 0.9
    assert set(zip(ti[close].tolist(), tj[close].tolist(), strict=True)) <= got
    grid = (cl.stress_tensor(q, 1.5, 0.9), cl.pushes(q, 1.5, 0.9),
            cl.clearance_potential(q, 1.5, 0.9))
    monkeypatch.setattr(cl, "GRID_PAIRS_FROM", 10**9)  # every pair
    every = (cl.stress_tensor(q, 1.5, 0.9), cl.pushes(q, 1.5, 0.9),
             cl.clearance_potential(q, 1.5, 0.9))
    for a, b in zip(grid, every, strict=True):
        assert np.allclose(a, b, rtol=1e-12, atol=1e-12)
