"""Scenario files (TOML): schema, validation and initial conditions.

A scenario is refused with a :class:`ScenarioError` whose message is one line
naming the problem (unknown key, wrong type, impossible value).  The format is
documented in docs/scenarios.md.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from swarm.core.abstraction import normalize_goal
from swarm.core.consensus import EstimatorParams, stable_gains
from swarm.core.params import SAFETY_RULES, ControlParams, RobotParams

__all__ = ["ScenarioError", "Scenario", "Goal", "GroupSpec", "PlanSpec", "SplitSpec",
           "MergeSpec", "load_scenario", "parse_scenario", "initial_poses", "robot_rates",
           "parse_goal", "EXAMPLES_DIR"]

#: How robots learn their group's abstract state: from the observer, or by consensus.
ESTIMATOR_MODES = ("observer", "consensus")


def _examples_dir() -> Path:
    """The folder of the built-in scenarios: the package ``swarm.examples`` (the repository's
    ``examples/``, installed with the package)."""
    from importlib.resources import files

    return Path(str(files("swarm.examples")))


EXAMPLES_DIR = _examples_dir()


class ScenarioError(ValueError):
    """A scenario (file or override) that cannot be run; the message is one line."""


@dataclass(frozen=True, slots=True)
class Goal:
    """One desired abstract state; ``after_s`` switches to it at that time, else
    it becomes active when the previous goal is reached."""

    x: tuple[float, float, float, float, float]
    after_s: float | None = None


@dataclass(frozen=True, slots=True)
class GroupSpec:
    """An initial group: its robots (ids), where they start and the goals it follows."""

    robots: tuple[int, ...]
    start_region: tuple[float, float, float, float]
    goals: tuple[Goal, ...]


@dataclass(frozen=True, slots=True)
class PlanSpec:
    """[plan]: plan the group's goals through the obstacles (docs/math.md section 9)."""

    goal: tuple[float, float, float, float, float]
    start: tuple[float, float, float, float, float] | None
    mu1: tuple[float, float]
    mu2: tuple[float, float]
    step: float
    n_theta: int
    s1: tuple[float, ...]
    s2: tuple[float, ...]
    alpha: float
    beta: float
    gamma: float
    r0: float | None
    k_sigma: float
    potential: str
    bounds: tuple[float, float, float, float] | None  # as written: xmin, ymin, xmax, ymax

    @property
    def planner_bounds(self) -> tuple[float, float, float, float] | None:
        """The workspace as the planner takes it: (xmin, xmax, ymin, ymax)."""
        b = self.bounds
        return None if b is None else (b[0], b[2], b[1], b[3])


@dataclass(frozen=True, slots=True)
class SplitSpec:
    """[split]: split a group in two (paper Sec. VI)."""

    rule: str  # "auction" or "stochastic"
    v_max: float | None  # split when V(s) of the active goal exceeds this
    at_s: float | None  # or at this time
    eps: float  # auction bid increment
    round_timeout_s: float
    goals: tuple[tuple[Goal, ...], ...]  # goals of each subgroup, in order


@dataclass(frozen=True, slots=True)
class MergeSpec:
    """[merge]: merge every group into one (paper Sec. VI-C)."""

    at_s: float | None  # at this time, or
    after_goals: bool  # once every group has reached its last goal
    goals: tuple[Goal, ...]


@dataclass(frozen=True, slots=True)
class TrajectorySpec:
    """[trajectory]: a timed reference x_d(t) for the first group instead of set points
    (docs/math.md section 12), and how every trajectory of the scenario is timed.

    knots: (t or None, x) each; t in s from the start of the mission (all given, or
    none: ``timing`` "min-time" then chooses them).  margin: the share of v_max and
    omega_max a min-time trajectory may ask of the farthest robot; far_sigmas: how far
    out, in standard deviations, the farthest robot is taken to be."""

    knots: tuple[tuple[float | None, tuple[float, float, float, float, float]], ...] = ()
    timing: str = "given"
    margin: float = 1.0
    far_sigmas: float = 2.0


#: How plans, splits and merges pass their goals: "min-time" (a trajectory timed as
#: fast as the robots can follow) or "waypoints" (set points, one after another).
TIMINGS = ("min-time", "waypoints")
#: An intermediate goal is reached within this many times the convergence tolerance.
WAYPOINT_SCALE = 3.0


@dataclass(frozen=True, slots=True)
class Scenario:
    name: str
    description: str
    seed: int
    duration_s: float
    robots: int
    robot: RobotParams
    control: ControlParams
    rate_hz: tuple[float, float]
    phase: str  # "random" or "aligned"
    start_region: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax for `region_robots`
    region_robots: int
    start_spacing_m: float
    observer_rate_hz: float
    observer_mode: str  # "published" (from robots' messages) or "ideal" (true positions)
    observer_noise_m: float
    goals: tuple[Goal, ...]
    tolerance: tuple[float, float, float]  # position m, angle rad, shape m^2
    hold_s: float
    dt_s: float
    source: str = ""
    raw: dict = field(default_factory=dict, compare=False)
    obstacles: tuple[np.ndarray, ...] = ()
    groups: tuple[GroupSpec, ...] = ()
    plan: PlanSpec | None = None
    split: SplitSpec | None = None
    merge: MergeSpec | None = None
    waypoint_scale: float = WAYPOINT_SCALE
    stall_window_s: float = 10.0  # a group is stuck when L has not fallen ...
    stall_fraction: float = 0.05  # ... by this fraction over the window
    estimator: str = "observer"  # "observer" or "consensus" (docs/consensus.md)
    estimator_params: EstimatorParams = field(default_factory=EstimatorParams)
    # fixed start instead of draws from the seed: axle poses (N, 3), rates (N,) Hz and
    # phases (N,) in [0, 1) (a case to reproduce, e.g. a jam kept as a test)
    poses: tuple[tuple[float, float, float], ...] | None = None
    rates: tuple[float, ...] | None = None
    phases: tuple[float, ...] | None = None
    trajectory: TrajectorySpec = field(default_factory=TrajectorySpec)
    # how a plan, a split and a merge pass their goals (TIMINGS)
    # (a split's and a merge's default is set points: each robot then runs at its own top
    # speed, where a trajectory moves them all in proportion, at the farthest one's pace;
    # docs/math.md section 12)
    plan_timing: str = "min-time"
    split_timing: str = "waypoints"
    merge_timing: str = "waypoints"

    def group_specs(self) -> tuple[GroupSpec, ...]:
        """The initial groups: the [[groups]] of the file, or one group of every robot."""
        if self.groups:
            return self.groups
        return (GroupSpec(tuple(range(self.robots)), self.start_region, self.goals),)

    def tight_goals(self) -> list[str]:
        """A warning for each goal whose shape is tighter than its group can hold, the
        robots standing the activation radius apart (docs/math.md section 11)."""
        from swarm.core.packing import tightness
        from swarm.mission.auction import half_capacities

        d = self.robot.epsilon
        checks: list[tuple[str, int, tuple[Goal, ...]]] = []
        for k, spec in enumerate(self.group_specs()):
            checks.append((f"group {k}", len(spec.robots), spec.goals))
        if self.split is not None:
            n = max(len(spec.robots) for spec in self.group_specs())
            for k, (gl, m) in enumerate(zip(self.split.goals, half_capacities(n),
                                            strict=False)):
                checks.append((f"split subgroup {k}", int(m), gl))
        if self.merge is not None and self.merge.goals:
            checks.append(("merged group", self.robots, self.merge.goals))
        out = []
        for who, n, goals in checks:
            for i, g in enumerate(goals):
                why = tightness(g.x[3], g.x[4], n, d)
                if why:
                    out.append(f"goal {i + 1} of the {who} ({n} robots): {why} "
                               f"(docs/math.md section 11)")
        return out

    @property
    def final_goal(self) -> np.ndarray:
        """(5,) the last goal of the mission (the merge's, if there is one)."""
        if self.merge is not None and self.merge.goals:
            return np.array(self.merge.goals[-1].x)
        return np.array(self.group_specs()[-1].goals[-1].x)

    def with_overrides(
        self,
        robots: int | None = None,
        seed: int | None = None,
        goal: tuple[float, ...] | None = None,
        duration_s: float | None = None,
        rate_hz: tuple[float, float] | None = None,
        estimator: str | None = None,
    ) -> Scenario:
        """Apply CLI overrides, validating them like the file's values."""
        sc = self
        if estimator is not None:
            sc = replace(sc, estimator=_estimator_mode(estimator, "--estimator"))
        if robots is not None:
            if robots < 3:
                raise ScenarioError(f"--robots must be >= 3 (got {robots})")
            if (sc.groups or sc.poses or sc.rates or sc.phases) and robots != sc.robots:
                raise ScenarioError(
                    f"--robots: this scenario fixes its groups or its start "
                    f"({sc.robots} robots)")
            sc = replace(sc, robots=int(robots))
        if seed is not None:
            if seed < 0:
                raise ScenarioError(f"--seed must be >= 0 (got {seed})")
            sc = replace(sc, seed=int(seed))
        if goal is not None:
            if sc.groups or sc.plan or sc.split or sc.merge:
                raise ScenarioError("--goal: this scenario's goals come from its groups, "
                                    "plan, split or merge")
            sc = replace(sc, goals=(Goal(_check_goal(goal, "--goal")),))
        if duration_s is not None:
            if not (duration_s > 0 and math.isfinite(duration_s)):
                raise ScenarioError(f"--duration must be a positive number (got {duration_s})")
            sc = replace(sc, duration_s=float(duration_s))
        if rate_hz is not None:
            sc = replace(sc, rate_hz=_check_rate(rate_hz, "--rate"))
        return sc


# --- schema -----------------------------------------------------------------------

_NUM = (int, float)

_SCHEMA: dict[str, dict[str, Any]] = {
    "": {
        "name": str, "description": str, "seed": int, "duration_s": _NUM, "dt_s": _NUM,
        "robots": dict, "control": dict, "observer": dict, "goals": list, "convergence": dict,
        "obstacles": list, "groups": list, "plan": dict, "split": dict, "merge": dict,
        "estimator": dict, "trajectory": dict,
    },
    "robots": {
        "count": int, "radius_m": _NUM, "offset_m": _NUM, "safety_margin_m": _NUM,
        "v_max_mps": _NUM, "omega_max_radps": _NUM, "rate_hz": list, "phase": str,
        "start_region": list, "start_spacing_m": _NUM, "poses": list, "rates_hz": list,
        "phases": list,
    },
    "control": {
        "gains": list, "safety": str, "watchdog_s": _NUM, "max_neighbours": int,
        "recovery_gain": _NUM, "barrier_rate": _NUM, "clearance_gain": _NUM,
        "clearance_m": _NUM, "escape_max_s": _NUM, "detour": bool, "stuck_after_s": _NUM,
        "detour_max_s": _NUM, "stuck_progress": _NUM,
    },
    "observer": {"rate_hz": _NUM, "mode": str, "noise_m": _NUM},
    "estimator": {"mode": str, "k_p": _NUM, "k_i": _NUM, "gamma": _NUM, "dt_max_s": _NUM,
                  "stale_s": _NUM, "dead_s": _NUM, "warmup_s": _NUM, "s_min_m2": _NUM,
                  "rate_hz": _NUM, "moving_frame": bool, "cell_m": _NUM},
    "goals": {"x": list, "after_s": _NUM},
    "convergence": {"position_m": _NUM, "angle_rad": _NUM, "shape_m2": _NUM, "hold_s": _NUM,
                    "waypoint_scale": _NUM, "stall_window_s": _NUM, "stall_fraction": _NUM},
    "obstacles": {"vertices": list},
    "groups": {"count": int, "start_region": list, "goals": list},
    "plan": {"goal": list, "start": list, "mu1": list, "mu2": list, "step": _NUM,
             "n_theta": int, "s1": list, "s2": list, "alpha": _NUM, "beta": _NUM,
             "gamma": _NUM, "r0": _NUM, "k_sigma": _NUM, "potential": str, "bounds": list,
             "timing": str},
    "split": {"rule": str, "v_max": _NUM, "at_s": _NUM, "eps": _NUM, "round_timeout_s": _NUM,
              "goals": list, "timing": str},
    "merge": {"at_s": _NUM, "after_goals": bool, "goals": list, "timing": str},
    "trajectory": {"knots": list, "timing": str, "margin": _NUM, "far_sigmas": _NUM},
    "knots": {"t": _NUM, "x": list},
}


def _type_name(t: Any) -> str:
    if t is _NUM:
        return "a number"
    return {str: "a string", int: "an integer", list: "a list", dict: "a table",
            bool: "true or false"}[t]


def _check_table(table: dict, section: str) -> None:
    allowed = _SCHEMA[section]
    where = f"[{section}]" if section else "top level"
    for key, value in table.items():
        if key not in allowed:
            raise ScenarioError(
                f"unknown key '{key}' in {where} (allowed: {', '.join(sorted(allowed))})"
            )
        t = allowed[key]
        ok = isinstance(value, t) and (t is bool or not isinstance(value, bool))
        if t is _NUM and ok and not math.isfinite(float(value)):
            ok = False
        if not ok:
            raise ScenarioError(f"'{key}' in {where} must be {_type_name(t)}, got {value!r}")


def _positive(value: float, what: str, allow_zero: bool = False) -> float:
    v = float(value)
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ScenarioError(f"{what} must be {'>= 0' if allow_zero else '> 0'} (got {value})")
    return v


def _numbers(value: list, n: int, what: str) -> tuple[float, ...]:
    if len(value) != n or not all(isinstance(v, _NUM) and not isinstance(v, bool) for v in value):
        raise ScenarioError(f"{what} must be a list of {n} numbers (got {value!r})")
    out = tuple(float(v) for v in value)
    if not all(math.isfinite(v) for v in out):
        raise ScenarioError(f"{what} must hold finite numbers (got {value!r})")
    return out


def _check_goal(value: Any, what: str) -> tuple[float, float, float, float, float]:
    x = _numbers(list(value), 5, what)
    if x[3] <= 0 or x[4] <= 0:
        raise ScenarioError(
            f"{what}: the shape variables s1, s2 must be > 0 (got {x[3]}, {x[4]})"
        )
    return tuple(float(v) for v in normalize_goal(np.array(x)))  # type: ignore[return-value]


def _check_rate(value: Any, what: str) -> tuple[float, float]:
    lo, hi = _numbers(list(value), 2, what)
    if not (0 < lo <= hi):
        raise ScenarioError(f"{what} must be LO:HI with 0 < LO <= HI (got {lo}, {hi})")
    if hi > 1000:
        raise ScenarioError(f"{what}: a control rate above 1000 Hz is not supported (got {hi})")
    return lo, hi


def parse_goal(text: str) -> tuple[float, ...]:
    """Parse 'MU1,MU2,THETA,S1,S2' from the command line (validated later)."""
    parts = text.split(",")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise ScenarioError(f"--goal must be MU1,MU2,THETA,S1,S2 (got {text!r})") from None
    _check_goal(vals, "--goal")
    return vals


def parse_rate(text: str) -> tuple[float, float]:
    """Parse 'LO:HI' (or a single 'HZ') for --rate."""
    parts = text.split(":")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ScenarioError(f"--rate must be LO:HI in Hz (got {text!r})") from None
    if len(vals) == 1:
        vals = vals * 2
    return _check_rate(vals, "--rate")


def parse_scenario(data: dict, source: str = "<scenario>") -> Scenario:
    """Validate a parsed TOML document and build a Scenario: the robots, their control,
    the start, the observer, the mission (goals, trajectory, groups, plan, split, merge)
    and the convergence test, each from its own table."""
    _check_table(data, "")
    for sec in ("robots", "control", "observer", "convergence", "estimator"):
        _check_table(data.get(sec, {}), sec)
    rb = data.get("robots", {})
    count, robot = _parse_robots(rb)
    mission = _parse_mission(data, rb, count)
    count = mission.pop("robots")
    poses, rates, phases = _fixed_start(rb, count)
    est = data.get("estimator", {})
    return Scenario(
        name=data.get("name", Path(source).stem),
        description=data.get("description", ""),
        seed=_seed(data.get("seed", 0)),
        duration_s=_positive(data.get("duration_s", 60.0), "duration_s"),
        robots=count,
        robot=robot,
        control=_parse_control(data.get("control", {})),
        region_robots=count,
        **_parse_start(rb, robot),
        **_parse_observer(data.get("observer", {})),
        **_parse_convergence(data.get("convergence", {})),
        **mission,
        dt_s=_positive(data.get("dt_s", 0.001), "dt_s"),
        source=source,
        raw=data,
        estimator=_estimator_mode(est.get("mode", "observer"), "estimator.mode"),
        estimator_params=_estimator_params(est),
        poses=poses,
        rates=rates,
        phases=phases,
    )


def _parse_robots(rb: dict) -> tuple[int, RobotParams]:
    """[robots]: how many, and their size and limits."""
    count = rb.get("count", 20)
    if count < 3:
        raise ScenarioError(f"robots.count must be >= 3 (got {count}): the abstract state needs 3")
    d = RobotParams()
    robot = RobotParams(
        radius_m=_positive(rb.get("radius_m", d.radius_m), "robots.radius_m"),
        offset_m=_positive(rb.get("offset_m", d.offset_m), "robots.offset_m"),
        safety_margin_m=_positive(rb.get("safety_margin_m", d.safety_margin_m),
                                  "robots.safety_margin_m", True),
        v_max_mps=_positive(rb.get("v_max_mps", d.v_max_mps), "robots.v_max_mps"),
        omega_max_radps=_positive(rb.get("omega_max_radps", d.omega_max_radps),
                                  "robots.omega_max_radps"),
    )
    return count, robot


def _parse_control(ct: dict) -> ControlParams:
    """[control]: the gains, the safety rule and the deadlock rule (defaults: ControlParams)."""
    d = ControlParams()
    gains = _numbers(ct.get("gains", list(d.gains)), 5, "control.gains")
    if any(g <= 0 for g in gains):
        raise ScenarioError(f"control.gains must all be > 0 (got {list(gains)})")
    safety = ct.get("safety", d.safety)
    if safety not in SAFETY_RULES:
        raise ScenarioError(f"control.safety must be one of {', '.join(SAFETY_RULES)} "
                            f"(got {safety!r})")
    max_nb = ct.get("max_neighbours", d.max_neighbours)
    if max_nb < 1:
        raise ScenarioError(f"control.max_neighbours must be >= 1 (got {max_nb})")

    def pos(key: str, zero_ok: bool = False) -> float:
        return _positive(ct.get(key, getattr(d, key)), f"control.{key}", zero_ok)

    return ControlParams(
        gains=gains, safety=safety, max_neighbours=max_nb, detour=ct.get("detour", d.detour),
        watchdog_s=pos("watchdog_s"), recovery_gain=pos("recovery_gain", True),
        barrier_rate=pos("barrier_rate"), clearance_gain=pos("clearance_gain", True),
        clearance_m=pos("clearance_m", True), escape_max_s=pos("escape_max_s"),
        stuck_after_s=pos("stuck_after_s"), detour_max_s=pos("detour_max_s"),
        stuck_progress=_fraction(ct.get("stuck_progress", d.stuck_progress),
                                 "control.stuck_progress", closed=True),
    )


def _parse_start(rb: dict, robot: RobotParams) -> dict:
    """[robots]: where and how the robots start (rates, phases, region, spacing)."""
    phase = rb.get("phase", "random")
    if phase not in ("random", "aligned"):
        raise ScenarioError(f"robots.phase must be 'random' or 'aligned' (got {phase!r})")
    region = _numbers(rb.get("start_region", [-2.0, -2.0, 2.0, 2.0]), 4, "robots.start_region")
    if not (region[0] < region[2] and region[1] < region[3]):
        raise ScenarioError(f"robots.start_region must be [xmin, ymin, xmax, ymax] (got {region})")
    return {"rate_hz": _check_rate(rb.get("rate_hz", [8.0, 15.0]), "robots.rate_hz"),
            "phase": phase, "start_region": region,
            "start_spacing_m": _positive(rb.get("start_spacing_m", robot.epsilon),
                                         "robots.start_spacing_m")}


def _parse_observer(ob: dict) -> dict:
    mode = ob.get("mode", "published")
    if mode not in ("published", "ideal"):
        raise ScenarioError(f"observer.mode must be 'published' or 'ideal' (got {mode!r})")
    return {"observer_rate_hz": _positive(ob.get("rate_hz", 20.0), "observer.rate_hz"),
            "observer_mode": mode,
            "observer_noise_m": _positive(ob.get("noise_m", 0.0), "observer.noise_m", True)}


def _parse_convergence(cv: dict) -> dict:
    return {
        "tolerance": (_positive(cv.get("position_m", 0.05), "convergence.position_m"),
                      _positive(cv.get("angle_rad", 0.05), "convergence.angle_rad"),
                      _positive(cv.get("shape_m2", 0.05), "convergence.shape_m2")),
        "hold_s": _positive(cv.get("hold_s", 1.0), "convergence.hold_s", True),
        "waypoint_scale": _positive(cv.get("waypoint_scale", WAYPOINT_SCALE),
                                    "convergence.waypoint_scale"),
        "stall_window_s": _positive(cv.get("stall_window_s", 10.0),
                                    "convergence.stall_window_s"),
        "stall_fraction": _fraction(cv.get("stall_fraction", 0.05),
                                    "convergence.stall_fraction"),
    }


def _parse_groups(groups_raw: list) -> list[GroupSpec]:
    """[[groups]]: each group's robots (numbered in file order), region and goals."""
    groups: list[GroupSpec] = []
    first = 0
    for k, g in enumerate(groups_raw):
        where = f"groups[{k}]"
        if not isinstance(g, dict):
            raise ScenarioError(f"{where} must be a table")
        _check_table(g, "groups")
        cnt = g.get("count", 0)
        if cnt < 1:
            raise ScenarioError(f"{where}.count must be >= 1 (got {cnt})")
        reg = _region(g.get("start_region"), f"{where}.start_region")
        if "goals" not in g:
            raise ScenarioError(f"{where} needs goals = [[mu1, mu2, theta, s1, s2], ...]")
        groups.append(GroupSpec(tuple(range(first, first + cnt)), reg,
                                _goal_list(g["goals"], f"{where}.goals")))
        first += cnt
    return groups


def _parse_mission(data: dict, rb: dict, count: int) -> dict:
    """The goals, trajectory, obstacles, groups, plan, split and merge, and the robot
    count the groups give (key ``robots``)."""
    groups_raw = data.get("groups", [])
    goals_raw = data.get("goals")
    trajectory = _parse_trajectory(data.get("trajectory", {}))
    if not goals_raw and not groups_raw and "plan" not in data and not trajectory.knots:
        raise ScenarioError("the scenario needs at least one [[goals]] entry with x = [5 numbers]"
                            " (or [trajectory] knots)")
    goals = _parse_goals(goals_raw, "goals") if goals_raw else ()
    if trajectory.knots:
        if goals_raw or groups_raw or "plan" in data:
            raise ScenarioError("[trajectory] knots are the first group's goals: leave out "
                                "[[goals]], [[groups]] and [plan]")
        goals = (Goal(trajectory.knots[-1][1]),)
    groups = _parse_groups(groups_raw)
    if groups:
        held = sum(len(g.robots) for g in groups)
        if "count" in rb and rb["count"] != held:
            raise ScenarioError(f"robots.count = {rb['count']} but the groups hold {held}")
        count = held
        if not goals:
            goals = groups[-1].goals
    if "split" in data and max((len(g.robots) for g in groups), default=count) < 6:
        raise ScenarioError("[split] needs a group of at least 6 robots (two subgroups of 3)")
    plan = _parse_plan(data["plan"], goals) if "plan" in data else None
    if plan is not None:
        goals = (Goal(plan.goal),)
    return {
        "robots": count, "goals": tuple(goals), "groups": tuple(groups), "plan": plan,
        "obstacles": tuple(_parse_obstacle(o, k) for k, o in enumerate(data.get("obstacles",
                                                                                  []))),
        "split": _parse_split(data["split"]) if "split" in data else None,
        "merge": _parse_merge(data["merge"]) if "merge" in data else None,
        "trajectory": trajectory,
        "plan_timing": _timing(data.get("plan", {}), "plan", "min-time"),
        "split_timing": _timing(data.get("split", {}), "split", "waypoints"),
        "merge_timing": _timing(data.get("merge", {}), "merge", "waypoints"),
    }


def _timing(table: dict, where: str, default: str) -> str:
    t = table.get("timing", default) if isinstance(table, dict) else default
    if t not in TIMINGS:
        raise ScenarioError(f"{where}.timing must be one of {', '.join(TIMINGS)} (got {t!r})")
    return t


def _parse_trajectory(tr: dict) -> TrajectorySpec:
    """[trajectory]: knots = [{t = s, x = [mu1, mu2, theta, s1, s2]}, ...] (every t given,
    increasing), or knots without t and timing = "min-time"; margin, far_sigmas."""
    _check_table(tr, "trajectory")
    dflt = TrajectorySpec()
    margin = _positive(tr.get("margin", dflt.margin), "trajectory.margin")
    if margin > 1.0:
        raise ScenarioError(f"trajectory.margin must be in (0, 1] (got {margin})")
    far = _positive(tr.get("far_sigmas", dflt.far_sigmas), "trajectory.far_sigmas")
    raw = tr.get("knots", [])
    if not isinstance(raw, list):
        raise ScenarioError("trajectory.knots must be a list of {t = s, x = [5 numbers]}")
    knots = []
    for k, kn in enumerate(raw):
        where = f"trajectory.knots[{k}]"
        if not isinstance(kn, dict) or "x" not in kn:
            raise ScenarioError(f"{where} must be a table with x = [mu1, mu2, theta, s1, s2]")
        _check_table(kn, "knots")
        t = kn.get("t")
        knots.append((None if t is None else float(_positive(t, f"{where}.t", True)),
                      _check_goal(kn["x"], f"{where}.x")))
    given = [t is not None for t, _ in knots]
    timing = tr.get("timing", "given" if all(given) else "min-time")
    if timing not in ("given", "min-time"):
        raise ScenarioError(f"trajectory.timing must be 'given' or 'min-time' (got {timing!r})")
    if knots and len(knots) < 2:
        raise ScenarioError("trajectory.knots needs at least 2 knots")
    if knots and timing == "given":
        if not all(given):
            raise ScenarioError("trajectory.knots: every knot needs t (or set timing = "
                                "\"min-time\" and give none)")
        ts = [t for t, _ in knots]
        if any(b <= a for a, b in zip(ts, ts[1:], strict=False)):
            raise ScenarioError(f"trajectory.knots: the times must increase (got {ts})")
    if timing == "min-time" and any(given):
        raise ScenarioError("trajectory.knots: with timing = \"min-time\" give no t")
    return TrajectorySpec(tuple(knots), timing, margin, far)


def _fixed_start(rb: dict, count: int):
    """robots.poses ([x, y, psi] of each axle), robots.rates_hz and robots.phases: a fixed
    start instead of draws from the seed (each optional, each with one entry a robot)."""
    out = []
    for key, width in (("poses", 3), ("rates_hz", 1), ("phases", 1)):
        raw = rb.get(key)
        if raw is None:
            out.append(None)
            continue
        if len(raw) != count:
            raise ScenarioError(f"robots.{key} must have one entry for each of the {count} "
                                f"robots (got {len(raw)})")
        if width == 3:
            out.append(tuple(_numbers(v, 3, f"robots.{key}[{i}]") for i, v in enumerate(raw)))
            continue
        vals = _numbers(raw, count, f"robots.{key}")
        if key == "rates_hz" and any(v <= 0 for v in vals):
            raise ScenarioError(f"robots.rates_hz must all be > 0 (got {list(vals)})")
        if key == "phases" and any(not 0 <= v < 1 for v in vals):
            raise ScenarioError(f"robots.phases must be in [0, 1) (got {list(vals)})")
        out.append(vals)
    return tuple(out)


def _estimator_mode(mode: str, what: str) -> str:
    if mode not in ESTIMATOR_MODES:
        raise ScenarioError(f"{what} must be 'observer' or 'consensus' (got {mode!r})")
    return mode


def _estimator_params(es: dict) -> EstimatorParams:
    """[estimator]: the consensus estimator's constants (docs/consensus.md section 2),
    refused if its steps would be unstable."""
    rate = _positive(es.get("rate_hz", EstimatorParams().rate_hz), "estimator.rate_hz", True)
    d = EstimatorParams() if rate > 0 else EstimatorParams.at_control_rate()
    p = EstimatorParams(
        k_p=_positive(es.get("k_p", d.k_p), "estimator.k_p"),
        k_i=_positive(es.get("k_i", d.k_i), "estimator.k_i"),
        gamma=_positive(es.get("gamma", d.gamma), "estimator.gamma"),
        dt_max=_positive(es.get("dt_max_s", d.dt_max), "estimator.dt_max_s"),
        t_stale=_positive(es.get("stale_s", d.t_stale), "estimator.stale_s"),
        t_dead=_positive(es.get("dead_s", d.t_dead), "estimator.dead_s"),
        warmup_s=_positive(es.get("warmup_s", d.warmup_s), "estimator.warmup_s", True),
        s_min=_positive(es.get("s_min_m2", d.s_min), "estimator.s_min_m2"),
        rate_hz=rate,
        moving_frame=bool(es.get("moving_frame", d.moving_frame)),
        cell_m=_positive(es.get("cell_m", d.cell_m), "estimator.cell_m", True),
    )
    if not stable_gains(p.k_p, p.k_i, p.gamma, p.dt_max):
        raise ScenarioError(
            f"estimator: k_p = {p.k_p:g}, k_i = {p.k_i:g}, gamma = {p.gamma:g} are unstable "
            f"for steps of dt_max_s = {p.dt_max:g} s (docs/consensus.md section 2: the test "
            f"k_i^2 dt lambda^2 < gamma + k_p lambda for lambda up to 2)")
    return p


def _fraction(value: float, what: str, closed: bool = False) -> float:
    """A number in (0, 1), or with ``closed`` in [0, 1]."""
    v = float(value)
    if not (0.0 <= v <= 1.0 if closed else 0.0 < v < 1.0):
        raise ScenarioError(f"{what} must be in {'[0, 1]' if closed else '(0, 1)'} "
                            f"(got {value})")
    return v


def _seed(v: int) -> int:
    if v < 0:
        raise ScenarioError(f"seed must be >= 0 (got {v})")
    return v


def _parse_goals(raw: list, where: str) -> tuple[Goal, ...]:
    """[[goals]] tables: x = [5 numbers], optional after_s."""
    goals = []
    for k, g in enumerate(raw):
        if not isinstance(g, dict):
            raise ScenarioError(f"{where}[{k}] must be a table with x = [5 numbers]")
        _check_table(g, "goals")
        if "x" not in g:
            raise ScenarioError(f"{where}[{k}] needs x = [mu1, mu2, theta, s1, s2]")
        after = g.get("after_s")
        if after is not None:
            after = _positive(after, f"{where}[{k}].after_s", True)
        goals.append(Goal(_check_goal(g["x"], f"{where}[{k}].x"), after))
    return tuple(goals)


def _goal_list(raw: Any, where: str) -> tuple[Goal, ...]:
    """A list of abstract states [[mu1, mu2, theta, s1, s2], ...] (compact goal form)."""
    if not isinstance(raw, list) or not raw:
        raise ScenarioError(f"{where} must be a non-empty list of [mu1, mu2, theta, s1, s2]")
    return tuple(Goal(_check_goal(g if isinstance(g, list) else [g], f"{where}[{k}]"))
                 for k, g in enumerate(raw))


def _region(raw: Any, where: str) -> tuple[float, float, float, float]:
    if raw is None:
        raise ScenarioError(f"{where} is required: [xmin, ymin, xmax, ymax]")
    r = _numbers(raw, 4, where)
    if not (r[0] < r[2] and r[1] < r[3]):
        raise ScenarioError(f"{where} must be [xmin, ymin, xmax, ymax] (got {list(r)})")
    return r  # type: ignore[return-value]


def _parse_obstacle(o: Any, k: int) -> np.ndarray:
    where = f"obstacles[{k}]"
    if not isinstance(o, dict):
        raise ScenarioError(f"{where} must be a table with vertices = [[x, y], ...]")
    _check_table(o, "obstacles")
    v = o.get("vertices")
    if not isinstance(v, list) or len(v) < 3:
        raise ScenarioError(f"{where}.vertices must list at least 3 [x, y] points")
    pts = np.array([_numbers(p if isinstance(p, list) else [p], 2, f"{where}.vertices")
                    for p in v])
    return pts


def _parse_plan(p: dict, goals: tuple[Goal, ...]) -> PlanSpec:
    _check_table(p, "plan")
    if "goal" in p:
        goal = _check_goal(p["goal"], "plan.goal")
    elif goals:
        goal = goals[-1].x
    else:
        raise ScenarioError("plan.goal is required (or a [[goals]] entry)")
    start = _check_goal(p["start"], "plan.start") if "start" in p else None
    s1 = tuple(_positive(v, "plan.s1") for v in p.get("s1", [0.25, 0.5, 1.0, 2.0]))
    s2 = tuple(_positive(v, "plan.s2") for v in p.get("s2", list(s1)))
    pot = p.get("potential", "reference")
    if pot not in ("reference", "shifted"):
        raise ScenarioError(f"plan.potential must be 'reference' or 'shifted' (got {pot!r})")
    gamma = float(p.get("gamma", 2.0))
    if gamma <= 1:
        raise ScenarioError(f"plan.gamma must be > 1 (got {gamma})")
    n_theta = p.get("n_theta", 8)
    if n_theta < 1:
        raise ScenarioError(f"plan.n_theta must be >= 1 (got {n_theta})")
    bounds = _region(p["bounds"], "plan.bounds") if "bounds" in p else None
    return PlanSpec(
        goal=goal, start=start,
        mu1=_numbers(p.get("mu1", [-5.0, 5.0]), 2, "plan.mu1"),  # type: ignore[arg-type]
        mu2=_numbers(p.get("mu2", [-5.0, 5.0]), 2, "plan.mu2"),  # type: ignore[arg-type]
        step=_positive(p.get("step", 0.5), "plan.step"), n_theta=n_theta, s1=s1, s2=s2,
        alpha=_positive(p.get("alpha", 1.0), "plan.alpha"),
        beta=_positive(p.get("beta", 1.0), "plan.beta"), gamma=gamma,
        r0=_positive(p["r0"], "plan.r0") if "r0" in p else None,
        k_sigma=_positive(p.get("k_sigma", 1.0), "plan.k_sigma"), potential=pot,
        bounds=bounds,
    )


def _parse_split(p: dict) -> SplitSpec:
    _check_table(p, "split")
    rule = p.get("rule", "auction")
    if rule not in ("auction", "stochastic"):
        raise ScenarioError(f"split.rule must be 'auction' or 'stochastic' (got {rule!r})")
    if "v_max" not in p and "at_s" not in p:
        raise ScenarioError("[split] needs v_max (split when V(s) > v_max) or at_s")
    goals_raw = p.get("goals")
    if not isinstance(goals_raw, list) or len(goals_raw) != 2:
        raise ScenarioError("split.goals must hold two goal lists, one per subgroup")
    goals = tuple(_goal_list(g, f"split.goals[{k}]") for k, g in enumerate(goals_raw))
    return SplitSpec(
        rule=rule,
        v_max=float(p["v_max"]) if "v_max" in p else None,
        at_s=_positive(p["at_s"], "split.at_s", True) if "at_s" in p else None,
        eps=_positive(p.get("eps", 0.01), "split.eps"),
        round_timeout_s=_positive(p.get("round_timeout_s", 0.25), "split.round_timeout_s"),
        goals=goals,
    )


def _parse_merge(p: dict) -> MergeSpec:
    _check_table(p, "merge")
    if "at_s" not in p and not p.get("after_goals", False):
        raise ScenarioError("[merge] needs at_s or after_goals = true")
    return MergeSpec(
        at_s=_positive(p["at_s"], "merge.at_s", True) if "at_s" in p else None,
        after_goals=bool(p.get("after_goals", False)),
        goals=_goal_list(p["goals"], "merge.goals") if "goals" in p else (),
    )


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raises ScenarioError (one line) on any problem."""
    p = Path(path)
    if not p.exists() and not p.suffix and (EXAMPLES_DIR / f"{p}.toml").exists():
        p = EXAMPLES_DIR / f"{p}.toml"  # a bare example name, e.g. "paper-4-robots"
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ScenarioError(f"{path}: no such scenario file") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read it ({exc.__class__.__name__})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML ({exc})") from None
    try:
        return parse_scenario(data, str(p))
    except ScenarioError as exc:
        raise ScenarioError(f"{path}: {exc}") from None


def robot_rates(sc: Scenario, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Each robot's control rate (Hz) and phase (fraction of a period in [0, 1)).

    Drawn from ``rng`` in robot order, so a seed fixes every robot's clock.
    """
    lo, hi = sc.rate_hz
    rates = rng.uniform(lo, hi, sc.robots)
    phases = rng.uniform(0.0, 1.0, sc.robots) if sc.phase == "random" else np.zeros(sc.robots)
    if sc.rates is not None:
        rates = np.array(sc.rates, dtype=float)
    if sc.phases is not None:
        phases = np.array(sc.phases, dtype=float)
    return rates, phases


def initial_poses(sc: Scenario, rng: np.random.Generator) -> np.ndarray:
    """Initial axle poses (N, 3) drawn without overlap in the start regions.

    Reference points P are drawn uniformly with pairwise distance >= the start
    spacing, each group in its own region (one group of every robot by default).
    Without [[groups]] the region is scaled by sqrt(N / N_region) about its centre,
    so that the density stays that of the scenario when ``-n`` changes N.  Headings
    are uniform.  Raises ScenarioError if a region is too crowded.  A scenario with
    robots.poses starts from those (the draws are made all the same, so that the rates
    drawn from ``rng`` next do not change).
    """
    spacing = sc.start_spacing_m
    cell = spacing / math.sqrt(2)
    grid: dict[tuple[int, int], int] = {}
    pts = np.zeros((sc.robots, 2))
    for spec in sc.group_specs():
        xmin, ymin, xmax, ymax = spec.start_region
        scale = 1.0 if sc.groups else math.sqrt(sc.robots / sc.region_robots)
        cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
        hx, hy = (xmax - xmin) / 2 * scale, (ymax - ymin) / 2 * scale
        attempts = 0
        limit = 2000 * len(spec.robots)
        for rid in spec.robots:
            while True:
                attempts += 1
                if attempts > limit:
                    raise ScenarioError(
                        f"cannot place {len(spec.robots)} robots {spacing} m apart in the "
                        f"start region {list(spec.start_region)}: make it larger or lower "
                        f"robots.start_spacing_m")
                p = np.array([rng.uniform(cx - hx, cx + hx), rng.uniform(cy - hy, cy + hy)])
                ci, cj = int(math.floor(p[0] / cell)), int(math.floor(p[1] / cell))
                if all(
                    (k := grid.get((ci + di, cj + dj))) is None or math.dist(pts[k], p) >= spacing
                    for di in (-2, -1, 0, 1, 2) for dj in (-2, -1, 0, 1, 2)
                ):
                    grid[(ci, cj)] = rid
                    pts[rid] = p
                    break
    psi = rng.uniform(-math.pi, math.pi, sc.robots)
    if sc.poses is not None:
        return np.array(sc.poses, dtype=float)
    axle = pts - sc.robot.offset_m * np.column_stack((np.cos(psi), np.sin(psi)))
    return np.column_stack((axle, psi))
