"""Minimum-energy abstract-state control and the per-robot constraint rows.

Implements docs/math.md sections 3 (minimum-energy law), 5 (feedback and the
per-robot convergence row a_i) and 6 (pairwise safety rows).  All functions are
pure and vectorised over robots; the same functions serve the agent processes
(one robot, arrays of length 1) and the lockstep twin.
"""

from __future__ import annotations

import math

import numpy as np

from swarm.core.abstraction import (
    abstract_error,
    abstract_state,
    body_coordinates,
    in_guard_band,
    wrap_angle,
)

__all__ = [
    "commanded_zeta",
    "feedforward_zeta",
    "min_energy_velocity_body",
    "min_energy_velocities",
    "convergence_rows",
    "nu_star_matrix",
    "convergence_matrix",
    "lyapunov",
    "S_FLOOR",
]

#: Floor on the shape variables, so that a (nearly) collinear ensemble gives a
#: large but finite velocity instead of a division by zero (docs/math.md section 1,
#: singularities: nu* contains 1/s2).
S_FLOOR = 1e-6


def commanded_zeta(x: np.ndarray, x_des: np.ndarray, gains: np.ndarray,
                   xdot_des=None) -> np.ndarray:
    """Commanded body-frame abstract velocity zeta = Gamma^T (xdot_d + K x~)
    (docs/math.md (11), section 5; the feed-forward xdot_d of a trajectory, section 12).

    Args:
        x: (5,) current abstract state.
        x_des: (5,) desired abstract state (normalised; a trajectory's x_d(t)).
        gains: (5, 5) symmetric positive-definite gain K.
        xdot_des: (5,) the trajectory's velocity xdot_d(t), inertial; None for a set point.

    Returns:
        (5,) zeta = (xi1, xi2, xi3, sigma1, sigma2).  Inside the guard band near
        s1 = s2 the rotation component xi3 is zero (docs/math.md section 1, item 3).
    """
    # on floats (a robot's every tick): x~ = x_des - x, the angle wrapped mod pi and
    # zeroed in the guard band (abstract_error), then w = K x~
    xs = x.tolist() if isinstance(x, np.ndarray) else [float(v) for v in x]
    xd = x_des.tolist() if isinstance(x_des, np.ndarray) else [float(v) for v in x_des]
    guard = in_guard_band(xs[3], xs[4])
    e = [xd[0] - xs[0], xd[1] - xs[1], 0.0 if guard else float(wrap_angle(xd[2] - xs[2])),
         xd[3] - xs[3], xd[4] - xs[4]]
    k = gains.tolist() if isinstance(gains, np.ndarray) else gains
    w = [k[i][0] * e[0] + k[i][1] * e[1] + k[i][2] * e[2] + k[i][3] * e[3] + k[i][4] * e[4]
         for i in range(5)]
    if xdot_des is not None:
        w = [w[i] + float(xdot_des[i]) for i in range(5)]
    c, s = math.cos(xs[2]), math.sin(xs[2])
    xi3 = 0.0 if guard else w[2]
    return np.array([c * w[0] + s * w[1], -s * w[0] + c * w[1], xi3, w[3], w[4]])


def feedforward_zeta(x: np.ndarray, xdot_des) -> tuple[float, float, float, float, float]:
    """Gamma^T xdot_d: a trajectory's velocity in the group frame (docs/math.md section
    12), with xi3 = 0 in the guard band near s1 = s2, as in :func:`commanded_zeta`.

    Args:
        x: (5,) the group's abstract state (gives theta and the guard band).
        xdot_des: (5,) the trajectory's velocity, inertial.
    """
    c, s = math.cos(float(x[2])), math.sin(float(x[2]))
    v0, v1 = float(xdot_des[0]), float(xdot_des[1])
    xi3 = 0.0 if in_guard_band(float(x[3]), float(x[4])) else float(xdot_des[2])
    return c * v0 + s * v1, -s * v0 + c * v1, xi3, float(xdot_des[3]), float(xdot_des[4])


def nu_star_matrix(x: np.ndarray, zeta: np.ndarray) -> tuple[float, float, float]:
    """The symmetric matrix A of nu_i* = xi12 + A p_i (docs/math.md section 3, eq. (8)).

    A = [[sigma1 / (2 s1), c1 xi3], [c1 xi3, sigma2 / (2 s2)]], c1 = (s1 - s2)/(s1 + s2).

    Args:
        x: (5,) abstract state of the group (gives s1, s2).
        zeta: (5,) commanded body-frame abstract velocity.

    Returns:
        (A11, A12, A22) as floats: the one place the law's coefficients are formed, for
        the vectorised :func:`min_energy_velocity_body` and the per-robot tick alike.
    """
    s1, s2 = max(float(x[3]), S_FLOOR), max(float(x[4]), S_FLOOR)
    r = (s1 - s2) / (s1 + s2) * float(zeta[2])  # c1 xi3: the shear of the rotation part
    return float(zeta[3]) / (2 * s1), r, float(zeta[4]) / (2 * s2)


def min_energy_velocity_body(p: np.ndarray, x: np.ndarray, zeta: np.ndarray) -> np.ndarray:
    """Minimum-energy velocities nu_i* in the group frame B (docs/math.md section 3, eq. (8)).

    nu_i* = (xi1 + c1 xi3 y_i + sigma1 x_i / (2 s1),
             xi2 + c1 xi3 x_i + sigma2 y_i / (2 s2)),   c1 = (s1 - s2)/(s1 + s2).

    Args:
        p: (M, 2) body coordinates p_i of the robots to evaluate.
        x: (5,) abstract state of the whole group (gives s1, s2).
        zeta: (5,) commanded body-frame abstract velocity.

    Returns:
        (M, 2) nu_i*.
    """
    a11, a12, a22 = nu_star_matrix(x, zeta)
    # one small matrix product for all robots (A is symmetric)
    return p @ np.array([[a11, a12], [a12, a22]]) + zeta[:2]


def convergence_matrix(x: np.ndarray, zeta: np.ndarray, n: int
                       ) -> tuple[float, float, float, float, float]:
    """The terms of a_i = b + B p_i (docs/math.md section 5, (14)).

    B = kappa [[2 sigma1, xi3/(s1-s2)], [xi3/(s1-s2), 2 sigma2]], kappa = 1/(N-1), and
    b = xi12 / N.  Inside the guard band zeta[2] is already 0, so the 1/(s1-s2) term
    vanishes.

    Args:
        x: (5,) abstract state of the group.
        zeta: (5,) commanded body-frame abstract velocity.
        n: number of robots N in the group.

    Returns:
        (B11, B12, B22, b1, b2) as floats (see :func:`nu_star_matrix`).
    """
    kappa = 1.0 / (n - 1)
    xi3 = float(zeta[2])
    r = kappa * xi3 / (float(x[3]) - float(x[4])) if xi3 != 0.0 else 0.0
    return (2 * kappa * float(zeta[3]), r, 2 * kappa * float(zeta[4]),
            float(zeta[0]) / n, float(zeta[1]) / n)


def convergence_rows(p: np.ndarray, x: np.ndarray, zeta: np.ndarray, n: int) -> np.ndarray:
    """Per-robot convergence rows a_i in the group frame (docs/math.md section 5, (14)).

    a_i = (xi1/N + kappa (xi3 y_i/(s1-s2) + 2 sigma1 x_i),
           xi2/N + kappa (xi3 x_i/(s1-s2) + 2 sigma2 y_i)),  kappa = 1/(N-1),

    so that x~^T K xdot = sum_i a_i . nu_i exactly.  The monotone condition for
    robot i is a_i . nu_i >= 0.  Inside the guard band (s1 ~ s2) zeta[2] is
    already 0 (see :func:`commanded_zeta`), so the 1/(s1-s2) term vanishes.

    Args:
        p: (M, 2) body coordinates of the robots to evaluate.
        x: (5,) abstract state of the group.
        zeta: (5,) commanded body-frame abstract velocity.
        n: number of robots N in the group.

    Returns:
        (M, 2) rows a_i (body frame).  The inertial row is R(theta) a_i.
    """
    b11, b12, b22, b1, b2 = convergence_matrix(x, zeta, n)
    return p @ np.array([[b11, b12], [b12, b22]]) + np.array([b1, b2])


def _to_inertial(v: np.ndarray, theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.column_stack((c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]))


def min_energy_velocities(q: np.ndarray, x_des: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """Inertial minimum-energy velocities u* = J^T (J J^T)^-1 K x~ (docs/math.md section 3,
    eq. (5)).

    Args:
        q: (N, 2) positions of the reference points.
        x_des: (5,) desired abstract state (normalised to s1 >= s2 first).
        gains: (5, 5) gain K.

    Returns:
        (N, 2) inertial velocities u_i* = R(theta) nu_i*.
    """
    q = np.asarray(q, dtype=float)
    x = abstract_state(q)
    zeta = commanded_zeta(x, np.asarray(x_des, dtype=float), gains)
    return _to_inertial(min_energy_velocity_body(body_coordinates(q, x), x, zeta), x[2])


def lyapunov(x: np.ndarray, x_des: np.ndarray, gains: np.ndarray) -> float:
    """L = 1/2 x~^T K x~ with the angle error wrapped (docs/math.md section 5)."""
    e = abstract_error(x_des, x)
    return 0.5 * float(e @ np.asarray(gains, dtype=float) @ e)
