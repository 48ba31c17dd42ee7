"""The mission logic of the supervisor: groups, their goals, splits and merges.

Pure and shared by the supervisor process and the lockstep twin (docs/architecture.md
sections 2 and 7).  The shell feeds abstract states in and carries out what
comes back: publish a goal, announce a membership, or run an auction for a
split (over Zenoh queries in the supervisor, in process in the twin) and hand
the result to :meth:`Mission.apply_split`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from swarm.core.abstraction import abstract_error, error_within
from swarm.mission.scenario import Goal, Scenario

__all__ = ["GoalSequencer", "TimedReference", "Mission", "GroupState", "SplitRequest",
           "split_potential", "planned_goals", "StallWatch"]

#: Constants of the potential (17) used for the split test V(s) > V_max.
SPLIT_BETA = 1.0
SPLIT_GAMMA = 2.0


class GoalSequencer:
    """Steps through a list of goals.

    The next goal becomes active when the current one is reached (every error
    component within tolerance; intermediate goals use the tolerance times
    ``waypoint_scale``, so that a group flows through a plan's waypoints instead of
    stopping at each) or, if it has ``after_s``, once that time has passed.

    Args:
        goals: the sequence; the last one is final.
        tolerance: (position m, angle rad, shape m^2).
        waypoint_scale: tolerance factor for the goals before the last.
    """

    def __init__(self, goals: tuple[Goal, ...], tolerance: tuple[float, float, float],
                 waypoint_scale: float = 1.0) -> None:
        if not goals:
            raise ValueError("at least one goal is needed")
        self.goals = goals
        self.tolerance = tolerance
        self.waypoint_tolerance = tuple(t * waypoint_scale for t in tolerance)
        self.index = 0

    @property
    def current(self) -> np.ndarray:
        """(5,) the active desired abstract state."""
        return np.array(self.goals[self.index].x)

    @property
    def final(self) -> bool:
        return self.index == len(self.goals) - 1

    def reached(self, x: np.ndarray | None) -> bool:
        """The active goal is reached (final tolerance for the last goal)."""
        tol = self.tolerance if self.final else self.waypoint_tolerance
        return x is not None and error_within(abstract_error(self.current, x), tol)

    def update(self, t_s: float, x: np.ndarray | None) -> bool:
        """Advance if due; returns True when the active goal changed."""
        changed = False
        while not self.final:
            nxt = self.goals[self.index + 1]
            if self.reached(x) or (nxt.after_s is not None and t_s >= nxt.after_s):
                self.index += 1
                changed = True
            else:
                break
        return changed


class TimedReference:
    """A group's goal that is a trajectory x_d(t) (docs/math.md section 12), with the
    interface of :class:`GoalSequencer`: ``current`` is x_d at the time of the last
    :meth:`update`, ``final`` once the trajectory has ended.

    The trajectory is made at the first update that knows the group's state, from that
    state: min-time through ``goals`` (``times`` None), or through knots at the given
    ``times`` (s from the mission's start) after a min-time lead-in from the state to the
    first knot.

    Args:
        goals: the states to pass; the last one is final.
        tolerance: (position m, angle rad, shape m^2).
        make: (start (5,), goals, times or None, reach or None) -> (trajectory, lead_s):
            the timing, with the scenario's robots, limits and obstacles (reach: how far
            out the group's farthest robot is, standard deviations).
        times: the knots' times, or None.
    """

    def __init__(self, goals: tuple[Goal, ...], tolerance: tuple[float, float, float],
                 make, times: tuple[float, ...] | None = None) -> None:
        self.goals = goals
        self.tolerance = tolerance
        self._make = make
        self._times = times
        self.traj = None  # swarm.core.trajectory.Trajectory, once made
        self.t0_s = 0.0  # its time origin, s from the mission's start
        self.lead_s = 0.0  # its lead-in from the group's state to the first given knot
        self.version = 0  # a new trajectory (made again: a restart of the supervisor)
        self.index = 0
        self._now_s = 0.0

    @property
    def ready(self) -> bool:
        return self.traj is not None

    @property
    def current(self) -> np.ndarray:
        if self.traj is None:
            return np.array(self.goals[-1].x)
        return self.at(self._now_s)[0]

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(x_d, xdot_d) at mission time t_s."""
        x, xdot = self.traj.at(t_s - self.t0_s)
        x = np.array(x)
        x[2] = (x[2] + np.pi / 2) % np.pi - np.pi / 2  # the goal message's convention
        return x, xdot

    @property
    def final(self) -> bool:
        return self.traj is not None and self._now_s >= self.t0_s + self.traj.end

    def reached(self, x: np.ndarray | None) -> bool:
        return self.final and x is not None and error_within(
            abstract_error(self.current, x), self.tolerance)

    def update(self, t_s: float, x: np.ndarray | None, reach: float | None = None) -> bool:
        """Advance the clock; make the trajectory if it is due.  True when it was made."""
        self._now_s = t_s
        if self.traj is not None or x is None:
            return False
        self.traj, self.lead_s = self._make(np.asarray(x, dtype=float), self.goals,
                                            self._times, reach)
        self.t0_s = t_s
        self.version += 1
        return True


def split_potential(x: np.ndarray, n: int, eps: float) -> float:
    """V(s) of eq. (17) with r0 = N eps / 2 (docs/math.md section 9), beta = 1, gamma = 2.

    Splitting halves N, hence r0, which lowers V for the same shape: the paper's
    reason for splitting when V(s) > V_max (Sec. VI).
    """
    from swarm.mission.planning import potential

    return float(potential(np.asarray(x[3:5], dtype=float), n, eps, SPLIT_BETA, SPLIT_GAMMA))


def planned_goals(sc: Scenario, start: np.ndarray):
    """Plan the scenario's [plan] from ``start`` (5,); returns (goals, PlanResult).

    Raises ValueError with a one-line reason when no path exists.
    """
    from swarm.mission.planning import Lattice, plan

    p = sc.plan
    assert p is not None
    lattice = Lattice.regular(p.mu1, p.mu2, p.step, p.n_theta, list(p.s1), list(p.s2))
    st = np.asarray(p.start if p.start is not None else start, dtype=float)
    bounds = p.planner_bounds
    res = plan(st, np.asarray(p.goal), list(sc.obstacles), lattice, sc.robots,
               sc.robot.epsilon, p.alpha, p.beta, p.gamma, r0=p.r0, k_sigma=p.k_sigma,
               rho=sc.robot.rho, bounds=bounds, potential_kind=p.potential)
    if not res.found:
        raise ValueError(f"no plan: {res.reason}")
    goals = tuple(Goal(tuple(float(v) for v in w)) for w in res.waypoints[1:])
    return goals, res


@dataclass
class GroupState:
    gid: int
    members: tuple[int, ...]
    seq: GoalSequencer | TimedReference
    retired: bool = False

    @property
    def timed(self) -> TimedReference | None:
        """The group's trajectory, if it follows one."""
        return self.seq if isinstance(self.seq, TimedReference) else None


@dataclass
class SplitRequest:
    """The shell must assign ``members`` to ``len(capacities)`` subgroups."""

    gid: int
    members: tuple[int, ...]
    capacities: np.ndarray
    centres: np.ndarray  # (K, 2) centre of each subgroup's first goal
    rule: str
    eps: float


@dataclass
class Mission:
    """Groups, goals, split and merge of one scenario.

    Args:
        sc: the scenario.
        goals0: goals of the first group instead of the scenario's (a computed plan).
    """

    sc: Scenario
    goals0: tuple[Goal, ...] | None = None
    groups: dict[int, GroupState] = field(default_factory=dict)
    split_done: bool = False
    split_pending: bool = False
    merge_done: bool = False
    splits: int = 0
    merges: int = 0

    def __post_init__(self) -> None:
        sc = self.sc
        for gid, spec in enumerate(sc.group_specs()):
            goals = self.goals0 if gid == 0 and self.goals0 is not None else spec.goals
            if gid == 0 and sc.trajectory.knots:
                kn = sc.trajectory.knots
                times = tuple(t for t, _ in kn) if sc.trajectory.timing == "given" else None
                seq = self._timed(tuple(Goal(x) for _, x in kn), times)
            elif gid == 0 and sc.plan is not None and sc.plan_timing == "min-time":
                seq = self._timed(goals)
            else:
                seq = self._sequencer(goals)
            self.groups[gid] = GroupState(gid, spec.robots, seq)

    def _sequencer(self, goals: tuple[Goal, ...]) -> GoalSequencer:
        return GoalSequencer(goals, self.sc.tolerance, self.sc.waypoint_scale)

    def _timed(self, goals: tuple[Goal, ...], times=None, n: int | None = None
               ) -> TimedReference:
        from swarm.mission.timing import trajectory_maker

        return TimedReference(goals, self.sc.tolerance,
                              trajectory_maker(self.sc, n or self.sc.robots), times)

    @property
    def active(self) -> list[GroupState]:
        return [g for g in self.groups.values() if not g.retired]

    def is_final(self, gid: int) -> bool:
        """The group pursues the last goal of the whole mission (no split or merge to
        come): what the goal messages call ``final``."""
        sc = self.sc
        return self.groups[gid].seq.final and not (
            sc.split is not None and not self.split_done) and not (
            sc.merge is not None and not self.merge_done)

    def group_of(self) -> dict[int, int]:
        """Robot id -> its active group."""
        return {r: g.gid for g in self.active for r in g.members}

    def _new_gid(self) -> int:
        return max(self.groups) + 1

    def update(self, t_s: float, abstracts: dict[int, np.ndarray],
               reaches: dict[int, float] | None = None):
        """Advance the mission.

        Args:
            t_s: time since the start.
            abstracts: latest abstract state (5,) of each group that has one.
            reaches: how far out each group's farthest robot is (standard deviations),
                for the timing of its trajectory.

        Returns:
            (changed goal group ids, membership changes [(gid, members)], split request
            or None).  A membership change with no members retires that group.
        """
        changed: list[int] = []
        members: list[tuple[int, tuple[int, ...]]] = []
        for g in self.active:
            x = abstracts.get(g.gid)
            made = g.seq.update(t_s, x, (reaches or {}).get(g.gid)) if g.timed is not None \
                else g.seq.update(t_s, x)
            if made:
                changed.append(g.gid)
        request = None
        sp = self.sc.split
        if sp is not None and not self.split_done and not self.split_pending:
            for g in self.active:
                if len(g.members) < 6:
                    continue
                due = sp.at_s is not None and t_s >= sp.at_s
                if sp.v_max is not None:
                    due = due or split_potential(g.seq.current, len(g.members),
                                                 self.sc.robot.epsilon) > sp.v_max
                if due:
                    from swarm.mission.auction import half_capacities

                    centres = np.array([gl[0].x[:2] for gl in sp.goals])
                    request = SplitRequest(g.gid, g.members, half_capacities(len(g.members)),
                                           centres, sp.rule, sp.eps)
                    self.split_pending = True
                    break
        mg = self.sc.merge
        if mg is not None and not self.merge_done and not self.split_pending:
            due = mg.at_s is not None and t_s >= mg.at_s
            if mg.after_goals and (sp is None or self.split_done):
                due = due or all(g.seq.final and g.seq.reached(abstracts.get(g.gid))
                                 for g in self.active)
            if due:
                members += self.merge()
                changed.append(max(self.groups))
        return changed, members, request

    def apply_split(self, request: SplitRequest, parts: list[list[int]]):
        """Create the subgroups of a split; returns membership changes [(gid, members)]."""
        sp = self.sc.split
        assert sp is not None
        # The stochastic rule guarantees no sizes: a subgroup of fewer than 3 robots has no
        # abstract state (docs/math.md section 1), so its robots join the largest subgroup.
        parts = [list(p) for p in parts]
        big = max(range(len(parts)), key=lambda k: len(parts[k]))
        for k, part in enumerate(parts):
            if k != big and len(part) < 3:
                parts[big].extend(part)
                part.clear()
        old = self.groups[request.gid]
        old.retired = True
        out: list[tuple[int, tuple[int, ...]]] = [(old.gid, ())]
        base = self._new_gid()  # subgroup k gets id base + k, as the stochastic event says
        for k, part in enumerate(parts):
            if not part:
                continue
            gid = base + k
            goals = sp.goals[k] if k < len(sp.goals) else old.seq.goals
            seq = self._timed(goals, n=len(part)) if self.sc.split_timing == "min-time" \
                else self._sequencer(goals)
            self.groups[gid] = GroupState(gid, tuple(sorted(part)), seq)
            out.append((gid, tuple(sorted(part))))
        self.split_done = True
        self.split_pending = False
        self.splits += 1
        return out

    def merge(self):
        """Merge every active group into a new one with the merge goals."""
        mg = self.sc.merge
        assert mg is not None
        act = self.active
        union = tuple(sorted(r for g in act for r in g.members))
        out: list[tuple[int, tuple[int, ...]]] = []
        for g in act:
            g.retired = True
            out.append((g.gid, ()))
        gid = self._new_gid()
        goals = mg.goals or act[-1].seq.goals[-1:]
        seq = self._timed(goals, n=len(union)) if self.sc.merge_timing == "min-time" \
            else self._sequencer(goals)
        self.groups[gid] = GroupState(gid, union, seq)
        out.append((gid, union))
        self.merge_done = True
        self.merges += 1
        return out


class StallWatch:
    """Tells when a group is stuck (docs/math.md section 5, "Deadlock"): its Lyapunov
    function L = 1/2 x~^T K x~ has not fallen by more than ``fraction`` over the last
    ``window_s``, and it is not at its goal.

    Fed with (time, L, at the goal) as the abstract states come; :attr:`stalled` says
    whether the group is stuck now, :meth:`update` whether that just changed.
    """

    def __init__(self, window_s: float = 10.0, fraction: float = 0.05) -> None:
        self.window_s, self.fraction = window_s, fraction
        self._hist: list[tuple[float, float]] = []
        self.stalled = False
        self.since_s: float | None = None

    def reset(self) -> None:
        """A new goal: what came before says nothing of the way to it."""
        self._hist = []

    def update(self, t_s: float, big_l: float, at_goal: bool) -> bool:
        """Take one sample; True when :attr:`stalled` changed."""
        hist = self._hist
        hist.append((t_s, big_l))
        while len(hist) > 1 and hist[1][0] <= t_s - self.window_s:
            hist.pop(0)  # keep one sample at least the window old
        old_t, old_l = hist[0]
        if at_goal:
            now = False
        elif t_s - old_t < self.window_s:
            now = self.stalled  # not enough history to change its mind
        else:
            now = big_l > (1.0 - self.fraction) * old_l
        if now == self.stalled:
            return False
        self.stalled = now
        self.since_s = (old_t if now else None)
        return True
