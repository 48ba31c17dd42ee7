"""Time-parameterised trajectories in the abstract space (docs/math.md section 12).

A trajectory is a timed reference x_d(t) for a group: knots (t_k, x_k), interpolated per
component by monotone cubic Hermite splines (Fritsch and Carlson: C1, and never beyond
the knots' values between two knots, so a path the planner checked between its
waypoints is not overshot), with theta unwrapped mod pi.  Before the first knot it holds
the first, after the last the last, with xdot_d = 0.

:func:`robot_speed_bound` bounds the speed the min-energy law asks of a group's robots
for an abstract velocity, and :func:`min_time_knots` uses it to time a list of knots as
fast as the robots can follow, with a margin.

Pure functions on floats and small numpy arrays.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["Trajectory", "unwrap_knots", "pchip_slopes", "robot_speed_bound", "chord_time",
           "min_time_knots", "reach_sigmas", "FAR_SIGMAS"]

#: The farthest robot of a group lies about this many standard deviations from the
#: centroid along each axis (a uniformly filled ellipse has its edge at 2 sigma).
FAR_SIGMAS = 2.0


def unwrap_knots(x: np.ndarray) -> np.ndarray:
    """(K, 5) knots with theta made continuous mod pi (each step wrapped into
    [-pi/2, pi/2)), so that the spline turns the short way between knots."""
    out = np.array(x, dtype=float, copy=True)
    for k in range(1, out.shape[0]):
        d = (out[k, 2] - out[k - 1, 2] + math.pi / 2) % math.pi - math.pi / 2
        out[k, 2] = out[k - 1, 2] + d
    return out


def pchip_slopes(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Fritsch-Carlson derivatives at the knots (K,) of one component: the weighted
    harmonic mean of the neighbouring secants where they agree in sign, 0 where they do
    not (a local extremum stays at its knot), one-sided three-point ends."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    h = np.diff(t)
    delta = np.diff(y) / h
    k = t.size
    m = np.zeros(k)
    if k == 2:
        m[:] = delta[0]
        return m
    for i in range(1, k - 1):
        a, b = delta[i - 1], delta[i]
        if a * b > 0.0:
            w1, w2 = 2 * h[i] + h[i - 1], h[i] + 2 * h[i - 1]
            m[i] = (w1 + w2) / (w1 / a + w2 / b)
    for i, (d0, d1, h0, h1) in ((0, (delta[0], delta[1], h[0], h[1])),
                               (k - 1, (delta[-1], delta[-2], h[-1], h[-2]))):
        e = ((2 * h0 + h1) * d0 - h0 * d1) / (h0 + h1)
        if e * d0 <= 0.0:
            e = 0.0
        elif d0 * d1 <= 0.0 and abs(e) > abs(3 * d0):
            e = 3 * d0
        m[i] = e
    return m


@dataclass(frozen=True)
class Trajectory:
    """A timed reference x_d(t) (see the module's docstring).

    Attributes:
        t: (K,) knot times, s, strictly increasing (K >= 2).
        x: (K, 5) knots, theta unwrapped (:func:`unwrap_knots`).
        m: (K, 5) the spline's derivatives at the knots.
    """

    t: np.ndarray
    x: np.ndarray
    m: np.ndarray

    @staticmethod
    def through(t: Sequence[float], x, rest_ends: bool = False) -> Trajectory:
        """The trajectory through knots ``(t_k, x_k)``; raises ValueError if they do not
        fit (fewer than 2, times not increasing, not finite, shapes wrong).  With
        ``rest_ends`` it starts and ends at rest (xdot_d = 0 at the first and last knot:
        a group that sets off from where it stands, and stops at its goal)."""
        tt = np.asarray(t, dtype=float)
        xx = np.asarray(x, dtype=float)
        if tt.ndim != 1 or tt.size < 2 or xx.shape != (tt.size, 5):
            raise ValueError(f"a trajectory needs K >= 2 knot times and (K, 5) states "
                             f"(got {tt.shape} and {xx.shape})")
        if not (np.all(np.isfinite(tt)) and np.all(np.isfinite(xx))):
            raise ValueError("a trajectory's knots must be finite")
        if np.any(np.diff(tt) <= 0.0):
            raise ValueError("a trajectory's knot times must increase")
        xx = unwrap_knots(xx)
        m = np.column_stack([pchip_slopes(tt, xx[:, c]) for c in range(5)])
        if rest_ends:
            m[0] = 0.0
            m[-1] = 0.0
        return Trajectory(tt, xx, m)

    @staticmethod
    def of_message(m: dict) -> Trajectory:
        """The trajectory a validated ``trajectory`` message carries (swarm.wire)."""
        k = len(m["t"])
        return Trajectory(np.asarray(m["t"], dtype=float),
                          np.asarray(m["x"], dtype=float).reshape(k, 5),
                          np.asarray(m["m"], dtype=float).reshape(k, 5))

    @property
    def start(self) -> float:
        return float(self.t[0])

    @property
    def end(self) -> float:
        return float(self.t[-1])

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(x_d (5,), xdot_d (5,)) at time t (s, on the trajectory's clock); theta as
        unwrapped (wrap its error mod pi)."""
        tk = self.t
        if t <= tk[0]:
            return self.x[0].copy(), np.zeros(5)
        if t >= tk[-1]:
            return self.x[-1].copy(), np.zeros(5)
        i = bisect.bisect_right(tk.tolist(), t) - 1
        h = float(tk[i + 1] - tk[i])
        s = (t - float(tk[i])) / h
        s2, s3 = s * s, s * s * s
        h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
        d00, d10, d01, d11 = 6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s
        y0, y1, m0, m1 = self.x[i], self.x[i + 1], self.m[i], self.m[i + 1]
        x = h00 * y0 + h10 * h * m0 + h01 * y1 + h11 * h * m1
        xdot = (d00 * y0 + d01 * y1) / h + d10 * m0 + d11 * m1
        return x, xdot


def reach_sigmas(p: np.ndarray, x) -> float:
    """How far out a group's farthest robot is: max_i sqrt(x_i^2 / s1 + y_i^2 / s2), its
    body coordinates p (N, 2) in standard deviations (docs/math.md section 12)."""
    p = np.asarray(p, dtype=float)
    s1, s2 = max(float(x[3]), 1e-12), max(float(x[4]), 1e-12)
    return float(np.sqrt(p[:, 0] ** 2 / s1 + p[:, 1] ** 2 / s2).max()) if len(p) else 0.0


def robot_speed_bound(x, xdot, n: int, far_sigmas: float = FAR_SIGMAS) -> float:
    """A bound on the speed the min-energy law asks of a group's robots for the abstract
    velocity ``xdot`` at shape ``x`` (docs/math.md sections 3 and 12).

    nu_i = xi12 + A p_i (section 3) with A = [[sigma1/(2 s1), c1 xi3], [c1 xi3,
    sigma2/(2 s2)]]; the robots lie within the ellipse of semi-axes far_sigmas sqrt(s_i),
    so |nu_i| <= |mudot| + ||A S||_2 with S = diag(far_sigmas sqrt(s1), far_sigmas
    sqrt(s2)).

    Args:
        x: (5,) the group's abstract state (s1 >= s2 > 0).
        xdot: (5,) its velocity, inertial (mudot, thetadot, s1dot, s2dot).
        n: the group's number of robots (unused by the bound; kept for a bound in N).
        far_sigmas: how far out the farthest robot is, in standard deviations.

    Returns:
        m/s.
    """
    s1, s2 = max(float(x[3]), 1e-9), max(float(x[4]), 1e-9)
    c1 = (s1 - s2) / (s1 + s2)
    a11, a12, a22 = float(xdot[3]) / (2 * s1), c1 * float(xdot[2]), float(xdot[4]) / (2 * s2)
    r1, r2 = far_sigmas * math.sqrt(s1), far_sigmas * math.sqrt(s2)
    m = np.array([[a11 * r1, a12 * r2], [a12 * r1, a22 * r2]])
    return math.hypot(float(xdot[0]), float(xdot[1])) + float(np.linalg.norm(m, 2))


def chord_time(a, b, n: int, v_max: float, omega_max: float, margin: float = 0.8,
               far_sigmas: float = FAR_SIGMAS) -> float:
    """The time a straight run from ``a`` to ``b`` (each (5,), theta unwrapped) needs at a
    constant abstract velocity, its farthest robot within ``margin`` v_max at the end with
    the larger shape, and its turn within ``margin`` omega_max (at least 1 ms)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    d = b - a
    shape = a if a[3] * a[4] >= b[3] * b[4] else b
    return max(robot_speed_bound(shape, d, n, far_sigmas) / (margin * v_max),
               abs(float(d[2])) / (margin * omega_max), 1e-3)


def min_time_knots(x, n: int, v_max: float, omega_max: float, margin: float = 0.8,
                   samples: int = 16, far_sigmas: float = FAR_SIGMAS,
                   rounds: int = 20, rest_ends: bool = True) -> np.ndarray:
    """Knot times (K,) from 0 for knots ``x`` (K, 5), as fast as the robots can follow
    (docs/math.md section 12): along the spline through them, the speed the min-energy
    law asks of the farthest robot stays within ``margin`` v_max, and the group turns at
    most ``margin`` omega_max.

    Each segment first gets the time its chord needs; then every segment whose spline
    asks for more anywhere (sampled ``samples`` times) is stretched by its worst ratio,
    until none does (the spline's slopes depend on the neighbouring segments' times).
    """
    xx = unwrap_knots(np.asarray(x, dtype=float))
    k = xx.shape[0]
    if k < 2:
        raise ValueError("min-time timing needs at least 2 knots")
    limit_v, limit_w = margin * v_max, margin * omega_max
    dt = np.array([chord_time(xx[i], xx[i + 1], n, v_max, omega_max, margin, far_sigmas)
                   for i in range(k - 1)])
    for _ in range(rounds):
        t = np.concatenate(([0.0], np.cumsum(dt)))
        traj = Trajectory.through(t, xx, rest_ends)
        worst = np.ones(k - 1)
        for i in range(k - 1):
            for s in np.linspace(0.0, 1.0, samples):
                xd, xv = traj.at(t[i] + s * dt[i])
                ratio = max(robot_speed_bound(xd, xv, n, far_sigmas) / limit_v,
                            abs(xv[2]) / limit_w)
                worst[i] = max(worst[i], ratio)
        if np.all(worst <= 1.0 + 1e-6):
            break
        dt = dt * np.maximum(worst, 1.0)
    return np.concatenate(([0.0], np.cumsum(dt)))
