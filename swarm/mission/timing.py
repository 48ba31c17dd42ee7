"""Plans become trajectories: a list of abstract states timed as fast as the robots can
follow (docs/math.md section 12).

:func:`timed_knots` takes a group's state and the goals it must pass, drops the waypoints
a straight run in the abstract space can skip (every state along it admissible: the
planner's test, docs/math.md section 9), times the knots that are left by
:func:`swarm.core.trajectory.min_time_knots`, and checks the spline itself against the
obstacles, putting back the waypoints of a stretch where it is not clear.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from swarm.core.abstraction import normalize_goal
from swarm.core.trajectory import (
    FAR_SIGMAS,
    Trajectory,
    chord_time,
    min_time_knots,
    unwrap_knots,
)

__all__ = ["TimedPlan", "timed_knots", "shortcut", "trajectory_maker", "MARGIN",
           "CHECK_STEP_S"]

#: The share of v_max and omega_max a timed trajectory may ask of the farthest robot.
MARGIN = 0.9
#: A group's farthest robot, measured when its trajectory is made, is taken this much
#: farther out for the timing: the arrangement changes as the group moves.
REACH_SLACK = 1.15
#: The spline is checked against the obstacles this often, s.
CHECK_STEP_S = 0.25
_LINE_STEP = 0.1  # m (and m^2) between the states checked along a straight run
#: A straight run gets a knot every this many m (m^2, rad / 2): the spline through
#: knots on a line is that line at a constant speed, and turns only at its ends.
RESAMPLE = 0.5


@dataclass(frozen=True)
class TimedPlan:
    """Knots and their times, from 0 (the start of the trajectory)."""

    t: np.ndarray  # (K,)
    x: np.ndarray  # (K, 5), theta unwrapped

    @property
    def duration_s(self) -> float:
        return float(self.t[-1])

    def trajectory(self) -> Trajectory:
        return Trajectory.through(self.t, self.x, rest_ends=True)


Admissible = Callable[[np.ndarray], np.ndarray]  # (M, 5) states -> (M,) bool


def _line_clear(a: np.ndarray, b: np.ndarray, clear: Admissible) -> bool:
    d = b - a
    steps = int(np.ceil(max(np.abs(d[[0, 1, 3, 4]]).max(), abs(d[2])) / _LINE_STEP)) + 1
    s = np.linspace(0.0, 1.0, steps + 1)[:, None]
    return bool(np.all(clear(a + s * d)))


def shortcut(x: np.ndarray, clear: Admissible | None,
             cost: Callable[[np.ndarray, np.ndarray], float] | None = None) -> list[int]:
    """Indices of the waypoints to keep (the first and the last always): from each kept
    one, the farthest later one reached by a straight run that is the path itself (the
    waypoints between lie on it), or that is clear and no slower: every state on it
    passes ``clear`` (a stricter test than the plan's, so that a run that shortens the
    path keeps room for the robots outside the planned ellipse; None: no obstacles), and
    its ``cost`` (the time its chord needs) is no more than that of the waypoints it
    skips (a rotation while the shape is round costs little, the same rotation while the
    shape grows much more)."""
    k = x.shape[0]
    keep = [0]
    i = 0
    while i < k - 1:
        j = k - 1
        while j > i + 1:
            if _on_line(x[i:j + 1]):
                break
            if (clear is None or _line_clear(x[i], x[j], clear)) and (
                    cost is None or cost(x[i], x[j]) <= sum(
                        cost(x[m], x[m + 1]) for m in range(i, j)) + 1e-9):
                break
            j -= 1
        keep.append(j)
        i = j
    return keep


def _on_line(seg: np.ndarray) -> bool:
    a, b = seg[0], seg[-1]
    d = b - a
    n = float(d @ d)
    if n < 1e-18:
        return bool(np.allclose(seg, a))
    s = (seg - a) @ d / n
    return bool(np.allclose(a + s[:, None] * d, seg, atol=1e-9)) and bool(np.all(np.diff(s) > 0))


def timed_knots(start: np.ndarray, goals: Sequence[np.ndarray], n: int, v_max: float,
                omega_max: float, clear: Admissible | None = None,
                margin: float = MARGIN, far_sigmas: float = FAR_SIGMAS,
                roomy: Admissible | None = None) -> TimedPlan:
    """A group's trajectory from ``start`` (5,) through ``goals`` (each (5,), the last one
    final), as fast as its robots can follow with ``margin`` (docs/math.md section 12).

    Args:
        start: the group's abstract state now.
        goals: the states to pass, in order (a plan's waypoints, a split's goals).
        n: the group's robots.
        v_max: the robots' speed limit, m/s.
        omega_max: their turn-rate limit, rad/s.
        clear: the planner's admissibility test of many states (None: no obstacles): the
            spline must pass it.
        roomy: the stricter test a run that shortens the path must pass (default: clear).
        margin: the share of the limits the trajectory may ask for.
        far_sigmas: how far out the farthest robot is taken to be (standard deviations).
    """
    pts = np.array([normalize_goal(np.asarray(start, dtype=float))] +
                   [normalize_goal(np.asarray(g, dtype=float)) for g in goals])
    pts = unwrap_knots(pts)
    def chord_s(a: np.ndarray, b: np.ndarray) -> float:
        return chord_time(a, b, n, v_max, omega_max, margin, far_sigmas)

    keep = set(shortcut(pts, roomy if roomy is not None else clear, chord_s))
    for _ in range(len(pts)):
        idx = sorted(keep)
        knots, owner = _resampled(pts, idx)
        t = min_time_knots(knots, n, v_max, omega_max, margin, far_sigmas=far_sigmas)
        bad = _first_unclear(t, knots, clear)
        if bad is None:
            return TimedPlan(t, knots)
        bad = owner[bad]
        # the spline left the clear region between kept waypoints idx[bad], idx[bad + 1]:
        # put back the waypoints between them (the middle one first)
        lo, hi = idx[bad], idx[bad + 1]
        if hi - lo < 2:
            break
        keep.add((lo + hi) // 2)
    knots, _ = _resampled(pts, list(range(len(pts))))
    return TimedPlan(min_time_knots(knots, n, v_max, omega_max, margin,
                                    far_sigmas=far_sigmas), knots)


def _resampled(pts: np.ndarray, idx: list[int]) -> tuple[np.ndarray, list[int]]:
    """The kept waypoints with knots every RESAMPLE along each straight run between
    them, and for each resampled segment the index (into ``idx``) of its run."""
    out = [pts[idx[0]]]
    owner: list[int] = []
    for r, (a, b) in enumerate(zip(idx[:-1], idx[1:], strict=True)):
        d = pts[b] - pts[a]
        pieces = max(1, int(np.ceil(max(np.hypot(d[0], d[1]), abs(d[3]), abs(d[4]),
                                        2 * abs(d[2])) / RESAMPLE)))
        for k in range(1, pieces + 1):
            out.append(pts[a] + d * (k / pieces))
            owner.append(r)
    return np.array(out), owner


def _first_unclear(t: np.ndarray, knots: np.ndarray, clear: Admissible | None) -> int | None:
    """The first segment whose spline meets an obstacle (None: all clear)."""
    if clear is None:
        return None
    traj = Trajectory.through(t, knots, rest_ends=True)
    for i in range(len(t) - 1):
        ts = np.arange(t[i], t[i + 1], CHECK_STEP_S)
        xs = np.array([traj.at(float(v))[0] for v in ts])
        if xs.size and not np.all(clear(xs)):
            return i
    return None


def trajectory_maker(sc, n: int):
    """What a :class:`swarm.mission.groups.TimedReference` of scenario ``sc`` makes its
    trajectory with: ``make(start, goals, times) -> (Trajectory, lead_s)`` for a group of
    ``n`` robots, timed with the scenario's [trajectory] margin and far_sigmas, clear of
    its obstacles (the planner's test, with the plan's k_sigma and bounds)."""
    from swarm.mission.planning import admissible_states

    spec = sc.trajectory
    v_max, w_max = sc.robot.v_max_mps, sc.robot.omega_max_radps
    clear = roomy = None
    if sc.obstacles:
        p = sc.plan
        k_sigma = 1.0 if p is None else p.k_sigma
        bounds = None if p is None else p.planner_bounds
        obstacles = list(sc.obstacles)

        def clear(xs: np.ndarray) -> np.ndarray:
            return admissible_states(xs, obstacles, k_sigma, sc.robot.rho, bounds)

        def roomy(xs: np.ndarray) -> np.ndarray:  # the robots out to far_sigmas
            return admissible_states(xs, obstacles, max(k_sigma, spec.far_sigmas),
                                     sc.robot.rho, bounds)

    def make(start: np.ndarray, goals, times, reach: float | None = None):
        xs = [np.asarray(g.x, dtype=float) for g in goals]
        far = spec.far_sigmas if reach is None else max(1.0, REACH_SLACK * reach)
        if times is None:
            plan = timed_knots(start, xs, n, v_max, w_max, clear, spec.margin, far, roomy)
            return plan.trajectory(), 0.0
        # the lead-in reaches the first knot at its time, or as soon as it can after it:
        # the knots' times then count from there
        lead = timed_knots(start, xs[:1], n, v_max, w_max, clear, spec.margin, far, roomy)
        at = max(lead.duration_s, float(times[0]))
        t_lead = lead.t * (at / lead.duration_s) if lead.duration_s > 0 else lead.t
        t = np.concatenate((t_lead, at + np.asarray(times[1:]) - times[0]))
        x = np.concatenate((lead.x, np.array(xs[1:]).reshape(-1, 5)))
        return Trajectory.through(t, unwrap_knots(x), rest_ends=False), at

    return make


def centroid_path_m(x: np.ndarray) -> float:
    """The length of the centroid's polyline through states x (K, 5), m."""
    d = np.diff(np.asarray(x, dtype=float)[:, :2], axis=0)
    return float(np.hypot(d[:, 0], d[:, 1]).sum())


def plan_timing(sc, start: np.ndarray, goals, reach: float | None) -> dict:
    """What ``swarm plan --json`` says of a plan's timing: the trajectory its group
    would get (the scenario's [plan] timing), its duration and the centroid path's
    limit at v_max (the planned waypoints' polyline; ``ratio`` = duration / limit), and
    ``chords_s``: its knots' chords each at the speed bound's pace (the least any
    abstract motion through them needs, shape changes and turns included).

    Args:
        sc: the scenario.
        start: (5,) the group's state at the start.
        goals: the planned goals (swarm.mission.scenario.Goal).
        reach: how far out its farthest robot is (standard deviations), or None.
    """
    path = centroid_path_m(np.array([start] + [g.x for g in goals]))
    limit = path / sc.robot.v_max_mps
    out = {"timing": sc.plan_timing, "path_m": round(path, 3), "limit_s": round(limit, 3)}
    if sc.plan_timing != "min-time":
        return out
    traj, _ = trajectory_maker(sc, sc.robots)(np.asarray(start, dtype=float), goals, None,
                                              reach)
    # the same path at the bound's own pace on every chord, with no start, stop or bend:
    # what an abstract motion through these knots needs at the least (docs/math.md 12)
    far = sc.trajectory.far_sigmas if reach is None else max(1.0, REACH_SLACK * reach)
    chords = sum(chord_time(a, b, sc.robots, sc.robot.v_max_mps, sc.robot.omega_max_radps,
                            sc.trajectory.margin, far)
                 for a, b in zip(traj.x[:-1], traj.x[1:], strict=True))
    out.update(duration_s=round(traj.end, 3),
               ratio=round(traj.end / limit, 3) if limit > 0 else None,
               chords_s=round(chords, 3),
               margin=sc.trajectory.margin, reach_sigmas=reach,
               knots=[{"t": round(float(t), 4), "x": [round(float(v), 5) for v in x]}
                      for t, x in zip(traj.t, traj.x, strict=True)])
    return out
