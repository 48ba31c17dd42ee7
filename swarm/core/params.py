"""Default physical and control parameters: the one place for these numbers.

Paper parameters (Sec. VII-B, docs/math.md section 6): K = diag(1, 1, 0.8, 0.8, 0.8),
r = 0.15 m, eps_s = 0.1 m, l = 0.1 m, v_max = 0.3 m/s, omega_max = 1 rad/s, so
rho = r + l = 0.25 m and epsilon = 2 rho + eps_s = 0.6 m (docs/math.md section 8).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["RobotParams", "ControlParams", "PAPER_GAINS", "SAFETY_RULES", "clearance_reach",
           "drive_limit_s"]

#: The safety rules of the QP (docs/math.md section 6): ControlParams.safety.
SAFETY_RULES = ("barrier", "reciprocal", "paper")

#: Diagonal of the paper's gain matrix K.
PAPER_GAINS = (1.0, 1.0, 0.8, 0.8, 0.8)


@dataclass(frozen=True, slots=True)
class RobotParams:
    """A differential-drive robot driven through the off-axle point P."""

    radius_m: float = 0.15
    offset_m: float = 0.1
    safety_margin_m: float = 0.1
    v_max_mps: float = 0.3
    omega_max_radps: float = 1.0

    @property
    def rho(self) -> float:
        """Radius of the disc about P that contains the robot: rho = r + l."""
        return self.radius_m + self.offset_m

    @property
    def epsilon(self) -> float:
        """Sensing/activation distance epsilon = 2 rho + eps_s."""
        return 2 * self.rho + self.safety_margin_m

    @property
    def top_speed_mps(self) -> float:
        """Largest speed of P: the corner of the speed rectangle."""
        return math.hypot(self.v_max_mps, self.offset_m * self.omega_max_radps)


@dataclass(frozen=True, slots=True)
class ControlParams:
    """Controller settings shared by the agents and the twin.

    safety (docs/math.md section 6): "barrier" (each robot of a pair lets the pair close
    at most alpha (d - D) with D its safety distance epsilon, and pushes apart inside it:
    a discrete-time barrier), "reciprocal" (each robot of a pair imposes
    (q_i - q_j).u_i >= 0 within the activation radius, which implies the paper's row (10)
    for the pair and always admits u = 0, note (a)) or "paper" ((q_i - q_j).u_i >=
    (q_i - q_j).u_j with the neighbour's broadcast velocity, eq. (15), which can be
    infeasible and lets two reactive robots chatter toward each other).

    barrier_rate: alpha, 1/s (at most 1/(2 dt) for a robot of period dt).

    clearance_gain, clearance_m (docs/math.md section 6, "Clearance"): robots of a group
    closer than epsilon + clearance_m push each other apart at clearance_gain (1/s) times
    the shortfall, in the null space of the abstraction map (0: no push).
    """

    gains: tuple[float, ...] = PAPER_GAINS
    safety: str = "barrier"
    barrier_rate: float = 4.0
    clearance_gain: float = 1.0
    clearance_m: float = 0.2
    watchdog_s: float = 0.5
    max_neighbours: int = 16
    recovery_gain: float = 1.0
    #: how long a neighbour's last state is dead-reckoned by its velocity (s); the
    #: scenario lowers it to two periods of its fastest robot
    #: (:func:`swarm.nodes.from_scenario.robot_configs`), so that the disc of what it may
    #: have moved unseen stays exact (docs/math.md section 6, "Under any load")
    max_extrapolation_s: float = 1.0
    #: the drive watchdog: a body drives a command for at most this many of its robot's
    #: periods after the tick that chose it, then its wheels stop; the safety rows are
    #: built for a command that runs this long (docs/math.md section 6, "Under any load")
    drive_watchdog_periods: float = 1.25
    #: a robot whose live neighbours' states are older than this at the median stops (it
    #: hears nothing fresh: its own loop or its link was stalled, or all news comes late;
    #: below (cell - 2 rho) / (2 v_top) = 0.79 s, so that a robot entering its cells
    #: unheard cannot reach it first, docs/math.md section 6, "Under any load")
    deaf_s: float = 0.5
    # deadlock (docs/math.md section 5, "Deadlock"): a robot that wants to move
    # (|u*| >= stuck_min_speed) but moves at less than stuck_ratio |u*| with rows active
    # for stuck_after_s, while its group's L fell by less than stuck_progress of itself,
    # is stuck; it then detours (unless detour is off) for at most detour_max_s, or until
    # nothing blocks u* any more; one stuck against bodies goes round them for at most
    # escape_max_s
    detour: bool = True
    stuck_after_s: float = 1.0
    stuck_progress: float = 0.2
    stuck_ratio: float = 0.2
    stuck_min_speed: float = 0.03
    detour_max_s: float = 4.0
    escape_max_s: float = 20.0

    def gain_matrix(self) -> np.ndarray:
        """K as a (5, 5) array."""
        return np.diag(np.asarray(self.gains, dtype=float))


def drive_limit_s(control: ControlParams, period_s: float) -> float:
    """The drive watchdog's limit for a robot of period ``period_s``: how long its body
    drives one command (s; docs/math.md section 6, "Under any load")."""
    return control.drive_watchdog_periods * period_s


def clearance_reach(robot: RobotParams, control: ControlParams) -> float:
    """d_c: robots of a group closer than this push apart (docs/math.md section 6)."""
    return robot.epsilon + control.clearance_m
