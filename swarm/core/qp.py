"""The per-robot safety QP (paper eq. (15)) solved with PIQP, always feasible.

    minimise   |u - u*|^2 + w_c s_c + w_s s_s + (tiny) (s_c^2 + s_s^2)
    subject to a . u + s_c >= 0                       (convergence row, MATH.md section 5)
               n_j . u + s_s >= b_j     for each row j (safety rows, MATH.md section 6)
               |e . u| <= v_max, |n . u| <= l omega_max (speed set U, hard; MATH.md section 8)
               s_c, s_s >= 0

Variables are z = (u_x, u_y, s_c, s_s), in the inertial frame (the pairwise rows
do not depend on the frame, MATH.md section 6, and the speed set is a rectangle
turned with the robot's heading).  The slacks carry linear (exact-penalty)
weights, so a slack is zero whenever the hard problem is feasible and the
weight exceeds the row's multiplier; the safety weight is much larger than
the convergence weight, so the convergence row is relaxed first and the
collision rows last.  A single slack is shared by all safety rows: relaxing
them minimises the worst violation, and the problem keeps a fixed size.

One dense PIQP solver per robot with a fixed row count; unused rows are padded
as ``0 . z >= -1`` (DESIGN.md section 5: infinities warn on every update).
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


class SafetyQP:
    """A reusable PIQP dense solver for one robot.

    Args:
        max_rows: the fixed number of safety rows; callers pass the closest
            neighbours first and rows beyond this are dropped.
        w_convergence: linear penalty on the convergence slack.
        w_safety: linear penalty on the safety slack (much larger).
    """

    def __init__(
        self, max_rows: int = 16, w_convergence: float = 100.0, w_safety: float = 10000.0
    ) -> None:
        if max_rows < 1:
            raise ValueError("max_rows must be >= 1")
        self.max_rows = max_rows
        m = 1 + max_rows + 2
        self._P = np.asfortranarray(np.diag([2.0, 2.0, 1e-4, 1e-4]))
        self._c = np.array([0.0, 0.0, w_convergence, w_safety])
        self._G = np.zeros((m, 4), order="F")
        self._G[0, 2] = 1.0
        self._G[1 : 1 + max_rows, 3] = 0.0
        self._hl = np.full(m, -1.0)
        self._hu = np.full(m, _INF)
        self._xl = np.array([-_INF, -_INF, 0.0, 0.0])
        self._xu = np.full(4, _INF)
        self._solver = piqp.DenseSolver()
        st = self._solver.settings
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
        self._solver.setup(self._P, self._c, None, None, self._G, self._hl, self._hu,
                           self._xl, self._xu)
        self._n_rows = 0
        self._sigma = 1.0

    def _run(self, G: np.ndarray, hl: np.ndarray, hu: np.ndarray, update_p: bool = True):
        if update_p:
            self._solver.update(P=self._P, c=self._c, G=G, h_l=hl, h_u=hu)
        else:
            self._solver.update(c=self._c, G=G, h_l=hl, h_u=hu)
        status = self._solver.solve()
        return status, self._solver.result

    def solve(
        self,
        u_star: np.ndarray,
        a: np.ndarray | None,
        safety_normals: np.ndarray,
        safety_bounds: np.ndarray,
        box_rows: np.ndarray,
        box_half: np.ndarray,
    ) -> tuple[np.ndarray, QPReport]:
        """Solve the QP of one tick.

        Args:
            u_star: (2,) unconstrained optimum u* (inertial).
            a: (2,) inertial convergence row, or None when there is nothing to
                converge to (|a| ~ 0); it is normalised here.
            safety_normals: (M, 2) unit normals n_j = (q_i - q_j)/|q_i - q_j|.
            safety_bounds: (M,) right-hand sides b_j of n_j . u >= b_j.
            box_rows: (2, 2) rows e and n of the speed set.
            box_half: (2,) half-widths (v_max, l omega_max).

        Returns:
            (u (2,), report).  u is a copy; on fallback it is zero.
        """
        m = safety_normals.shape[0] if safety_normals.ndim == 2 else -1
        if safety_normals.shape != (m, 2) or safety_bounds.shape != (m,):
            raise ValueError("safety rows must be (M, 2) with bounds (M,)")
        # piqp's update() does not check sizes and solves a wrong problem on a bad shape
        if len(u_star) != 2 or (a is not None and len(a) != 2) or \
                np.shape(box_rows) != (2, 2) or len(box_half) != 2:
            raise ValueError("u_star and a must be (2,), box_rows (2, 2), box_half (2,)")
        u0, u1 = float(u_star[0]), float(u_star[1])
        if m > self.max_rows:
            m = self.max_rows
        G, hl, hu = self._G, self._hl, self._hu
        # The objective is divided by sigma = max(1, |u*|) (same minimiser), so that the
        # multipliers of the rows stay O(1) however far the goal is and the exact-penalty
        # weights above them hold: a slack is then used only when the hard problem is
        # infeasible.
        sigma = max(1.0, math.hypot(u0, u1))
        update_p = sigma != self._sigma
        if update_p:
            self._sigma = sigma
            self._P[0, 0] = self._P[1, 1] = 2.0 / sigma
        self._c[0] = -2.0 * u0 / sigma
        self._c[1] = -2.0 * u1 / sigma
        a0, a1 = (0.0, 0.0) if a is None else (float(a[0]), float(a[1]))
        na = math.hypot(a0, a1)
        if na > 1e-12:
            G[0, 0] = a0 / na
            G[0, 1] = a1 / na
            hl[0] = 0.0
        else:
            G[0, 0] = G[0, 1] = 0.0
            hl[0] = -1.0
        # safety rows 1..max_rows: real rows first, then padding 0 . z >= -1
        G[1 : 1 + m, 0:2] = safety_normals[:m]
        G[1 : 1 + m, 3] = 1.0
        hl[1 : 1 + m] = safety_bounds[:m]
        if self._n_rows > m:
            G[1 + m : 1 + self._n_rows, :] = 0.0
            hl[1 + m : 1 + self._n_rows] = -1.0
        self._n_rows = m
        r = 1 + self.max_rows
        G[r : r + 2, 0:2] = box_rows
        hl[r : r + 2] = -box_half
        hu[r : r + 2] = box_half
        status, res = self._run(G, hl, hu, update_p)
        z = res.x.copy()  # result.x is a view that the next solve overwrites
        if status == piqp.PIQP_SOLVED and (z[2] > _SLACK_TOL or z[3] > _SLACK_TOL):
            # A slack was used: the hard problem is infeasible, or a row's multiplier
            # exceeded its exact-penalty weight (two rows meeting at a very small angle).
            # Solve once more with much larger weights before calling it infeasible.
            self._c[2:] *= _RETRY_FACTOR
            status, res = self._run(G, hl, hu)
            self._c[2:] /= _RETRY_FACTOR
            z = res.x.copy()
        z0, z1, z2, z3 = float(z[0]), float(z[1]), float(z[2]), float(z[3])
        if status != piqp.PIQP_SOLVED or not (math.isfinite(z0) and math.isfinite(z1)
                                              and math.isfinite(z2) and math.isfinite(z3)):
            return np.zeros(2), QPReport("fallback", False, False, False, 0, False,
                                         math.nan, math.nan, int(res.info.iter))
        u = z[:2]
        s_c = max(z2, 0.0)
        s_s = max(z3, 0.0)
        conv_relaxed = s_c > _SLACK_TOL
        safe_relaxed = s_s > _SLACK_TOL
        conv_active = na > 1e-12 and (G[0, 0] * z0 + G[0, 1] * z1 + s_c) <= _ACTIVE_TOL
        if m:
            resid = safety_normals[:m] @ u + s_s - safety_bounds[:m]
            n_active = int(np.count_nonzero(resid <= _ACTIVE_TOL))
        else:
            n_active = 0
        relaxed = conv_relaxed or safe_relaxed
        return u, QPReport(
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
