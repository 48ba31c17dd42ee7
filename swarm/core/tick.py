"""The control tick: one pure function shared by the agent processes and the twin.

``control_tick(own pose, neighbour states with ages, abstract state, goal,
parameters, solver) -> TickResult``.  The process around it only adds timing,
I/O and state keeping (STYLE.md, "The control tick").

Per tick (DESIGN.md section 2): minimum-energy velocity (MATH.md section 3),
convergence row (section 5), pairwise safety rows for neighbours within the
activation radius (section 6, note (b)), the QP with the exact speed set U
(section 8), and the map to (v, omega) with a last saturation guard.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass

import numpy as np

from swarm.core.control import commanded_zeta, convergence_matrix, nu_star_matrix
from swarm.core.drive import drive_to_velocity, saturate, speed_set, velocity_to_drive
from swarm.core.params import ControlParams, RobotParams
from swarm.core.qp import QPReport, SafetyQP

__all__ = ["Neighbours", "TickResult", "control_tick", "stop_tick", "safety_rows", "NO_NEIGHBOURS"]


@dataclass(slots=True)
class Neighbours:
    """What a robot knows of the robots around it (latest message of each).

    ids: (M,) robot ids; positions: (M, 2) reference points P as published;
    velocities: (M, 2) inertial velocities u as published; ages: (M,) seconds
    since each was sent; static: (M,) True for bodies that no longer move (a
    dead or frozen robot, kept as an obstacle at its last known position).
    """

    ids: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    ages: np.ndarray
    static: np.ndarray

    @staticmethod
    def empty() -> Neighbours:
        return Neighbours(
            np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0),
            np.zeros(0, dtype=bool),
        )


NO_NEIGHBOURS = Neighbours.empty()


@dataclass(slots=True)
class TickResult:
    """The command of one tick and what the solver did (the agent's report)."""

    v: float
    omega: float
    u: np.ndarray  # (2,) inertial velocity of P that (v, omega) produces
    u_star: np.ndarray  # (2,) unconstrained optimum, inertial
    nu: np.ndarray  # (2,) u in the group frame
    nu_star: np.ndarray  # (2,) nu* in the group frame (paper's Fig. 4, 5)
    report: QPReport
    neighbours_in_range: int
    neighbour_age_s: float  # median age of the neighbour states in range, -1 if none
    convergence_value: float  # a_i . u (>= 0 when the row held)
    nu_star_violates: bool  # a_i . nu* < 0: Proposition 1 fails here (MATH.md 5)
    mode: str  # "run" or the reason for stopping


def safety_rows(
    q: np.ndarray,
    neighbours: Neighbours,
    robot: RobotParams,
    control: ControlParams,
    dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Pairwise safety rows n_j . u >= b_j for neighbours in range (MATH.md section 6).

    The neighbour's position is extrapolated by its age (q_j + u_j * age, age
    capped); a row is active within epsilon plus the distance the pair can close
    in one tick (2 v_max dt, note (b)) plus what the neighbour may have moved
    unseen (its top speed times its age).  In "reciprocal" mode b_j = 0 (note
    (a)); in "paper" mode b_j = n_j . u_j.  Inside the required separation
    2 rho (grown by the age margin) a recovery term k (D - d) pushes apart.

    Args:
        q: (2,) own reference point.
        neighbours: states of the others.
        robot, control: parameters.
        dt: own control period (s).

    Returns:
        (normals (M', 2), bounds (M',), selected (M',) indices into
        ``neighbours``) sorted by distance, closest first.
    """
    if neighbours.ids.shape[0] == 0:
        return _NO_ROWS
    # effective extrapolation time: the capped age for moving robots, 0 for static bodies
    w = np.minimum(np.maximum(neighbours.ages, 0.0), control.max_extrapolation_s)
    w[neighbours.static] = 0.0
    d = q - (neighbours.positions + neighbours.velocities * w[:, None])
    dist = np.hypot(d[:, 0], d[:, 1])
    top = robot.top_speed_mps
    margin = top * w
    sel = np.flatnonzero(dist <= margin + (robot.epsilon + 2.0 * top * dt))
    if sel.size == 0:
        return _NO_ROWS
    if sel.size > 1:
        sel = sel[np.argsort(dist[sel], kind="stable")]
    dd = dist[sel]
    normals = d[sel] / np.maximum(dd, 1e-9)[:, None]
    normals[dd < 1e-9] = (1.0, 0.0)
    bounds = control.recovery_gain * np.maximum(0.0, (2.0 * robot.rho) + margin[sel] - dd)
    if control.safety == "paper":
        vel = neighbours.velocities[sel]
        vel[neighbours.static[sel]] = 0.0
        bounds += vel[:, 0] * normals[:, 0] + vel[:, 1] * normals[:, 1]
    return normals, bounds, sel


_NO_ROWS = (np.zeros((0, 2)), np.zeros(0), np.zeros(0, dtype=np.int64))


def obstacle_edges(polygons: list[np.ndarray] | tuple[np.ndarray, ...]) -> np.ndarray:
    """Edges (E, 4) = (ax, ay, bx, by) of obstacle polygons, each (M, 2), closed."""
    rows = [np.hstack((p, np.roll(p, -1, axis=0))) for p in polygons if len(p) >= 2]
    return np.vstack(rows) if rows else np.zeros((0, 4))


def segment_distances(q: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance from a point (2,) to each segment (E, 4); returns (dist (E,), q - closest
    (E, 2))."""
    a = edges[:, :2]
    ab = edges[:, 2:] - a
    den = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18)
    t = np.clip(np.einsum("ij,ij->i", q - a, ab) / den, 0.0, 1.0)
    d = q - (a + ab * t[:, None])
    return np.hypot(d[:, 0], d[:, 1]), d


def wall_rows(q: np.ndarray, edges: np.ndarray, robot: RobotParams, control: ControlParams,
              dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Safety rows for static walls (obstacle edges), MATH.md section 6 with u_j = 0.

    The robot's disc of radius rho about P must stay off the wall: a row
    n . u >= k max(0, rho - d) for every edge within rho + eps_s + 2 v dt, n the unit
    vector from the closest point of the edge to P.
    """
    if edges.shape[0] == 0:
        return _NO_ROWS[0], _NO_ROWS[1]
    dist, d = segment_distances(q, edges)
    top = robot.top_speed_mps
    sel = np.flatnonzero(dist <= robot.rho + robot.safety_margin_m + 2.0 * top * dt)
    if sel.size == 0:
        return _NO_ROWS[0], _NO_ROWS[1]
    dd = dist[sel]
    normals = d[sel] / np.maximum(dd, 1e-9)[:, None]
    return normals, control.recovery_gain * np.maximum(0.0, robot.rho - dd)


def control_tick(
    pose: np.ndarray,
    abstract: np.ndarray,
    n_group: int,
    goal: np.ndarray,
    gains: np.ndarray,
    neighbours: Neighbours,
    robot: RobotParams,
    control: ControlParams,
    qp: SafetyQP,
    dt: float,
    walls: np.ndarray | None = None,
) -> TickResult:
    """Compute one robot's command for one tick.

    Args:
        pose: (3,) own axle pose (x, y, psi).
        abstract: (5,) latest abstract state of the robot's group.
        n_group: number of robots in the group (N >= 3).
        goal: (5,) desired abstract state of the group (normalised).
        gains: (5, 5) K.
        neighbours: latest states of the other robots (any subset).
        robot, control: parameters.
        qp: this robot's solver (reused every tick).
        dt: own control period (s).
        walls: (E, 4) obstacle edges (:func:`obstacle_edges`), rows of their own.

    Returns:
        The TickResult; ``v``/``omega`` are within the speed limits.
    """
    # The per-robot path works on floats: numpy's call overhead on 2-vectors is most of a
    # tick's cost, and a robot wakes with cold caches every period.  The law's
    # coefficients come from the same functions as the vectorised forms.
    x0, y0, psi = float(pose[0]), float(pose[1]), float(pose[2])
    l_off = robot.offset_m
    cpsi, spsi = math.cos(psi), math.sin(psi)
    qx, qy = x0 + l_off * cpsi, y0 + l_off * spsi
    mu1, mu2, theta = float(abstract[0]), float(abstract[1]), float(abstract[2])
    c, s = math.cos(theta), math.sin(theta)
    zeta = commanded_zeta(abstract, goal, gains)
    dx, dy = qx - mu1, qy - mu2
    px, py = c * dx + s * dy, -s * dx + c * dy  # body coordinates p_i
    a11, a12, a22 = nu_star_matrix(abstract, zeta)
    z0, z1 = float(zeta[0]), float(zeta[1])
    nsx, nsy = z0 + a11 * px + a12 * py, z1 + a12 * px + a22 * py
    b11, b12, b22, b1, b2 = convergence_matrix(abstract, zeta, n_group)
    abx, aby = b1 + b11 * px + b12 * py, b2 + b12 * px + b22 * py
    usx, usy = c * nsx - s * nsy, s * nsx + c * nsy  # to the inertial frame
    aix, aiy = c * abx - s * aby, s * abx + c * aby
    q = np.array([qx, qy])
    normals, bounds, sel = safety_rows(q, neighbours, robot, control, dt)
    n_rows = normals.shape[0]
    if walls is not None and walls.shape[0]:
        wn, wb = wall_rows(q, walls, robot, control, dt)
        if wn.shape[0]:  # walls first: they are never dropped for lack of rows
            normals, bounds = np.vstack((wn, normals)), np.concatenate((wb, bounds))
    box_rows, box_half = speed_set(psi, robot.v_max_mps, robot.omega_max_radps, l_off)
    u_qp, report = qp.solve((usx, usy), (aix, aiy), normals, bounds, box_rows, box_half)
    v, omega = velocity_to_drive(u_qp, psi, l_off)
    v, omega = saturate(float(v), float(omega), robot.v_max_mps, robot.omega_max_radps)
    u = drive_to_velocity(v, omega, psi, l_off)
    ux, uy = float(u[0]), float(u[1])
    return TickResult(
        v, omega, u, np.array([usx, usy]),
        np.array([c * ux + s * uy, -s * ux + c * uy]), np.array([nsx, nsy]), report, n_rows,
        _live_age(neighbours, sel),
        aix * ux + aiy * uy, bool(aix * usx + aiy * usy < 0.0),
        "run" if report.status != "fallback" else "fallback",
    )


def _live_age(neighbours: Neighbours, sel: np.ndarray) -> float:
    """Median age of the moving neighbours in range (-1 if none): static bodies have no age
    that matters."""
    if sel.size == 0:
        return -1.0
    ages = neighbours.ages[sel][~neighbours.static[sel]].tolist()
    return float(statistics.median(ages)) if ages else -1.0


_STOP_REPORT = QPReport("solved", True, False, False, 0, False, 0.0, 0.0, 0)


def stop_tick(reason: str) -> TickResult:
    """A stopped robot's tick (watchdog, no group yet): zero command, reason in ``mode``."""
    z = np.zeros(2)
    return TickResult(0.0, 0.0, z, z, z, z, _STOP_REPORT, 0, -1.0, 0.0, False, reason)
