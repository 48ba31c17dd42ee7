"""Tests of swarm.mission.planning: energy metric, admissibility and the lattice planner.

docs/math.md section 9 (metric, potential, edge cost, planning).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarm.core.abstraction import abstract_state
from swarm.mission.planning import (
    Lattice,
    admissible_states,
    edge_cost,
    ellipse_clear,
    kinetic_energy,
    plan,
    plot_plan,
    potential,
    potential_rate,
    potential_reference,
    potential_shifted,
)

N, EPS, RHO = 7, 0.6, 0.25


def rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


def random_state(rng: np.random.Generator) -> np.ndarray:
    s = np.sort(rng.uniform(0.05, 4.0, size=2))[::-1]
    return np.array([*rng.uniform(-5, 5, size=2), rng.uniform(-math.pi / 2, math.pi / 2), *s])


# --------------------------------------------------------------------------- energy


def test_kinetic_energy_known_numbers() -> None:
    s = np.array([2.0, 1.0])
    # 1/2 [7 (1 + 4) + 6 * 3 * 0.25 + 0.5 (9 + 16)]
    t = kinetic_energy(s, np.array([1.0, 2.0, 0.5, 3.0, 4.0]), 7, 0.5)
    assert t == pytest.approx(0.5 * (35.0 + 4.5 + 12.5))
    assert kinetic_energy(s, np.zeros(5), 7, 0.5) == 0.0


@pytest.mark.parametrize("seed", range(5))
def test_kinetic_energy_of_rigid_motion_is_robots_kinetic_energy(seed: int) -> None:
    # For a rigid translation v plus rotation omega about the centroid, the robots'
    # kinetic energy 1/2 sum |u_i|^2 (unit masses) equals T with m = N and
    # I11 + I22 = (N-1)(s1 + s2) (docs/math.md section 9).
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 20))
    q = rng.normal(size=(n, 2)) * rng.uniform(0.5, 3.0, size=2)
    x = abstract_state(q)
    v = rng.normal(size=2)
    omega = float(rng.normal())
    d = q - x[:2]
    u = v + omega * np.c_[-d[:, 1], d[:, 0]]
    robots = 0.5 * float(np.sum(u * u))
    zeta = np.array([*v, omega, 0.0, 0.0])  # |xi12| = |mudot|, so no rotation is needed
    assert kinetic_energy(x[3:], zeta, n, 1.0) == pytest.approx(robots, rel=1e-12)


def test_potential_zero_at_reference_and_negative_beyond() -> None:
    r0 = N * EPS / 2
    for gamma in (1.5, 2.0, 3.0):
        assert potential(np.array([r0**2, r0**2]), N, EPS, 1.0, gamma) == pytest.approx(
            0.0, abs=1e-12
        )
        # s1 s2 = r0^4 with an elongated shape is on the zero level too.
        assert potential(np.array([2 * r0**2, r0**2 / 2]), N, EPS, 1.0, gamma) == pytest.approx(
            0.0, abs=1e-12
        )
        assert potential(np.array([4 * r0**2, r0**2]), N, EPS, 1.0, gamma) < 0.0
        assert potential(np.array([0.1, 0.1]), N, EPS, 1.0, gamma) > 0.0
    # Explicit r0 overrides N eps / 2.
    assert potential(np.array([1.0, 1.0]), N, EPS, 2.0, 3.0, r0=1.0) == pytest.approx(0.0)


def test_shifted_potential_is_v_plus_constant_and_ignores_r0() -> None:
    s = np.array([1.5, 0.4])
    beta, gamma = 2.0, 2.5
    for r0 in (0.5, 1.0, 5.0):
        v = potential(s, N, EPS, beta, gamma, r0=r0)
        vp = potential_shifted(s, N, EPS, beta, gamma, r0=r0)
        assert vp == pytest.approx(v + beta * r0 ** (-2 * (gamma - 1)))
        assert vp == pytest.approx(beta * (s[0] * s[1]) ** (-(gamma - 1) / 2))


def test_reference_potential_shape() -> None:
    beta, gamma, r0 = 1.0, 3.0, 1.0
    floor = beta * r0 ** (-2 * (gamma - 1))

    def ref(s1: float, s2: float) -> float:
        return potential_reference(np.array([s1, s2]), N, EPS, beta, gamma, r0=r0)

    # Smaller than the reference: exactly V+; at the reference: the floor; larger:
    # V+ mirrored about the floor, so it rises again but stays below 2 * floor.
    assert ref(0.5, 0.5) == pytest.approx(potential_shifted(np.array([0.5, 0.5]), N, EPS, 1, 3))
    assert ref(1.0, 1.0) == pytest.approx(floor)
    assert ref(2.0, 0.5) == pytest.approx(floor)
    assert floor < ref(1.5, 1.5) < ref(3.0, 3.0) < 2 * floor
    grid = np.linspace(0.1, 5.0, 60)
    vals = [ref(a, b) for a in grid for b in grid if a >= b]
    assert min(vals) >= floor - 1e-12
    # It depends on r0, unlike V+.
    assert ref(4.0, 4.0) != pytest.approx(
        potential_reference(np.array([4.0, 4.0]), N, EPS, beta, gamma, r0=5.0)
    )
    assert potential_rate(np.array([4.0, 4.0]), N, EPS, beta, gamma, 1.0, "shifted") == (
        pytest.approx(potential_shifted(np.array([4.0, 4.0]), N, EPS, beta, gamma))
    )


def test_edge_cost_known_numbers() -> None:
    xa = np.array([0.0, 0.0, 0.0, 1.0, 0.5])
    xb = np.array([1.0, 2.0, 0.2, 2.0, 0.5])
    n, alpha, beta, gamma = 4, 2.0, 3.0, 2.0
    sbar = np.array([1.5, 0.5])
    a = 0.5 * (n * 5.0 + (n - 1) * 2.0 * 0.04 + alpha * 1.0)
    vplus = beta / math.sqrt(sbar[0] * sbar[1])
    assert edge_cost(xa, xb, n, alpha, beta, gamma) == pytest.approx(2 * math.sqrt(a * vplus))
    assert edge_cost(xa, xb, n, alpha, beta, gamma, dt=0.5) == pytest.approx(a / 0.5 + vplus * 0.5)
    # The time-free form is the best choice of dt.
    dts = np.linspace(0.05, 5.0, 500)
    best = min(edge_cost(xa, xb, n, alpha, beta, gamma, dt=float(t)) for t in dts)
    assert edge_cost(xa, xb, n, alpha, beta, gamma) <= best + 1e-12
    assert best == pytest.approx(edge_cost(xa, xb, n, alpha, beta, gamma), rel=1e-3)


@pytest.mark.parametrize("seed", range(10))
@pytest.mark.parametrize("dt", [None, 0.7])
@pytest.mark.parametrize("kind", ["shifted", "reference"])
def test_edge_cost_symmetric_and_non_negative(seed: int, dt: float | None, kind: str) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(20):
        xa, xb = random_state(rng), random_state(rng)
        c_ab = edge_cost(xa, xb, N, 1.0, 1.0, 2.0, dt, potential_kind=kind, r0=2.0)
        c_ba = edge_cost(xb, xa, N, 1.0, 1.0, 2.0, dt, potential_kind=kind, r0=2.0)
        assert c_ab == pytest.approx(c_ba, rel=1e-12)
        assert c_ab > 0.0
        # Turning by pi is no motion at all.
        xc = xb.copy()
        xc[2] += math.pi
        assert edge_cost(xa, xc, N, 1.0, 1.0, 2.0, dt, potential_kind=kind, r0=2.0) == (
            pytest.approx(c_ab, rel=1e-9)
        )


def test_edge_cost_zero_for_identical_states_time_free() -> None:
    x = np.array([1.0, 2.0, 0.3, 1.0, 0.5])
    assert edge_cost(x, x, N, 1.0, 1.0, 2.0) == 0.0
    assert edge_cost(x, x, N, 1.0, 1.0, 2.0, potential_kind="reference", r0=1.0) == 0.0


def test_edge_cost_wraps_theta() -> None:
    s = [1.0, 0.5]
    across = edge_cost(
        np.array([0, 0, math.pi / 2 - 0.01, *s]),
        np.array([0, 0, -math.pi / 2 + 0.01, *s]),
        N,
        1.0,
        1.0,
        2.0,
    )
    small = edge_cost(np.array([0, 0, 0.0, *s]), np.array([0, 0, 0.02, *s]), N, 1.0, 1.0, 2.0)
    large = edge_cost(np.array([0, 0, -1.0, *s]), np.array([0, 0, 1.0, *s]), N, 1.0, 1.0, 2.0)
    assert across == pytest.approx(small, rel=1e-9)
    assert across < large / 50


def test_edge_cost_rejects_bad_input() -> None:
    x = np.array([0.0, 0.0, 0.0, 1.0, 0.5])
    with pytest.raises(ValueError):
        edge_cost(x, x[:4], N, 1.0, 1.0, 2.0)
    with pytest.raises(ValueError):
        edge_cost(x, x, N, 1.0, 1.0, 2.0, dt=0.0)
    with pytest.raises(ValueError):
        edge_cost(x, x, N, 1.0, 1.0, 2.0, potential_kind="reference")  # needs r0
    with pytest.raises(ValueError):
        edge_cost(x, np.array([0.0, 0.0, 0.0, 1.0, -0.5]), N, 1.0, 1.0, 2.0)


# --------------------------------------------------------------------------- admissibility


def test_ellipse_clear_hand_made_cases() -> None:
    square = [rect(4, 6, -1, 1)]
    round_ = np.array([0.0, 0.0, 0.0, 1.0, 1.0])  # semi-axes 1.25
    assert ellipse_clear(round_, square, 1.0, RHO)
    # Centre 2 m from the square's face: clear; 1 m: overlapping.
    assert ellipse_clear(np.array([2.0, 0.0, 0.0, 1.0, 1.0]), square, 1.0, RHO)
    assert not ellipse_clear(np.array([3.0, 0.0, 0.0, 1.0, 1.0]), square, 1.0, RHO)
    # Ellipse wholly inside a big polygon: no edge is near, but it is inside.
    big = [rect(-10, 10, -10, 10)]
    assert not ellipse_clear(round_, big, 1.0, RHO)
    # A rounder k_sigma grows the ellipse into the square.
    assert not ellipse_clear(np.array([2.0, 0.0, 0.0, 1.0, 1.0]), square, 2.0, RHO)
    assert ellipse_clear(round_, [], 1.0, RHO)


def test_ellipse_clear_elongated_passes_corridor_round_does_not() -> None:
    walls = [rect(-2, 2, 0.8, 3), rect(-2, 2, -3, -0.8)]  # corridor 1.6 m wide along x
    assert not ellipse_clear(np.array([0.0, 0.0, 0.0, 0.5, 0.5]), walls, 1.0, RHO)
    long_thin = np.array([0.0, 0.0, 0.0, 2.0, 0.2])  # semi-axes 1.66 x 0.70
    assert ellipse_clear(long_thin, walls, 1.0, RHO)
    # The same ellipse across the corridor hits the walls.
    assert not ellipse_clear(np.array([0.0, 0.0, math.pi / 2, 2.0, 0.2]), walls, 1.0, RHO)
    assert not ellipse_clear(np.array([0.0, 0.0, 0.6, 2.0, 0.2]), walls, 1.0, RHO)


def test_ellipse_clear_non_convex_polygon() -> None:
    # A U-shaped obstacle: an ellipse inside the notch is clear, one on an arm is not.
    u_shape = [np.array([[0, 0], [6, 0], [6, 6], [4, 6], [4, 2], [2, 2], [2, 6], [0, 6]], float)]
    assert ellipse_clear(np.array([3.0, 4.5, math.pi / 2, 0.5, 0.2]), u_shape, 1.0, 0.1)
    assert not ellipse_clear(np.array([1.0, 4.5, 0.0, 0.1, 0.1]), u_shape, 1.0, 0.1)
    assert not ellipse_clear(np.array([3.0, 4.5, 0.0, 1.0, 0.2]), u_shape, 1.0, 0.1)


def test_ellipse_clear_bounds() -> None:
    x = np.array([0.0, 0.0, 0.0, 1.0, 0.25])  # semi-axes 1.25 x 0.75
    assert ellipse_clear(x, [], 1.0, RHO, bounds=(-1.3, 1.3, -0.8, 0.8))
    assert not ellipse_clear(x, [], 1.0, RHO, bounds=(-1.2, 1.3, -0.8, 0.8))
    assert not ellipse_clear(x, [], 1.0, RHO, bounds=(-1.3, 1.3, -0.7, 0.8))
    turned = x.copy()
    turned[2] = math.pi / 2
    assert ellipse_clear(turned, [], 1.0, RHO, bounds=(-0.8, 0.8, -1.3, 1.3))


@pytest.mark.parametrize("seed", range(4))
def test_admissible_states_matches_dense_sampling(seed: int) -> None:
    # Brute force: the grown ellipse meets the polygon iff some polygon point lies in
    # it (dense samples of the boundary) or the centre is inside the polygon.
    rng = np.random.default_rng(seed)
    k_sigma, rho = 1.5, 0.2
    polys = []
    for _ in range(3):
        angles = np.sort(rng.uniform(0, 2 * math.pi, size=int(rng.integers(3, 7))))
        centre = rng.uniform(-4, 4, size=2)
        radius = rng.uniform(0.5, 2.0)
        polys.append(centre + radius * np.c_[np.cos(angles), np.sin(angles)])
    states = np.array([random_state(rng) for _ in range(400)])
    got = admissible_states(states, polys, k_sigma, rho)
    t = np.linspace(0, 1, 400, endpoint=False)[:, None, None]
    boundary = np.concatenate(
        [(p + t * (np.roll(p, -1, axis=0) - p)).reshape(-1, 2) for p in polys]
    )
    checked = 0
    for x, ok in zip(states, got, strict=True):
        a = k_sigma * math.sqrt(x[3]) + rho
        b = k_sigma * math.sqrt(x[4]) + rho
        c, s = math.cos(x[2]), math.sin(x[2])
        d = boundary - x[:2]
        u = (c * d[:, 0] + s * d[:, 1]) / a
        v = (-s * d[:, 0] + c * d[:, 1]) / b
        r = float(np.min(np.hypot(u, v)))
        centre_inside = any(_inside(x[:2], p) for p in polys)
        if abs(r - 1.0) < 0.02:
            continue  # too close to tangent for the sampling to decide
        checked += 1
        assert ok == (r > 1.0 and not centre_inside)
    assert checked > 300


def _inside(point: np.ndarray, poly: np.ndarray) -> bool:
    from matplotlib.path import Path as MplPath

    return bool(MplPath(poly).contains_point(point))


# --------------------------------------------------------------------------- lattice


def test_lattice_neighbours_and_nearest() -> None:
    lat = Lattice.regular((0, 4), (0, 3), 1.0, 4, [2.0, 3.0, 4.0], [0.5, 1.0, 1.5])
    assert lat.shape == (5, 4, 4, 3, 3)
    interior = int(np.ravel_multi_index((2, 1, 2, 1, 1), lat.shape))
    assert lat.neighbours(interior).size == 14  # 10 axis steps + 4 diagonals
    # theta index 0 (-pi/2) and index 3 (pi/4) are neighbours: theta wraps mod pi.
    edge = int(np.ravel_multi_index((2, 1, 0, 1, 1), lat.shape))
    wrapped = int(np.ravel_multi_index((2, 1, 3, 1, 1), lat.shape))
    assert wrapped in lat.neighbours(edge)
    assert lat.state(lat.nearest(np.array([1.9, 2.2, 1.5, 2.9, 0.6]))).tolist() == (
        pytest.approx([2.0, 2.0, -math.pi / 2, 3.0, 0.5])
    )
    # No diagonal moves when switched off.
    flat = Lattice.regular((0, 4), (0, 3), 1.0, 4, [2.0, 3.0, 4.0], [0.5, 1.0, 1.5], False)
    assert flat.neighbours(interior).size == 10


def test_lattice_keeps_s1_at_least_s2() -> None:
    lat = Lattice.regular((0, 1), (0, 1), 1.0, 2, [0.5, 1.0, 2.0])
    coords = lat.coordinates()
    assert np.all(coords[lat.valid(), 3] >= coords[lat.valid(), 4])
    assert int(lat.valid().sum()) == 4 * 2 * 6
    s_of = coords[:, 3:]
    for src, dst in lat.moves():
        assert np.all(s_of[src, 0] >= s_of[src, 1])
        assert np.all(s_of[dst, 0] >= s_of[dst, 1])
    # The nearest valid node to an s1 < s2 request keeps s1 >= s2.
    x = lat.state(lat.nearest(np.array([0.0, 0.0, 0.0, 0.5, 1.9])))
    assert x[3] >= x[4]


# --------------------------------------------------------------------------- planning


WALL_OBS = [rect(4.5, 5.5, -1.0, 7.0)]  # a wall from the bottom, gap above y = 7
WALL_BOUNDS = (-1.0, 11.0, -1.0, 11.0)
WALL_LATTICE = Lattice.regular((0, 10), (0, 10), 1.0, 4, [0.1, 0.3, 0.6])
PARAMS = dict(n=N, eps=EPS, alpha=1.0, beta=1.0, gamma=2.0)


def assert_valid_path(result, lattice: Lattice, obstacles, bounds, k_sigma=1.0, rho=RHO) -> None:
    assert result.found, result.reason
    w = result.waypoints
    assert np.all(admissible_states(w, obstacles, k_sigma, rho, bounds))
    assert np.array_equal(w[0], result.start)
    assert np.array_equal(w[-1], result.goal)
    # The lattice path moves between lattice neighbours.
    path = result.lattice_path
    for a, b in zip(path[:-1], path[1:], strict=True):
        assert b in lattice.neighbours(int(a))
    assert 0.0 < result.cost < math.inf


def test_plan_goes_around_a_wall() -> None:
    start = np.array([1.0, 1.0, 0.0, 0.3, 0.1])
    goal = np.array([9.0, 1.0, 0.0, 0.3, 0.1])
    res = plan(start, goal, WALL_OBS, WALL_LATTICE, bounds=WALL_BOUNDS, **PARAMS)
    assert_valid_path(res, WALL_LATTICE, WALL_OBS, WALL_BOUNDS)
    assert np.array_equal(res.waypoints[0], start)
    assert np.array_equal(res.waypoints[-1], goal)
    assert res.waypoints[:, 1].max() >= 7.5  # it must climb over the wall's end
    n, alpha, beta, gamma = N, 1.0, 1.0, 2.0
    summed = sum(
        edge_cost(a, b, n, alpha, beta, gamma, potential_kind="reference", r0=N * EPS / 2)
        for a, b in zip(res.waypoints[:-1], res.waypoints[1:], strict=True)
    )
    assert res.cost == pytest.approx(summed, rel=1e-9)
    assert res.nodes_expanded > 0 and res.search_time_s >= 0.0


@pytest.mark.parametrize("kind", ["reference", "shifted"])
@pytest.mark.parametrize("dt", [None, 1.0])
def test_astar_matches_dijkstra(kind: str, dt: float | None) -> None:
    start = np.array([1.0, 1.0, 0.0, 0.3, 0.1])
    goal = np.array([9.0, 2.0, 0.5, 0.6, 0.3])
    kw = dict(bounds=WALL_BOUNDS, potential_kind=kind, dt=dt, **PARAMS)
    astar = plan(start, goal, WALL_OBS, WALL_LATTICE, **kw)
    dijkstra = plan(start, goal, WALL_OBS, WALL_LATTICE, heuristic=False, **kw)
    assert astar.found and dijkstra.found
    assert astar.cost == pytest.approx(dijkstra.cost, rel=1e-9)
    assert astar.nodes_expanded <= dijkstra.nodes_expanded


def test_plan_without_path_when_goal_enclosed() -> None:
    box = [
        rect(6.5, 10.5, 6.5, 7.0),
        rect(6.5, 10.5, 10.0, 10.5),
        rect(6.5, 7.0, 6.5, 10.5),
        rect(10.0, 10.5, 6.5, 10.5),
    ]
    lat = Lattice.regular((0, 12), (0, 12), 1.0, 4, [0.1, 0.3])
    start = np.array([1.0, 1.0, 0.0, 0.1, 0.1])
    goal = np.array([8.5, 8.5, 0.0, 0.1, 0.1])
    assert ellipse_clear(goal, box, 1.0, RHO)
    res = plan(start, goal, box, lat, **PARAMS)
    assert not res.found
    assert "no admissible path" in res.reason
    assert res.waypoints.shape == (0, 5)
    assert math.isinf(res.cost)
    assert res.nodes_expanded > 100  # it searched the reachable part before giving up


def test_plan_reports_inadmissible_goal() -> None:
    start = np.array([1.0, 1.0, 0.0, 0.3, 0.1])
    goal = np.array([5.0, 3.0, 0.0, 0.3, 0.1])  # inside the wall
    res = plan(start, goal, WALL_OBS, WALL_LATTICE, bounds=WALL_BOUNDS, **PARAMS)
    assert not res.found
    assert "goal" in res.reason


def test_plan_rejects_bad_parameters() -> None:
    x = np.array([1.0, 1.0, 0.0, 0.3, 0.1])
    with pytest.raises(ValueError):
        plan(x, x, WALL_OBS, WALL_LATTICE, potential_kind="paper", **PARAMS)
    with pytest.raises(ValueError):
        plan(x, x, WALL_OBS, WALL_LATTICE, **{**PARAMS, "beta": 0.0})
    with pytest.raises(ValueError):
        plan(x, x, [np.zeros((2, 2))], WALL_LATTICE, **PARAMS)


# The paper's Fig. 2 in miniature: a block pierced by a narrow corridor (2 m wide, 12 m
# long) between the start and the goal, with open space above and below it.
FIG2_OBS = [rect(4, 16, 2, 5), rect(4, 16, 7, 10)]
FIG2_BOUNDS = (-1.5, 21.5, -3.0, 16.0)
FIG2_LATTICE = Lattice.regular((0, 20), (-1, 15), 1.0, 4, [0.25, 0.5, 1.0, 2.0, 4.0])
FIG2_START = np.array([0.0, 6.0, 0.0, 1.0, 1.0])
FIG2_GOAL = np.array([20.0, 6.0, 0.0, 1.0, 1.0])


def fig2_plan(r0: float, kind: str = "reference"):
    return plan(
        FIG2_START,
        FIG2_GOAL,
        FIG2_OBS,
        FIG2_LATTICE,
        N,
        EPS,
        1.0,
        1.0,
        3.0,
        r0=r0,
        bounds=FIG2_BOUNDS,
        potential_kind=kind,
    )


def in_corridor(w: np.ndarray) -> np.ndarray:
    return (w[:, 0] > 4) & (w[:, 0] < 16) & (w[:, 1] > 5) & (w[:, 1] < 7)


def test_r0_changes_the_plan() -> None:
    small, large = fig2_plan(1.0), fig2_plan(5.0)
    for res in (small, large):
        assert_valid_path(res, FIG2_LATTICE, FIG2_OBS, FIG2_BOUNDS)
    # r0 = 1: mid-size shapes are cheapest, so the squeeze through the corridor wins,
    # with a shape that fits it (s2 small, elongated along the corridor).
    ws = small.waypoints
    assert in_corridor(ws).sum() >= 10
    assert np.all(ws[in_corridor(ws), 4] <= 0.5)
    # r0 = 5: big shapes are cheapest, so the plan grows and goes around the block.
    wl = large.waypoints
    assert not in_corridor(wl).any()
    assert wl[:, 1].max() > 10 or wl[:, 1].min() < 2
    assert wl[:, 3].max() >= 4.0

    # Each plan is the cheaper one under its own r0.
    def cost_under(res, r0: float) -> float:
        return sum(
            edge_cost(a, b, N, 1.0, 1.0, 3.0, potential_kind="reference", r0=r0)
            for a, b in zip(res.waypoints[:-1], res.waypoints[1:], strict=True)
        )

    assert cost_under(small, 1.0) < cost_under(large, 1.0)
    assert cost_under(large, 5.0) < cost_under(small, 5.0)


def test_shifted_potential_plan_ignores_r0() -> None:
    a, b = fig2_plan(1.0, "shifted"), fig2_plan(5.0, "shifted")
    assert a.found and b.found
    assert np.array_equal(a.waypoints, b.waypoints)
    assert a.cost == pytest.approx(b.cost)


def test_corridor_forces_the_group_to_elongate() -> None:
    # Seven robots at rest (s = 0.5 m^2, semi-axes 0.96 m with rho) are wider than a
    # 1.6 m corridor; the walls reach the workspace bounds, so there is no way around.
    walls = [rect(-2, 2, 0.8, 3.2), rect(-2, 2, -3.2, -0.8)]
    bounds = (-5.0, 5.0, -3.2, 3.2)
    lat = Lattice.regular((-4, 4), (-1, 1), 0.5, 4, [0.1, 0.2, 0.5, 1.0, 2.0])
    start = np.array([-4.0, 0.0, 0.0, 0.5, 0.5])
    goal = np.array([4.0, 0.0, 0.0, 0.5, 0.5])
    assert not ellipse_clear(np.array([0.0, 0.0, 0.0, 0.5, 0.5]), walls, 1.0, RHO)
    res = plan(start, goal, walls, lat, N, EPS, 1.0, 1.0, 2.0, bounds=bounds)
    assert_valid_path(res, lat, walls, bounds)
    w = res.waypoints
    inside = np.abs(w[:, 0]) <= 2.0
    assert inside.sum() >= 5
    assert np.all(w[inside, 4] <= 0.2)  # thin across the corridor
    assert np.all(np.abs(np.sin(w[inside, 2])) < 1e-12)  # major axis along it
    assert np.all(w[inside, 3] > w[inside, 4])


def test_plot_plan_writes_png(tmp_path) -> None:
    res = fig2_plan(5.0)
    out = tmp_path / "plan.png"
    plot_plan(res, FIG2_OBS, out, bounds=FIG2_BOUNDS)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    failed = plan(
        FIG2_START, np.array([10.0, 3.5, 0.0, 1.0, 1.0]), FIG2_OBS, FIG2_LATTICE, **PARAMS
    )
    assert not failed.found
    out2 = tmp_path / "failed.png"
    plot_plan(failed, FIG2_OBS, str(out2))
    assert out2.stat().st_size > 1000
