"""The per-robot safety QP (paper eq. (15)) solved with PIQP, always feasible.

    minimise   |u - u*|^2 + w_c s_c + w_s s_s + (tiny) (s_c^2 + s_s^2)
    subject to a . u + s_c >= b_c                     (convergence row, docs/math.md section 5;
                                                       b_c = 0 for a set point, section 12)
               n_j . u + s_s >= b_j     for each row j (safety rows, docs/math.md section 6)
               |e . u| <= v_max, |n . u| <= l omega_max (speed set U, hard; docs/math.md section 8)
               s_c, s_s >= 0

Variables are z = (u_x, u_y, s_c, s_s), in the inertial frame (the pairwise rows
do not depend on the frame, docs/math.md section 6, and the speed set is a rectangle
turned with the robot's heading).  The slacks carry linear (exact-penalty)
weights, so a slack is zero whenever the hard problem is feasible and the
weight exceeds the row's multiplier; the safety weight is much larger than
the convergence weight, so the convergence row is relaxed first and the
collision rows last.  A single slack is shared by all safety rows: relaxing
them minimises the worst violation, and the problem keeps a fixed size.

A few dense PIQP solvers per robot, each with a fixed row count; unused rows are padded
as ``0 . z >= -1`` (infinities warn on every update).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import piqp

__all__ = ["QPReport", "SafetyQP", "QP_STATUS"]

#: Status strings reported on the wire and in summaries.
QP_STATUS = ("solved", "relaxed", "fallback")

_INF = 1e30
_ACTIVE_TOL = 1e-6
_SLACK_TOL = 1e-7
_RETRY_FACTOR = 1e4


@dataclass(slots=True)
class QPReport:
    """What one solve did.

    status: "solved" (hard problem feasible, optimum found), "relaxed" (a slack
    was used: the hard problem was infeasible) or "fallback" (PIQP failed; the
    caller stops the robot).
    """

    status: str
    hard_feasible: bool
    convergence_active: bool
    convergence_relaxed: bool
    safety_active: int
    safety_relaxed: bool
    slack_convergence: float
    slack_safety: float
    iterations: int


class _Dense:
    """One PIQP dense solver with a fixed number of safety rows."""

    def __init__(self, rows: int, w_convergence: float, w_safety: float) -> None:
        self.rows = rows
        m = 1 + rows + 2
        self.P = np.asfortranarray(np.diag([2.0, 2.0, 1e-4, 1e-4]))
        self.c = np.array([0.0, 0.0, w_convergence, w_safety])
        self.G = np.zeros((m, 4), order="F")
        self.G[0, 2] = 1.0
        self.hl = np.full(m, -1.0)
        self.hu = np.full(m, _INF)
        self.solver = piqp.DenseSolver()
        st = self.solver.settings
        st.verbose = False
        st.max_iter = 50
        st.eps_abs = 1e-10
        st.eps_rel = 0.0
        st.preconditioner_iter = 0
        # the duality-gap test is what makes "solved" mean "at the optimum": without it
        # PIQP stopped up to 5e-3 away on about 1 % of instances
        st.check_duality_gap = True
        st.eps_duality_gap_abs = 1e-10
        st.eps_duality_gap_rel = 0.0
        self.solver.setup(self.P, self.c, None, None, self.G, self.hl, self.hu,
                          np.array([-_INF, -_INF, 0.0, 0.0]), np.full(4, _INF))
        self.n_rows = 0
        self.sigma = 1.0

    def run(self, update_p: bool):
        if update_p:
            self.solver.update(P=self.P, c=self.c, G=self.G, h_l=self.hl, h_u=self.hu)
        else:
            self.solver.update(c=self.c, G=self.G, h_l=self.hl, h_u=self.hu)
        status = self.solver.solve()
        return status, self.solver.result

    def run_without_gap_test(self):
        """The same problem again, without the duality-gap test (see :meth:`SafetyQP.solve`)."""
        st = self.solver.settings
        st.check_duality_gap = False
        try:
            return self.run(False)
        finally:
            st.check_duality_gap = True


def _buckets(max_rows: int) -> tuple[int, ...]:
    """Row counts of the solvers: 2, 4, 8, ... below max_rows, and max_rows."""
    out, b = [], 2
    while b < max_rows:
        out.append(b)
        b *= 2
    return tuple(out) + (max_rows,)


class SafetyQP:
    """A robot's reusable PIQP dense solvers.

    The problem's size is fixed per solver (PIQP's dense ``update`` keeps its sizes):
    one solver for each of a few row counts (2, 4, 8, ... up to ``max_rows``), set up on
    first use, and each tick takes the smallest that holds its rows.  A solver with the
    few rows a tick has costs a third less than one padded to ``max_rows``
    (``bench/bench_tick.py``); the padding rows ``0 . z >= -1`` change no solution.

    Args:
        max_rows: at most this many safety rows; callers pass the closest neighbours
            first and rows beyond this are dropped.
        w_convergence: linear penalty on the convergence slack.
        w_safety: linear penalty on the safety slack (much larger).
    """

    def __init__(
        self, max_rows: int = 16, w_convergence: float = 100.0, w_safety: float = 10000.0
    ) -> None:
        if max_rows < 1:
            raise ValueError("max_rows must be >= 1")
        self.max_rows = max_rows
        self.w = (w_convergence, w_safety)
        self._sizes = _buckets(max_rows)
        self._dense: dict[int, _Dense] = {}

    def _for(self, m: int) -> _Dense:
        for b in self._sizes:
            if b >= m:
                break
        d = self._dense.get(b)
        if d is None:
            d = self._dense[b] = _Dense(b, *self.w)
        return d

    def solve(
        self,
        u_star,
        a,
        safety_normals,
        safety_bounds,
        box_rows: np.ndarray,
        box_half: np.ndarray,
        a_bound: float = 0.0,
    ) -> tuple[np.ndarray, QPReport]:
        """Solve the QP of one tick.

        A tuned hot path (every robot, every tick): one function on purpose, so that a
        tick makes no calls it does not need (docs/limitations.md, "Speed").

        Args:
            u_star: (2,) unconstrained optimum u* (inertial).
            a: (2,) inertial convergence row, or None when there is nothing to
                converge to (|a| ~ 0); it is normalised here.
            safety_normals: (M, 2) unit normals n_j = (q_i - q_j)/|q_i - q_j| (an array,
                or a sequence of pairs).
            safety_bounds: (M,) right-hand sides b_j of n_j . u >= b_j.
            box_rows: (2, 2) rows e and n of the speed set.
            box_half: (2,) half-widths (v_max, l omega_max).
            a_bound: the convergence row is a . u >= a_bound (0 for a set point; a
                trajectory's a . u_ff, docs/math.md section 12).

        Returns:
            (u (2,), report).  u is a copy; on fallback it is zero.
        """
        m = len(safety_normals)
        # piqp's update() does not check sizes and solves a wrong problem on a bad shape
        try:
            bad = len(safety_bounds) != m or any(len(r) != 2 for r in safety_normals) or \
                any(hasattr(b, "__len__") for b in safety_bounds)
        except TypeError:
            bad = True
        if bad or len(u_star) != 2 or (a is not None and len(a) != 2) or \
                np.shape(box_rows) != (2, 2) or len(box_half) != 2:
            raise ValueError("safety rows must be (M, 2) with bounds (M,); u_star and a "
                             "(2,), box_rows (2, 2), box_half (2,)")
        u0, u1 = float(u_star[0]), float(u_star[1])
        if m > self.max_rows:
            m = self.max_rows
        d = self._for(m)
        G, hl, hu, c = d.G, d.hl, d.hu, d.c
        # The objective is divided by sigma = max(1, |u*|) (same minimiser), so that the
        # multipliers of the rows stay O(1) however far the goal is and the exact-penalty
        # weights above them hold: a slack is then used only when the hard problem is
        # infeasible.
        sigma = max(1.0, math.hypot(u0, u1))
        update_p = sigma != d.sigma
        if update_p:
            d.sigma = sigma
            d.P[0, 0] = d.P[1, 1] = 2.0 / sigma
        c[0] = -2.0 * u0 / sigma
        c[1] = -2.0 * u1 / sigma
        a0, a1 = (0.0, 0.0) if a is None else (float(a[0]), float(a[1]))
        na = math.hypot(a0, a1)
        if na > 1e-12:
            ca, sa = a0 / na, a1 / na
            G[0, 0] = ca
            G[0, 1] = sa
            hl[0] = float(a_bound) / na
        else:
            ca = sa = 0.0
            G[0, 0] = G[0, 1] = 0.0
            hl[0] = -1.0
        # safety rows 1..rows: real rows first, then padding 0 . z >= -1
        rows = [(float(safety_normals[j][0]), float(safety_normals[j][1]),
                 float(safety_bounds[j])) for j in range(m)]
        for j, (nx, ny, b) in enumerate(rows, 1):
            G[j, 0] = nx
            G[j, 1] = ny
            G[j, 3] = 1.0
            hl[j] = b
        if d.n_rows > m:
            G[1 + m: 1 + d.n_rows, :] = 0.0
            hl[1 + m: 1 + d.n_rows] = -1.0
        d.n_rows = m
        r = 1 + d.rows
        G[r: r + 2, 0:2] = box_rows
        hl[r] = -box_half[0]
        hl[r + 1] = -box_half[1]
        hu[r] = box_half[0]
        hu[r + 1] = box_half[1]
        status, res = d.run(update_p)
        if status != piqp.PIQP_SOLVED:
            # at a degenerate optimum (several rows through it: a robot wedged between two
            # bodies, u = 0 the only feasible point) the duality gap may not close to its
            # tolerance within the iterations although the iterate is the optimum
            status, res = d.run_without_gap_test()
        z = res.x
        z0, z1, z2, z3 = float(z[0]), float(z[1]), float(z[2]), float(z[3])
        if status == piqp.PIQP_SOLVED and (z2 > _SLACK_TOL or z3 > _SLACK_TOL):
            # A slack was used: the hard problem is infeasible, or a row's multiplier
            # exceeded its exact-penalty weight (two rows meeting at a very small angle).
            # Solve once more with much larger weights before calling it infeasible.
            # If that solve does not converge (the weights make it stiff), the first
            # answer stands: it is optimal for the first weights, slack and all.
            c[2:] *= _RETRY_FACTOR
            status2, res2 = d.run(True)
            c[2:] /= _RETRY_FACTOR
            z = res2.x
            if status2 == piqp.PIQP_SOLVED and all(math.isfinite(float(v)) for v in z):
                status, res = status2, res2
                z0, z1, z2, z3 = float(z[0]), float(z[1]), float(z[2]), float(z[3])
        if status != piqp.PIQP_SOLVED or not (math.isfinite(z0) and math.isfinite(z1)
                                              and math.isfinite(z2) and math.isfinite(z3)):
            return np.zeros(2), QPReport("fallback", False, False, False, 0, False,
                                         math.nan, math.nan, int(res.info.iter))
        s_c = max(z2, 0.0)
        s_s = max(z3, 0.0)
        conv_relaxed = s_c > _SLACK_TOL
        safe_relaxed = s_s > _SLACK_TOL
        conv_active = na > 1e-12 and (ca * z0 + sa * z1 + s_c - hl[0]) <= _ACTIVE_TOL
        n_active = 0
        for nx, ny, b in rows:
            if nx * z0 + ny * z1 + s_s - b <= _ACTIVE_TOL:
                n_active += 1
        relaxed = conv_relaxed or safe_relaxed
        return np.array([z0, z1]), QPReport(
            "relaxed" if relaxed else "solved",
            not relaxed,
            bool(conv_active),
            conv_relaxed,
            n_active,
            safe_relaxed,
            s_c,
            s_s,
            int(res.info.iter),
        )
