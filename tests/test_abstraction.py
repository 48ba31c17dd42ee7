"""The abstraction map and its Jacobians (docs/math.md sections 1, 2 and 4)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from swarm.core.abstraction import (
    GUARD_ETA,
    abstract_error,
    abstract_state,
    body_coordinates,
    frame_map,
    in_guard_band,
    jacobian,
    jjt_diagonal,
    normalize_goal,
    wrap_angle,
)

SEEDS = [0, 1, 2, 3, 4]
SIZES = [4, 20]


def _angle_close(a: float, b: float, tol: float) -> bool:
    """Equal as ellipse orientations (mod pi)."""
    return abs(wrap_angle(a - b)) <= tol


def _covariance(x: np.ndarray) -> np.ndarray:
    """R(theta) diag(s1, s2) R(theta)^T: the ellipse an abstract state describes, which
    does not depend on how (theta, s1, s2) are labelled."""
    c, s = math.cos(x[2]), math.sin(x[2])
    r = np.array([[c, -s], [s, c]])
    return r @ np.diag([x[3], x[4]]) @ r.T


def _row_close(a: np.ndarray, b: np.ndarray, rtol: float) -> None:
    """Each row of a equals b's to rtol relative to the row's largest entry."""
    for k in range(a.shape[0]):
        scale = max(np.abs(b[k]).max(), 1e-12)
        assert np.abs(a[k] - b[k]).max() <= rtol * scale, f"row {k}"


# --- known points -------------------------------------------------------------------

@pytest.mark.parametrize("theta", [-1.2, -0.3, 0.0, 0.7, 1.5])
def test_abstract_state_of_a_constructed_ellipse(theta, rot):
    # Four robots at (+-a, 0), (0, +-b) in B: sum x y = 0, so B is the principal frame and
    # s1 = kappa 2 a^2, s2 = kappa 2 b^2 with kappa = 1/3 (docs/math.md section 1).
    a, b = 1.2, 0.5
    mu = np.array([0.4, -2.0])
    p = np.array([[a, 0.0], [-a, 0.0], [0.0, b], [0.0, -b]])
    q = mu + p @ rot(theta).T
    x = abstract_state(q)
    assert np.allclose(x[:2], mu, atol=1e-12)
    assert _angle_close(x[2], theta, 1e-12)
    assert x[3] == pytest.approx(2 * a * a / 3, rel=1e-12)
    assert x[4] == pytest.approx(2 * b * b / 3, rel=1e-12)


def test_ring_has_the_documented_variance(rot):
    # docs/math.md section 1: a ring of N robots of radius r has s = N r^2 / (2 (N - 1)).
    n, r = 12, 1.7
    ang = 2 * np.pi * np.arange(n) / n
    q = r * np.column_stack((np.cos(ang), np.sin(ang)))
    x = abstract_state(q)
    assert x[3] == pytest.approx(n * r * r / (2 * (n - 1)), rel=1e-12)
    assert x[4] == pytest.approx(n * r * r / (2 * (n - 1)), rel=1e-12)


def test_vertical_line_has_theta_plus_half_pi():
    # The (-pi/2, pi/2] convention at its edge: the major axis along y is +pi/2, not -pi/2.
    q = np.array([[0.0, -1.0], [0.0, 0.0], [0.0, 2.0]])
    x = abstract_state(q)
    assert x[2] == pytest.approx(math.pi / 2, abs=1e-15)
    assert x[4] == 0.0


def test_abstract_state_refuses_bad_shapes():
    with pytest.raises(ValueError):
        abstract_state(np.zeros((4, 3)))
    with pytest.raises(ValueError):
        abstract_state(np.zeros(8))
    with pytest.raises(ValueError):
        abstract_state(np.zeros((1, 2)))


# --- Jacobians against finite differences ---------------------------------------------

@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("seed", SEEDS)
def test_inertial_jacobian_matches_finite_differences(n, seed, fd_jacobian,
                                                      spread_configuration):
    q = spread_configuration(np.random.default_rng(seed), n)
    _row_close(jacobian(q, "inertial"), fd_jacobian(q), 1e-7)


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("seed", SEEDS)
def test_body_jacobian_is_the_moving_frame_version(n, seed, fd_jacobian, spread_configuration,
                                                   rot):
    # docs/math.md section 2: J_inertial = Gamma J_body blockdiag(R^T, ..., R^T).
    q = spread_configuration(np.random.default_rng(100 + seed), n)
    x = abstract_state(q)
    r = rot(x[2])
    gamma = np.eye(5)
    gamma[:2, :2] = r
    block = np.kron(np.eye(n), r.T)
    _row_close(gamma @ jacobian(q, "body") @ block, fd_jacobian(q), 1e-7)


def test_frame_map_is_blockdiag_rotation(rot):
    for th in (-1.0, 0.3, 2.0):
        g = frame_map(th)
        assert np.allclose(g[:2, :2], rot(th))
        assert np.allclose(g[2:, 2:], np.eye(3))
        assert np.allclose(g[:2, 2:], 0.0) and np.allclose(g[2:, :2], 0.0)
        assert np.allclose(g @ g.T, np.eye(5), atol=1e-15)


@pytest.mark.parametrize("frame", ["inertial", "body"])
@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("seed", SEEDS)
def test_jjt_is_the_documented_diagonal(frame, n, seed, spread_configuration):
    q = spread_configuration(np.random.default_rng(200 + seed), n)
    x = abstract_state(q)
    j = jacobian(q, frame)
    d = jjt_diagonal(x[3], x[4], n)
    assert np.allclose(j @ j.T, np.diag(d), rtol=1e-10, atol=1e-12 * d.max())


def test_jacobian_refuses_an_unknown_frame():
    with pytest.raises(ValueError):
        jacobian(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]]), "world")


# --- invariances ----------------------------------------------------------------------

@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("seed", SEEDS)
def test_abstract_state_ignores_robot_order(n, seed):
    rng = np.random.default_rng(300 + seed)
    q = rng.uniform(-3, 3, (n, 2))
    x = abstract_state(q)
    y = abstract_state(q[rng.permutation(n)])
    assert np.allclose(y[[0, 1, 3, 4]], x[[0, 1, 3, 4]], rtol=1e-12, atol=1e-12)
    assert _angle_close(y[2], x[2], 1e-10)


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("seed", SEEDS)
def test_abstract_state_is_equivariant_under_rigid_motions(n, seed, spread_configuration, rot):
    # phi(R0 q + t0) = (R0 mu + t0, theta + a0, s1, s2)  (docs/math.md section 1)
    rng = np.random.default_rng(400 + seed)
    q = spread_configuration(rng, n)
    a0 = rng.uniform(-np.pi, np.pi)
    t0 = rng.uniform(-10, 10, 2)
    r0 = rot(a0)
    x = abstract_state(q)
    y = abstract_state(q @ r0.T + t0)
    assert np.allclose(y[:2], r0 @ x[:2] + t0, atol=1e-10)
    assert _angle_close(y[2], x[2] + a0, 1e-10)
    assert np.allclose(y[3:], x[3:], rtol=1e-10)


_points = st.integers(3, 20).flatmap(
    lambda n: arrays(np.float64, (n, 2), elements=st.floats(-50, 50, allow_subnormal=False)))


@settings(max_examples=300, deadline=None)
@given(_points)
def test_principal_convention_holds_for_any_configuration(q):
    # s1 >= s2 >= 0 and theta in (-pi/2, pi/2], even for collinear or coincident robots.
    x = abstract_state(q)
    assert np.all(np.isfinite(x))
    assert x[3] >= x[4] >= 0.0
    assert -math.pi / 2 < x[2] <= math.pi / 2


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("seed", SEEDS)
def test_eigh_route_agrees(n, seed, spread_configuration):
    # s = kappa * eigenvalues of the scatter matrix; theta = angle of the major eigenvector.
    q = spread_configuration(np.random.default_rng(500 + seed), n)
    d = q - q.mean(axis=0)
    w, v = np.linalg.eigh(d.T @ d)
    x = abstract_state(q)
    assert np.allclose(x[3:], w[::-1] / (n - 1), rtol=1e-12)
    major = v[:, 1]
    assert _angle_close(x[2], math.atan2(major[1], major[0]), 1e-10)


@pytest.mark.parametrize("n", SIZES)
def test_body_coordinates_are_principal(n, spread_configuration):
    # In B: sum x_i y_i = 0, s1 = kappa sum x_i^2, s2 = kappa sum y_i^2, sum p_i = 0.
    q = spread_configuration(np.random.default_rng(7), n)
    x = abstract_state(q)
    p = body_coordinates(q, x)
    kappa = 1.0 / (n - 1)
    assert np.allclose(p.sum(axis=0), 0.0, atol=1e-12)
    assert abs(p[:, 0] @ p[:, 1]) <= 1e-12 * (p * p).sum()
    assert kappa * p[:, 0] @ p[:, 0] == pytest.approx(x[3], rel=1e-12)
    assert kappa * p[:, 1] @ p[:, 1] == pytest.approx(x[4], rel=1e-12)


# --- goals, angles, errors ---------------------------------------------------------------

_goal = st.tuples(
    st.floats(-10, 10), st.floats(-10, 10), st.floats(-20, 20),
    st.floats(1e-3, 10), st.floats(1e-3, 10),
).map(np.array)


@settings(max_examples=300, deadline=None)
@given(_goal)
def test_normalize_goal_keeps_the_ellipse_and_orders_the_axes(x):
    y = normalize_goal(x)
    assert y[3] >= y[4]
    assert -math.pi / 2 < y[2] <= math.pi / 2
    assert np.array_equal(y[:2], x[:2])
    assert sorted(y[3:]) == sorted(x[3:])
    assert np.allclose(_covariance(y), _covariance(x), atol=1e-9 * max(x[3], x[4]))
    assert np.array_equal(normalize_goal(y), y)  # idempotent


def test_normalize_goal_swaps_and_turns():
    y = normalize_goal(np.array([1.0, 2.0, 0.3, 0.5, 1.5]))
    assert y[3] == 1.5 and y[4] == 0.5
    assert y[2] == pytest.approx(0.3 + math.pi / 2 - math.pi)
    # already normalised: only theta is reduced
    z = normalize_goal(np.array([1.0, 2.0, 0.3 + 2 * math.pi, 1.5, 0.5]))
    assert z[2] == pytest.approx(0.3) and z[3] == 1.5
    with pytest.raises(ValueError):
        normalize_goal(np.zeros(4))


@settings(max_examples=500, deadline=None)
@given(st.floats(-1e4, 1e4))
def test_wrap_angle_range_and_equivalence(a):
    w = wrap_angle(a)
    assert -math.pi / 2 <= w < math.pi / 2
    k = (a - w) / math.pi
    assert abs(k - round(k)) < 1e-9
    assert wrap_angle(np.array([a]))[0] == pytest.approx(w, abs=1e-12)


def test_wrap_angle_on_arrays():
    a = np.linspace(-20, 20, 1001)
    w = wrap_angle(a)
    assert isinstance(w, np.ndarray) and w.shape == a.shape
    assert np.all((w >= -math.pi / 2) & (w < math.pi / 2))
    assert wrap_angle(math.pi / 2) == pytest.approx(-math.pi / 2)


@pytest.mark.parametrize("theta", [-1.4, -0.2, 0.0, 0.9, 1.5])
def test_abstract_error_wraps_the_angle(theta):
    # A goal at theta_des = 0.5 + pi is the same ellipse as 0.5 (docs/math.md section 1, item 2).
    x = np.array([0.1, -0.2, theta, 1.0, 0.4])
    g = np.array([3.0, 3.0, 0.5, 1.5, 1.0])
    g_pi = g.copy()
    g_pi[2] += math.pi
    e = abstract_error(g, x)
    assert np.allclose(abstract_error(g_pi, x), e, atol=1e-12)
    assert -math.pi / 2 <= e[2] < math.pi / 2
    assert np.allclose(e[[0, 1, 3, 4]], (g - x)[[0, 1, 3, 4]])
    assert _angle_close(e[2], 0.5 - theta, 1e-12)


def test_abstract_error_is_zero_in_the_guard_band():
    g = np.array([3.0, 3.0, 0.5, 1.5, 1.0])
    s2 = 1.0
    inside = np.array([0.0, 0.0, -1.0, s2 * (1 + GUARD_ETA), s2])  # gap < eta (s1 + s2)
    outside = np.array([0.0, 0.0, -1.0, s2 * (1 + 3 * GUARD_ETA), s2])
    assert in_guard_band(inside[3], inside[4]) and not in_guard_band(outside[3], outside[4])
    assert abstract_error(g, inside)[2] == 0.0
    assert abstract_error(g, outside)[2] == pytest.approx(wrap_angle(1.5))
    # the other components are untouched by the guard band
    assert np.allclose(abstract_error(g, inside)[[0, 1, 3, 4]], (g - inside)[[0, 1, 3, 4]])
