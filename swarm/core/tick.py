"""The control tick: one pure function shared by the agent processes and the twin.

``control_tick(own pose, neighbour states with ages, abstract state, goal,
parameters, solver) -> TickResult``.  The process around it only adds timing,
I/O and state keeping (docs/architecture.md, "Nodes").

Per tick (docs/architecture.md, "Processes"): minimum-energy velocity (docs/math.md section 3)
plus the clearance push in the null space of the abstraction map (section 6,
"Clearance"), convergence row (section 5), pairwise safety rows for neighbours within
the activation radius (section 6, "Barrier"), the QP with the exact speed set U
(section 8), and the map to (v, omega) with a last saturation guard.  A stuck robot's
detour or escape (section 5, "Deadlock") replaces the nominal for the QP.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass

import numpy as np

from swarm.core.abstraction import in_guard_band
from swarm.core.clearance import clearance_push, stress_zeta
from swarm.core.control import (
    commanded_zeta,
    convergence_matrix,
    feedforward_zeta,
    nu_star_matrix,
)
from swarm.core.deadlock import blocking_direction, detour_velocity
from swarm.core.drive import saturate, speed_set, velocity_to_drive
from swarm.core.params import ControlParams, RobotParams, clearance_reach
from swarm.core.qp import QPReport, SafetyQP

__all__ = ["Neighbours", "TickResult", "Steer", "FREE", "control_tick", "stop_tick",
           "safety_rows", "wall_rows", "barrier_rate", "NO_NEIGHBOURS", "obstacle_edges",
           "segment_distances"]


@dataclass(slots=True)
class Neighbours:
    """What a robot knows of the robots around it (latest message of each).

    ids: (M,) robot ids; positions: (M, 2) reference points P as published;
    velocities: (M, 2) inertial velocities u as published; ages: (M,) seconds
    since each was sent; static: (M,) True for bodies that no longer move (a
    dead or frozen robot, kept as an obstacle at its last known position);
    groups: (M,) their groups, or None when all are of the robot's own group.
    Arrays or lists (a robot's table hands lists: the tick reads them one by one).
    """

    ids: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    ages: np.ndarray
    static: np.ndarray
    groups: np.ndarray | list | None = None

    @staticmethod
    def empty() -> Neighbours:
        return Neighbours(
            np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0),
            np.zeros(0, dtype=bool),
        )


NO_NEIGHBOURS = Neighbours.empty()


@dataclass(frozen=True, slots=True)
class Steer:
    """How a stuck robot is steered this tick (docs/math.md section 5, "Deadlock"; decided
    by :class:`swarm.nodes.deadlock.Deadlock`).

    detour: 0, or the side (+1 left, -1 right) of a tangent detour along the rows that
        block the robot; hint: the blocking direction to keep detouring along when no row
        blocks u* now (a detour's first moments); escape: the direction round a cluster
        of bodies (:func:`swarm.core.deadlock.escape_direction`).  In a detour or an
        escape the convergence row is left out; the safety rows and the speed set stay
        hard.
    """

    detour: int = 0
    hint: tuple[float, float] | None = None
    escape: tuple[float, float] | None = None


FREE = Steer()


@dataclass(slots=True)
class TickResult:
    """The command of one tick and what the solver did (the agent's report)."""

    v: float
    omega: float
    u: np.ndarray  # (2,) inertial velocity of P that (v, omega) produces
    u_star: np.ndarray  # (2,) the nominal: min-energy velocity plus clearance push, inertial
    nu: np.ndarray  # (2,) u in the group frame
    nu_star: np.ndarray  # (2,) the nominal in the group frame (paper's Fig. 4, 5)
    report: QPReport
    neighbours_in_range: int
    neighbour_age_s: float  # median age of the neighbour states in range, -1 if none
    convergence_value: float  # a_i . u (>= 0 when the row held)
    nu_star_violates: bool  # a_i . u* < 0: Proposition 1 fails here (docs/math.md 5)
    mode: str  # "run", "detour", "rejoin", or the reason for stopping
    # the direction the safety rows block u* from (unit, inertial; None: nothing blocks it)
    blocked_from: tuple[float, float] | None = None
    # this robot's half of its pairs' clearance stress (Txx, Txy, Tyy), m^2/s
    # (docs/math.md section 6, "Clearance"): what it adds to its group's consensus
    own_stress: tuple[float, float, float] = (0.0, 0.0, 0.0)


def barrier_rate(control: ControlParams, dt: float) -> float:
    """The barrier's rate alpha for a robot of period dt: at most 1/(2 dt), so that one
    robot's command closes at most half of what is left above the safety distance before
    its next tick (docs/math.md section 6, "Barrier")."""
    return min(control.barrier_rate, 0.5 / max(dt, 1e-9))


def safety_rows(
    q,
    neighbours: Neighbours,
    robot: RobotParams,
    control: ControlParams,
    dt: float,
) -> tuple[list[tuple[float, float]], list[float], list[int]]:
    """Pairwise safety rows n_j . u >= b_j for neighbours in range (docs/math.md section 6).

    A tuned hot path (every robot, every tick, every neighbour): kept in one piece.

    A live neighbour's position is dead-reckoned by its age (q_j + u_j * w, w = age
    capped at ``max_extrapolation_s``), and m = v_top * age, uncapped, is what it may have
    moved unseen: however late its state, the disc of radius m about that point holds it
    (docs/math.md section 6, "Under any load").  A body (its token gone) is static where
    it stopped: no extrapolation, no margin.  T = ``drive_watchdog_periods`` * dt is the
    longest a command may run (the drive watchdog).  By ``control.safety``:

    - "barrier" (the default): b_j = -alpha (d - D) with D = max(epsilon, 2 rho +
      2 v_top T) + m: a pair may approach, ever more slowly, down to its safety
      distance, and is pushed apart inside it, at most at l omega_max (alpha:
      :func:`barrier_rate`, from the period dt).  Active within D + v_top / alpha,
      where it can bind;
    - "reciprocal": b_j = 0 within epsilon + 2 v_top T + m, the paper's (10) taken by
      both robots of a pair (note (a)): no approach at all there;
    - "paper": b_j = n_j . u_j there, eq. (15) with the neighbour's broadcast velocity.

    Inside 2 rho + m a recovery term k (2 rho + m - d) pushes apart in every mode.

    On floats, one pass over the neighbours: a robot holds a few of them (its cells), and
    numpy's cost per call on such short arrays is most of the work.

    Args:
        q: (2,) own reference point.
        neighbours: states of the others.
        robot, control: parameters.
        dt: own control period (s); its body drives a command for at most
            ``drive_watchdog_periods`` of it.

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
    run = control.drive_watchdog_periods * dt  # the longest a command may run
    barrier = control.safety == "barrier"
    if barrier:
        alpha = barrier_rate(control, dt)
        dist0 = max(robot.epsilon, 2.0 * robot.rho + 2.0 * top * run)
        reach = dist0 + top / alpha
    else:
        reach = robot.epsilon + 2.0 * top * run
    hypot = math.hypot
    found = []
    for k in range(len(ids)):
        if static[k]:
            w = age = 0.0
        else:
            age = ages[k]
            age = 0.0 if age < 0.0 else age
            w = cap if age > cap else age
        p, v = pos[k], vel[k]
        dx = qx - (p[0] + v[0] * w)
        dy = qy - (p[1] + v[1] * w)
        d = hypot(dx, dy)
        margin = top * age
        if d <= margin + reach:
            found.append((d, k, dx, dy, margin))
    if not found:
        return [], [], []
    found.sort()
    gain, two_rho = control.recovery_gain, 2.0 * robot.rho
    apart = robot.offset_m * robot.omega_max_radps
    paper = control.safety == "paper"
    normals, bounds, sel = [], [], []
    for d, k, dx, dy, margin in found:
        nx, ny = (dx / d, dy / d) if d >= 1e-9 else (1.0, 0.0)
        if barrier:
            # inside D the pair is pushed apart, at most at the speed a robot has in every
            # direction (l omega_max), so that a row alone is always feasible and the
            # safety rows' shared slack is needed only when rows conflict
            b = min(alpha * (dist0 + margin - d), apart)
            if d < two_rho + margin:  # (no more than the push a row alone can have)
                b = max(b, min(gain * (two_rho + margin - d), apart))
        else:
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
    steer: Steer = FREE,
    group: int = 0,
    stress=None,
    seek=None,
    goal_rate=None,
) -> TickResult:
    """Compute one robot's command for one tick.

    A tuned hot path (every robot, every tick), on plain floats: kept in one piece.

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
        steer: a detour or an escape of a stuck robot (docs/math.md section 5,
            "Deadlock"); :data:`FREE` for none.
        group: the robot's group: its neighbours of that group push it apart (clearance).
        stress: (3,) the group's clearance stress T (docs/math.md section 6,
            "Clearance"), from the observer or the robot's own estimate; None: no
            clearance push this tick.
        seek: (2,) a point to head for instead of steering the group (a robot cut off
            from its group, docs/consensus.md): no convergence row.
        goal_rate: (5,) the velocity xdot_d of a trajectory whose x_d(t) is ``goal``
            (docs/math.md section 12): fed forward, and the convergence row becomes
            a_i . u >= a_i . u_ff; None for a set point.

    Returns:
        The TickResult; ``v``/``omega`` are within the speed limits.
    """
    # The per-robot path works on floats: numpy's call overhead on 2-vectors is most of a
    # tick's cost, and a robot wakes with cold caches every period.  The law's
    # coefficients come from the same functions as the vectorised forms.
    psi = float(pose[2])
    cpsi, spsi = math.cos(psi), math.sin(psi)
    q = (float(pose[0]) + robot.offset_m * cpsi, float(pose[1]) + robot.offset_m * spsi)
    law = _nominal(q, abstract, n_group, goal, gains, neighbours, robot, control, group,
                   stress, goal_rate)
    u_star, a_row, a_bound = law.u_star, law.a, law.a_bound
    if seek is not None:
        u_star, a_row, a_bound = _seek_velocity(q, seek, robot.v_max_mps), None, 0.0
    normals, bounds, sel = safety_rows(q, neighbours, robot, control, dt)
    n_rows = len(normals)
    if walls is not None and walls.shape[0]:
        wn, wb = wall_rows(q, walls, robot, control, dt)
        if wn:  # walls first: they are never dropped for lack of rows
            normals, bounds = wn + normals, wb + bounds
    box_rows, box_half = speed_set(psi, robot.v_max_mps, robot.omega_max_radps, robot.offset_m)
    blocked = blocking_direction(u_star, normals, bounds)
    if blocked is None and steer.detour:
        blocked = steer.hint
    if steer.escape is not None:
        mode = "detour"
        target = (robot.v_max_mps * steer.escape[0], robot.v_max_mps * steer.escape[1])
        u_qp, report = qp.solve(target, None, normals, bounds, box_rows, box_half)
    elif steer.detour and blocked is not None:
        mode = "detour"
        target = detour_velocity(u_star, blocked, steer.detour, robot.v_max_mps)
        u_qp, report = qp.solve(target, None, normals, bounds, box_rows, box_half)
    else:
        mode = "run" if seek is None else "rejoin"
        u_qp, report = qp.solve(u_star, a_row, normals, bounds, box_rows, box_half, a_bound)
    if report.status == "fallback":
        mode = "fallback"
    elif report.safety_relaxed and _closes_on_old(u_qp, normals, bounds, neighbours, sel,
                                                  control.max_extrapolation_s):
        # the rows conflict, and the least violation would close on a neighbour unheard
        # for longer than it is dead-reckoned: a disc that may hold it anywhere.  Stop,
        # which closes on none (docs/math.md section 6, "Under any load")
        u_qp, mode = (0.0, 0.0), "fallback"
    v, omega = velocity_to_drive(u_qp, psi, robot.offset_m)
    v, omega = saturate(float(v), float(omega), robot.v_max_mps, robot.omega_max_radps)
    ux = cpsi * v - robot.offset_m * spsi * omega
    uy = spsi * v + robot.offset_m * cpsi * omega
    c, s = law.c, law.s
    ax, ay = law.a
    usx, usy = u_star
    return TickResult(
        v, omega, np.array([ux, uy]), np.array([usx, usy]),
        np.array([c * ux + s * uy, -s * ux + c * uy]),
        np.array([c * usx + s * usy, -s * usx + c * usy]), report, n_rows,
        _live_age(neighbours, sel), ax * ux + ay * uy - law.a_bound,
        bool(ax * usx + ay * usy < law.a_bound), mode,
        blocked, law.own_stress,
    )


@dataclass(slots=True)
class _Law:
    """The nominal of one tick: u* and the convergence row a_i . u >= a_bound, inertial;
    the group frame's (cos theta, sin theta); the robot's half of its pairs' clearance
    stress."""

    u_star: tuple[float, float]
    a: tuple[float, float]
    c: float
    s: float
    own_stress: tuple[float, float, float]
    a_bound: float = 0.0


def _nominal(q, abstract, n_group: int, goal, gains, neighbours: Neighbours,
             robot: RobotParams, control: ControlParams, group: int, stress,
             goal_rate=None) -> _Law:
    """u* = J_i^+ zeta + r_i - J_i^+ zeta_r and a_i (docs/math.md sections 3, 5 and 6):
    the min-energy law for the commanded zeta, plus the clearance push r_i with its
    abstract velocity zeta_r (from the group's stress) taken out."""
    qx, qy = q
    mu1, mu2, theta = float(abstract[0]), float(abstract[1]), float(abstract[2])
    c, s = math.cos(theta), math.sin(theta)
    zeta_e = commanded_zeta(abstract, goal, gains)  # the feedback part: the row's
    zeta = zeta_e
    if goal_rate is not None:
        zeta = zeta_e + np.asarray(feedforward_zeta(abstract, goal_rate))
    dx, dy = qx - mu1, qy - mu2
    px, py = c * dx + s * dy, -s * dx + c * dy  # body coordinates p_i
    groups = neighbours.groups
    if groups is None:
        groups = [group] * len(neighbours.ids)
    rx, ry, own = clearance_push(qx, qy, _seq(neighbours.positions), _seq(groups),
                                 _seq(neighbours.static), group, control.clearance_gain,
                                 clearance_reach(robot, control))
    # the min-energy law: nu* = xi12 + A p
    a11, a12, a22 = nu_star_matrix(abstract, zeta)
    nsx = float(zeta[0]) + a11 * px + a12 * py
    nsy = float(zeta[1]) + a12 * px + a22 * py
    if stress is not None and control.clearance_gain > 0.0:
        # the push's part in the null space: r_i - J_i^+ zeta_r (zeta_r has no centroid
        # part)
        xi3, s1, s2 = stress_zeta(stress, abstract, n_group,
                                  in_guard_band(float(abstract[3]), float(abstract[4])))
        r11, r12, r22 = nu_star_matrix(abstract, (0.0, 0.0, xi3, s1, s2))
        nsx += c * rx + s * ry - r11 * px - r12 * py
        nsy += -s * rx + c * ry - r12 * px - r22 * py
    b11, b12, b22, b1, b2 = convergence_matrix(abstract, zeta_e, n_group)
    abx, aby = b1 + b11 * px + b12 * py, b2 + b12 * px + b22 * py
    a_bound = 0.0
    if goal_rate is not None:
        # a_i . nu >= a_i . nu_ff: summed over the robots, x~^T K (xdot - xdot_d) >= 0
        f = feedforward_zeta(abstract, goal_rate)
        f11, f12, f22 = nu_star_matrix(abstract, f)
        a_bound = abx * (f[0] + f11 * px + f12 * py) + aby * (f[1] + f12 * px + f22 * py)
    return _Law((c * nsx - s * nsy, s * nsx + c * nsy), (c * abx - s * aby, s * abx + c * aby),
                c, s, own, a_bound)


def _closes_on_old(u, normals, bounds, neighbours: Neighbours, sel: list[int],
                   horizon_s: float) -> bool:
    """True if u closes, faster than its row lets it (n . u < min(b, 0)), on a neighbour
    whose state is older than ``horizon_s`` (the rows of ``sel`` are the last of
    ``normals``: walls come first)."""
    ux, uy = float(u[0]), float(u[1])
    first = len(normals) - len(sel)
    ages, static = neighbours.ages, neighbours.static
    for k, j in enumerate(sel):
        if static[j] or ages[j] <= horizon_s:
            continue
        (nx, ny), b = normals[first + k], bounds[first + k]
        if nx * ux + ny * uy < min(b, 0.0) - 1e-9:
            return True
    return False


def _seek_velocity(q, target, v_max: float) -> tuple[float, float]:
    """Toward a point at unit gain (1/s), at most v_max."""
    ux, uy = float(target[0]) - q[0], float(target[1]) - q[1]
    sp = math.hypot(ux, uy)
    if sp > v_max:
        ux, uy = ux * v_max / sp, uy * v_max / sp
    return ux, uy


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
