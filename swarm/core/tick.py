"""The control tick: one pure function shared by the agent processes and the twin.

``control_tick(own pose, neighbour states with ages, abstract state, goal,
parameters, solver) -> TickResult``.  The process around it only adds timing,
I/O and state keeping (docs/architecture.md, "Nodes").

Per tick (docs/architecture.md, "Processes"): minimum-energy velocity (docs/math.md section 3),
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
from swarm.core.drive import saturate, speed_set, velocity_to_drive
from swarm.core.params import ControlParams, RobotParams
from swarm.core.qp import QPReport, SafetyQP

__all__ = ["Neighbours", "TickResult", "control_tick", "stop_tick", "safety_rows", "NO_NEIGHBOURS",
           "blocking_direction", "detour_velocity", "detour_side"]


@dataclass(slots=True)
class Neighbours:
    """What a robot knows of the robots around it (latest message of each).

    ids: (M,) robot ids; positions: (M, 2) reference points P as published;
    velocities: (M, 2) inertial velocities u as published; ages: (M,) seconds
    since each was sent; static: (M,) True for bodies that no longer move (a
    dead or frozen robot, kept as an obstacle at its last known position).
    Arrays or lists (a robot's table hands lists: the tick reads them one by one).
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
    nu_star_violates: bool  # a_i . nu* < 0: Proposition 1 fails here (docs/math.md 5)
    mode: str  # "run", "detour", or the reason for stopping
    # the direction the safety rows block u* from (unit, inertial; None: nothing blocks it)
    blocked_from: tuple[float, float] | None = None


def safety_rows(
    q,
    neighbours: Neighbours,
    robot: RobotParams,
    control: ControlParams,
    dt: float,
) -> tuple[list[tuple[float, float]], list[float], list[int]]:
    """Pairwise safety rows n_j . u >= b_j for neighbours in range (docs/math.md section 6).

    The neighbour's position is extrapolated by its age (q_j + u_j * age, age capped at
    ``max_extrapolation_s``; static bodies are not extrapolated).  A row is active within
    epsilon, plus the distance the pair can close in one tick (2 v_top dt, note (b)),
    plus what the neighbour may have moved unseen (its top speed v_top times its age).
    In "reciprocal" mode b_j = 0 (note (a)); in "paper" mode b_j = n_j . u_j.  Inside
    the required separation 2 rho (grown by the age margin) a recovery term
    k (2 rho + margin - d) pushes apart.

    On floats, one pass over the neighbours: a robot holds a few of them (its cells), and
    numpy's cost per call on such short arrays is most of the work.

    Args:
        q: (2,) own reference point.
        neighbours: states of the others.
        robot, control: parameters.
        dt: own control period (s).

    Returns:
        (normals [(nx, ny)], bounds [b], selected [indices into ``neighbours``]), sorted
        by distance, closest first.
    """
    ids = neighbours.ids
    if len(ids) == 0:
        return [], [], []
    pos, vel, ages, static = (_seq(neighbours.positions), _seq(neighbours.velocities),
                              _seq(neighbours.ages), _seq(neighbours.static))
    qx, qy = float(q[0]), float(q[1])
    cap = control.max_extrapolation_s
    top = robot.top_speed_mps
    reach = robot.epsilon + 2.0 * top * dt
    hypot = math.hypot
    found = []
    for k in range(len(ids)):
        if static[k]:
            w = 0.0
        else:
            w = ages[k]
            w = 0.0 if w < 0.0 else (cap if w > cap else w)
        p, v = pos[k], vel[k]
        dx = qx - (p[0] + v[0] * w)
        dy = qy - (p[1] + v[1] * w)
        d = hypot(dx, dy)
        margin = top * w
        if d <= margin + reach:
            found.append((d, k, dx, dy, margin))
    if not found:
        return [], [], []
    found.sort()
    gain, two_rho = control.recovery_gain, 2.0 * robot.rho
    paper = control.safety == "paper"
    normals, bounds, sel = [], [], []
    for d, k, dx, dy, margin in found:
        nx, ny = (dx / d, dy / d) if d >= 1e-9 else (1.0, 0.0)
        b = gain * max(0.0, two_rho + margin - d)
        if paper and not static[k]:
            b += vel[k][0] * nx + vel[k][1] * ny
        normals.append((nx, ny))
        bounds.append(b)
        sel.append(k)
    return normals, bounds, sel


def _seq(a):
    """A numpy array as nested Python lists (floats and bools are cheaper one by one)."""
    return a.tolist() if isinstance(a, np.ndarray) else a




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


def wall_rows(q, edges: np.ndarray, robot: RobotParams, control: ControlParams,
              dt: float) -> tuple[list[tuple[float, float]], list[float]]:
    """Safety rows for static walls (obstacle edges), docs/math.md section 6 with u_j = 0.

    The robot's disc of radius rho about P must stay off the wall: a row
    n . u >= k max(0, rho - d) for every edge within rho + eps_s + 2 v_top dt, n the unit
    vector from the closest point of the edge to P.
    """
    if edges.shape[0] == 0:
        return [], []
    dist, d = segment_distances(np.asarray(q, dtype=float), edges)
    top = robot.top_speed_mps
    sel = np.flatnonzero(dist <= robot.rho + robot.safety_margin_m + 2.0 * top * dt)
    if sel.size == 0:
        return [], []
    dd = dist[sel]
    normals = d[sel] / np.maximum(dd, 1e-9)[:, None]
    bounds = control.recovery_gain * np.maximum(0.0, robot.rho - dd)
    return [tuple(r) for r in normals.tolist()], bounds.tolist()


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
    detour: int = 0,
    detour_hint: tuple[float, float] | None = None,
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
        detour_hint: the blocking direction to keep detouring along when no row blocks
            u* now (a detour's first moments, before the robot is clear of what
            blocked it: docs/math.md section 5, "Deadlock"); None to end the detour
            as soon as nothing blocks.
        detour: 0, or the side (+1 left, -1 right) of a detour around what blocks the
            robot (docs/math.md section 5, "Deadlock"): the convergence row is left out
            and the QP steers toward the tangent of the blocking rows on that side,
            instead of toward u*.  The safety rows and the speed set stay hard.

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
    q = (qx, qy)
    normals, bounds, sel = safety_rows(q, neighbours, robot, control, dt)
    n_rows = len(normals)
    if walls is not None and walls.shape[0]:
        wn, wb = wall_rows(q, walls, robot, control, dt)
        if wn:  # walls first: they are never dropped for lack of rows
            normals, bounds = wn + normals, wb + bounds
    box_rows, box_half = speed_set(psi, robot.v_max_mps, robot.omega_max_radps, l_off)
    blocked = blocking_direction((usx, usy), normals, bounds)
    if blocked is None and detour:
        blocked = detour_hint
    mode = "run"
    if detour and blocked is not None:
        mode = "detour"
        target = detour_velocity((usx, usy), blocked, detour, robot.v_max_mps)
        u_qp, report = qp.solve(target, None, normals, bounds, box_rows, box_half)
    else:
        u_qp, report = qp.solve((usx, usy), (aix, aiy), normals, bounds, box_rows, box_half)
    v, omega = velocity_to_drive(u_qp, psi, l_off)
    v, omega = saturate(float(v), float(omega), robot.v_max_mps, robot.omega_max_radps)
    ux, uy = cpsi * v - l_off * spsi * omega, spsi * v + l_off * cpsi * omega
    return TickResult(
        v, omega, np.array([ux, uy]), np.array([usx, usy]),
        np.array([c * ux + s * uy, -s * ux + c * uy]), np.array([nsx, nsy]), report, n_rows,
        _live_age(neighbours, sel),
        aix * ux + aiy * uy, bool(aix * usx + aiy * usy < 0.0),
        mode if report.status != "fallback" else "fallback", blocked,
    )


def blocking_direction(u_star, normals, bounds) -> tuple[float, float] | None:
    """Where the safety rows block u* from (docs/math.md section 5, "Deadlock").

    The rows n_j . u >= b_j that u* breaks or would break as it pushes on (n_j . u* < 0,
    and the row is binding: b_j >= 0) push back along n_j; their sum, normalised, is the
    direction the blocking bodies are seen from.  None when no row opposes u*.

    Args:
        u_star: (2,) the unconstrained optimum.
        normals, bounds: the safety rows (:func:`safety_rows`, :func:`wall_rows`).

    Returns:
        (2,) unit vector pointing from the blockers toward the robot, or None.
    """
    ux, uy = float(u_star[0]), float(u_star[1])
    sx = sy = 0.0
    for (nx, ny), b in zip(normals, bounds, strict=True):
        if b >= 0.0 and nx * ux + ny * uy < 0.0:
            sx += nx
            sy += ny
    r = math.hypot(sx, sy)
    if r < 1e-9:
        return None
    return sx / r, sy / r


def detour_velocity(u_star, blocked: tuple[float, float], side: int,
                    v_max: float) -> tuple[float, float]:
    """The nominal velocity of a detour (docs/math.md section 5, "Deadlock"): along the
    tangent of the blockers on one side, at the speed of u* (at most v_max).

    ``side`` +1 turns the blocking direction n by +90 degrees, -1 by -90 degrees; a robot
    keeps its side for the whole detour, so that it goes round, not back and forth.
    """
    nx, ny = blocked
    tx, ty = (-ny, nx) if side > 0 else (ny, -nx)
    speed = min(math.hypot(float(u_star[0]), float(u_star[1])), v_max)
    return speed * tx, speed * ty


def detour_side(u_star, blocked: tuple[float, float]) -> int:
    """The side of a detour that turns least away from u*: +1 if u* points left of the
    blocking direction's inward normal, -1 if right, +1 (left, a fixed rule) if dead on."""
    nx, ny = blocked
    cross = nx * float(u_star[1]) - ny * float(u_star[0])
    return -1 if cross < -1e-6 * math.hypot(float(u_star[0]), float(u_star[1])) else 1


def _live_age(neighbours: Neighbours, sel: list[int]) -> float:
    """Median age of the moving neighbours in range (-1 if none): static bodies have no age
    that matters."""
    if not sel:
        return -1.0
    ages, static = neighbours.ages, neighbours.static
    live = [float(ages[k]) for k in sel if not static[k]]
    return float(statistics.median(live)) if live else -1.0


_STOP_REPORT = QPReport("solved", True, False, False, 0, False, 0.0, 0.0, 0)


def stop_tick(reason: str) -> TickResult:
    """A stopped robot's tick (watchdog, no group yet): zero command, reason in ``mode``."""
    z = np.zeros(2)
    return TickResult(0.0, 0.0, z, z, z, z, _STOP_REPORT, 0, -1.0, 0.0, False, reason)
