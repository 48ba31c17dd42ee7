"""Each robot's own estimate of its group's abstract state, by dynamic average consensus
(docs/consensus.md).

A group's abstract state is a function of the mean of five moments of its robots'
reference points, ``m = (1/N) sum_i phi(q_i)`` with ``phi(q) = (x, y, x^2, x y, y^2)``,
and of N.  Every robot keeps an estimate ``z_i`` of m and an integrator state ``eta_i``,
and updates them at each of its ticks from its own position and the last estimates its
neighbours published (the PI estimator of Freeman, Yang and Lynch 2006 with the input fed
forward and the neighbours' values extrapolated by their age: docs/consensus.md section
2).  N comes from a flood of heartbeat counters (:class:`MembershipFlood`, section 3).
:func:`abstract_of_moments` turns ``(z_i, N_i)`` into the robot's abstract state with
the conventions of docs/math.md section 1.

Pure functions on floats and small numpy arrays, and one small class; nothing here
knows of messages or clocks other than the times it is given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["EstimatorParams", "phi", "extrapolated", "metropolis", "pi_ff_update",
           "abstract_of_moments", "stable_gains", "MembershipFlood", "MOMENTS", "CHANNELS",
           "Frame", "frame_of", "into_frame", "out_of_frame"]

#: The number of averaged moments: x, y, x^2, x y, y^2.
MOMENTS = 5
#: The number of averaged values: the moments, then each robot's half of its pairs'
#: clearance stress (Txx, Txy, Tyy), whose group sum is the stress T of docs/math.md
#: section 6 ("Clearance").
CHANNELS = MOMENTS + 3


@dataclass(frozen=True)
class EstimatorParams:
    """The estimator's constants (docs/consensus.md section 2).

    The defaults are those of estimates published at 30 Hz, between the robots' states
    (:meth:`at_control_rate` gives those of estimates sent with the states only).

    Attributes:
        k_p, k_i, gamma: proportional and integral consensus gains and the forgetting
            rate, 1/s; (33, 19.5, 0.6) are stable for every Metropolis-Laplacian
            eigenvalue up to 2 at ``dt_max`` = 1/30 s, (11, 6.5, 0.2) at 1/8 s
            (:func:`stable_gains`).
        dt_max: the longest step an update takes, s (a late tick is clipped to it:
            beyond it the gains are unstable).
        t_stale: a neighbour's estimate older than this is not used, s.
        t_dead: a robot not heard of (directly or relayed) for this long has left the
            group count, s.
        warmup_s: after the start of a group's goals, robots hold still this long while
            their estimates settle, s.
        s_min: an estimated s2 below this (m^2), or fewer than 3 robots, is unusable: the
            robot holds still for that tick.
        rate_hz: how often a robot updates and publishes its estimate; 0: at its control
            ticks only, with its state.  Above the control rate it publishes estimate
            messages between its states (faster consensus, more messages).
        moving_frame: while the group follows a trajectory, run the estimator in the
            frame of its reference x_d(t) (docs/consensus.md section 8).
        cell_m: the side of the cells the estimate messages are published in and heard
            from (3 x 3 of them), m; 0: the robots' own cells (those of their states).
    """

    k_p: float = 33.0
    k_i: float = 19.5
    gamma: float = 0.6
    dt_max: float = 1.0 / 30.0
    t_stale: float = 0.3
    t_dead: float = 1.5
    warmup_s: float = 1.0
    s_min: float = 0.01
    rate_hz: float = 30.0
    moving_frame: bool = True
    cell_m: float = 0.0

    @classmethod
    def at_control_rate(cls) -> EstimatorParams:
        """Estimates sent with the robots' states only (8-15 Hz): the gains of
        docs/consensus.md section 2 for steps of up to 1/8 s, and a longer warm-up."""
        return cls(k_p=11.0, k_i=6.5, gamma=0.2, dt_max=0.125, warmup_s=2.0, rate_hz=0.0)


def phi(x: float, y: float) -> list[float]:
    """The moments of one point, ``(x, y, x^2, x y, y^2)`` (docs/consensus.md section 1)."""
    return [x, y, x * x, x * y, y * y]


def extrapolated(z, q, u, age_s: float) -> list[float]:
    """A neighbour's estimate moved on by its age (docs/consensus.md section 2, step 3):
    ``z_j + phi(q_j + u_j age) - phi(q_j)``, exact for a constant velocity since it was
    sent; the stress channels as sent.

    Args:
        z: (CHANNELS,) the neighbour's estimate as sent.
        q: (2,) its reference point as sent.
        u: (2,) its velocity as sent.
        age_s: now minus its send time, s (>= 0).
    """
    x, y = float(q[0]), float(q[1])
    dx, dy = float(u[0]) * age_s, float(u[1]) * age_s
    nx, ny = x + dx, y + dy
    return [z[0] + dx, z[1] + dy, z[2] + nx * nx - x * x, z[3] + nx * ny - x * y,
            z[4] + ny * ny - y * y, *z[MOMENTS:]]


#: A frame of the plane, ``q = c + A p``: ``(c1, c2, a11, a12, a21, a22)``.
Frame = tuple[float, float, float, float, float, float]


def frame_of(x) -> Frame | None:
    """The frame of the ellipse of abstract state ``x`` (docs/consensus.md section 8):
    its centre, and ``A = R(theta) diag(sqrt s1, sqrt s2)``, so that a group in that
    state has coordinates ``p`` of mean 0 and covariance I; None when s1 or s2 <= 0.

    Args:
        x: (5,) the abstract state (mu1, mu2, theta, s1, s2).
    """
    s1, s2 = float(x[3]), float(x[4])
    if not (s1 > 0.0 and s2 > 0.0):
        return None
    c, s = math.cos(float(x[2])), math.sin(float(x[2]))
    r1, r2 = math.sqrt(s1), math.sqrt(s2)
    return (float(x[0]), float(x[1]), c * r1, -s * r2, s * r1, c * r2)


def _affine(z, a: float, b: float, c: float, d: float, t1: float, t2: float,
            linear: bool) -> list[float]:
    """The moments of ``M q + t`` from those of q (M = [[a, b], [c, d]]); ``linear``:
    the map's linear part only (for differences of moments, e.g. the integrator)."""
    e1, e2, xx, xy, yy = (float(v) for v in z[:MOMENTS])
    m1, m2 = a * e1 + b * e2, c * e1 + d * e2
    nxx = a * a * xx + 2 * a * b * xy + b * b * yy + 2 * m1 * t1
    nxy = a * c * xx + (a * d + b * c) * xy + b * d * yy + m1 * t2 + m2 * t1
    nyy = c * c * xx + 2 * c * d * xy + d * d * yy + 2 * m2 * t2
    if not linear:
        m1, m2 = m1 + t1, m2 + t2
        nxx, nxy, nyy = nxx + t1 * t1, nxy + t1 * t2, nyy + t2 * t2
    return [m1, m2, nxx, nxy, nyy, *z[MOMENTS:]]


def into_frame(z, f: Frame, linear: bool = False) -> list[float]:
    """Moments of q (the first MOMENTS channels of ``z``) as moments of the frame's
    coordinates ``p = A^-1 (q - c)``; the other channels as they are."""
    c1, c2, a11, a12, a21, a22 = f
    det = a11 * a22 - a12 * a21
    b11, b12, b21, b22 = a22 / det, -a12 / det, -a21 / det, a11 / det
    return _affine(z, b11, b12, b21, b22, -(b11 * c1 + b12 * c2), -(b21 * c1 + b22 * c2),
                   linear)


def out_of_frame(z, f: Frame, linear: bool = False) -> list[float]:
    """The inverse of :func:`into_frame`: moments of ``q = c + A p`` from those of p."""
    c1, c2, a11, a12, a21, a22 = f
    return _affine(z, a11, a12, a21, a22, c1, c2, linear)


def metropolis(d_i: int, d_j: int) -> float:
    """The weight of link i-j: ``1 / (1 + max(d_i, d_j))`` (symmetric once both ends know
    their current degrees; the Laplacian's eigenvalues then lie in [0, 2))."""
    return 1.0 / (1.0 + max(d_i, d_j))


def pi_ff_update(z, eta, phi_now, phi_prev, dt: float, neighbours, params: EstimatorParams
                 ) -> tuple[list[float], list[float]]:
    """One estimator step of robot i (docs/consensus.md section 2, steps 2, 4 and 5).

    Args:
        z: (CHANNELS,) the robot's estimate of the group's mean values (moments and
            stress).
        eta: (CHANNELS,) its integrator.
        phi_now: (CHANNELS,) its own values now.
        phi_prev: (CHANNELS,) its own values at its previous step.
        dt: time since its previous step, s (clipped to ``params.dt_max`` here).
        neighbours: ``(w_ij, zhat_j, eta_j)`` for each neighbour in use: the Metropolis
            weight, the extrapolated estimate and the integrator, each (CHANNELS,).
        params: the gains.

    Returns:
        ``(z, eta)`` after the step, lists of CHANNELS floats.
    """
    dt = min(max(dt, 0.0), params.dt_max)
    nch = len(z)
    zf = [z[k] + phi_now[k] - phi_prev[k] for k in range(nch)]  # feed-forward
    e = [0.0] * nch
    g = [0.0] * nch
    for w, zh, ej in neighbours:
        for k in range(nch):
            e[k] += w * (zh[k] - zf[k])
            g[k] += w * (eta[k] - ej[k])
    kp, ki, gam = params.k_p, params.k_i, params.gamma
    z_new = [zf[k] + dt * (gam * (phi_now[k] - zf[k]) + kp * e[k] + ki * g[k])
             for k in range(nch)]
    eta_new = [eta[k] + dt * ki * e[k] for k in range(nch)]
    return z_new, eta_new


def abstract_of_moments(z, n: float, s_min: float = 0.0) -> np.ndarray | None:
    """The abstract state of a group of ``n`` robots whose mean moments are ``z``
    (docs/consensus.md section 4, docs/math.md section 1): centroid, principal axes
    with s1 >= s2 and theta in (-pi/2, pi/2], sample variances (divisor n - 1).

    Args:
        z: (5,) mean of (x, y, x^2, x y, y^2).
        n: the group's size (>= 3 for a usable state).
        s_min: the least usable s2, m^2.

    Returns:
        (5,) x, or None when it is unusable: n < 3, or s2 < s_min (the control law
        divides by s2), or not finite.
    """
    if n < 3:
        return None
    m1, m2 = float(z[0]), float(z[1])
    cxx, cxy, cyy = float(z[2]) - m1 * m1, float(z[3]) - m1 * m2, float(z[4]) - m2 * m2
    k = n / (n - 1.0)
    cxx, cxy, cyy = k * cxx, k * cxy, k * cyy
    theta = 0.5 * math.atan2(2.0 * cxy, cxx - cyy)
    if theta <= -math.pi / 2 + 1e-15:
        theta = math.pi / 2
    c = 0.5 * (cxx + cyy)
    r = math.hypot(0.5 * (cxx - cyy), cxy)
    s1, s2 = c + r, c - r
    if not (math.isfinite(s1) and math.isfinite(m1) and math.isfinite(m2)) or s2 < s_min \
            or s2 <= 0.0:
        return None
    return np.array([m1, m2, theta, s1, s2])


def stable_gains(k_p: float, k_i: float, gamma: float, dt: float, lam_max: float = 2.0,
                 samples: int = 400) -> bool:
    """True if synchronous Euler steps of length ``dt`` are stable for every Laplacian
    eigenvalue in (0, lam_max] (the Jury test of docs/consensus.md section 2)."""
    for lam in np.linspace(lam_max / samples, lam_max, samples):
        a = gamma + k_p * lam
        b = dt * k_i * k_i * lam * lam
        if not (b < a and dt * a < 2.0 + dt * b / 2.0):
            return False
    return True


class MembershipFlood:
    """How many robots are in the group, without a leader (docs/consensus.md section 3).

    Each robot keeps, for every robot it has heard of (directly or relayed), the highest
    heartbeat (its estimator steps) and the local time that heartbeat last rose.
    Merging a neighbour's table keeps the higher heartbeat of each; a robot whose
    heartbeat has not risen for ``t_dead`` has left the count.  A split graph counts its
    component.  The heartbeat of a robot that left is kept (only the fresh entries are
    published): a neighbour that forgets it later and still relays it cannot bring it
    back, since a heartbeat counts only when it rises.
    """

    def __init__(self, own_id: int) -> None:
        self.own_id = own_id
        self.seq: dict[int, int] = {}
        self.seen_s: dict[int, float] = {}
        self._fresh: list[tuple[int, int]] = []

    def reset(self) -> None:
        """Forget everyone (a new group)."""
        self.seq.clear()
        self.seen_s.clear()
        self._fresh = []

    def beat(self, seq: int, t_s: float) -> None:
        """Our own heartbeat."""
        self.seq[self.own_id] = seq
        self.seen_s[self.own_id] = t_s

    def merge(self, pairs, t_s: float) -> None:
        """A neighbour's table: ``(id, seq)`` pairs."""
        seq, seen = self.seq, self.seen_s
        for rid, s in pairs:
            if s > seq.get(rid, -1):
                seq[rid] = s
                seen[rid] = t_s

    def count(self, t_s: float, t_dead: float) -> int:
        """Robots whose heartbeat rose within ``t_dead`` (ourselves included); the table
        to publish (:meth:`pairs`) is those."""
        seq = self.seq
        self._fresh = sorted((rid, seq[rid]) for rid, t in self.seen_s.items()
                             if t_s - t <= t_dead)
        return len(self._fresh)

    def pairs(self) -> list[tuple[int, int]]:
        """The fresh part of the table as of the last :meth:`count`, ``(id, heartbeat)``
        sorted by id."""
        return list(self._fresh)
