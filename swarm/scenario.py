"""Scenario files (TOML): schema, validation and initial conditions.

A scenario is refused with a :class:`ScenarioError` whose message is one line
naming the problem (unknown key, wrong type, impossible value).  The format is
documented in the README ("Scenario files").
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from swarm.abstraction import normalize_goal
from swarm.params import PAPER_GAINS, ControlParams, RobotParams

__all__ = ["ScenarioError", "Scenario", "Goal", "load_scenario", "parse_scenario",
           "initial_poses", "robot_rates", "parse_goal", "EXAMPLES_DIR"]

EXAMPLES_DIR = Path(__file__).resolve().parent.parent / "examples"


class ScenarioError(ValueError):
    """A scenario (file or override) that cannot be run; the message is one line."""


@dataclass(frozen=True, slots=True)
class Goal:
    """One desired abstract state; ``after_s`` switches to it at that time, else
    it becomes active when the previous goal is reached."""

    x: tuple[float, float, float, float, float]
    after_s: float | None = None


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

    @property
    def final_goal(self) -> np.ndarray:
        return np.array(self.goals[-1].x)

    def with_overrides(
        self,
        robots: int | None = None,
        seed: int | None = None,
        goal: tuple[float, ...] | None = None,
        duration_s: float | None = None,
        rate_hz: tuple[float, float] | None = None,
    ) -> Scenario:
        """Apply CLI overrides, validating them like the file's values."""
        sc = self
        if robots is not None:
            if robots < 3:
                raise ScenarioError(f"--robots must be >= 3 (got {robots})")
            sc = replace(sc, robots=int(robots))
        if seed is not None:
            sc = replace(sc, seed=int(seed))
        if goal is not None:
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
    },
    "robots": {
        "count": int, "radius_m": _NUM, "offset_m": _NUM, "safety_margin_m": _NUM,
        "v_max_mps": _NUM, "omega_max_radps": _NUM, "rate_hz": list, "phase": str,
        "start_region": list, "start_spacing_m": _NUM,
    },
    "control": {
        "gains": list, "safety": str, "watchdog_s": _NUM, "max_neighbours": int,
        "recovery_gain": _NUM,
    },
    "observer": {"rate_hz": _NUM, "mode": str, "noise_m": _NUM},
    "goals": {"x": list, "after_s": _NUM},
    "convergence": {"position_m": _NUM, "angle_rad": _NUM, "shape_m2": _NUM, "hold_s": _NUM},
}


def _type_name(t: Any) -> str:
    if t is _NUM:
        return "a number"
    return {str: "a string", int: "an integer", list: "a list", dict: "a table"}[t]


def _check_table(table: dict, section: str) -> None:
    allowed = _SCHEMA[section]
    where = f"[{section}]" if section else "top level"
    for key, value in table.items():
        if key not in allowed:
            raise ScenarioError(
                f"unknown key '{key}' in {where} (allowed: {', '.join(sorted(allowed))})"
            )
        t = allowed[key]
        ok = isinstance(value, t) and not isinstance(value, bool)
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
    """Validate a parsed TOML document and build a Scenario."""
    _check_table(data, "")
    for sec in ("robots", "control", "observer", "convergence"):
        _check_table(data.get(sec, {}), sec)
    rb = data.get("robots", {})
    ct = data.get("control", {})
    ob = data.get("observer", {})
    cv = data.get("convergence", {})

    count = rb.get("count", 20)
    if count < 3:
        raise ScenarioError(f"robots.count must be >= 3 (got {count}): the abstract state needs 3")
    robot = RobotParams(
        radius_m=_positive(rb.get("radius_m", 0.15), "robots.radius_m"),
        offset_m=_positive(rb.get("offset_m", 0.1), "robots.offset_m"),
        safety_margin_m=_positive(rb.get("safety_margin_m", 0.1), "robots.safety_margin_m", True),
        v_max_mps=_positive(rb.get("v_max_mps", 0.3), "robots.v_max_mps"),
        omega_max_radps=_positive(rb.get("omega_max_radps", 1.0), "robots.omega_max_radps"),
    )
    gains = _numbers(ct.get("gains", list(PAPER_GAINS)), 5, "control.gains")
    if any(g <= 0 for g in gains):
        raise ScenarioError(f"control.gains must all be > 0 (got {list(gains)})")
    safety = ct.get("safety", "reciprocal")
    if safety not in ("reciprocal", "paper"):
        raise ScenarioError(f"control.safety must be 'reciprocal' or 'paper' (got {safety!r})")
    max_nb = ct.get("max_neighbours", 16)
    if max_nb < 1:
        raise ScenarioError(f"control.max_neighbours must be >= 1 (got {max_nb})")
    control = ControlParams(
        gains=gains,
        safety=safety,
        watchdog_s=_positive(ct.get("watchdog_s", 0.5), "control.watchdog_s"),
        max_neighbours=max_nb,
        recovery_gain=_positive(ct.get("recovery_gain", 1.0), "control.recovery_gain", True),
    )
    phase = rb.get("phase", "random")
    if phase not in ("random", "aligned"):
        raise ScenarioError(f"robots.phase must be 'random' or 'aligned' (got {phase!r})")
    region = _numbers(rb.get("start_region", [-2.0, -2.0, 2.0, 2.0]), 4, "robots.start_region")
    if not (region[0] < region[2] and region[1] < region[3]):
        raise ScenarioError(f"robots.start_region must be [xmin, ymin, xmax, ymax] (got {region})")
    mode = ob.get("mode", "published")
    if mode not in ("published", "ideal"):
        raise ScenarioError(f"observer.mode must be 'published' or 'ideal' (got {mode!r})")

    goals_raw = data.get("goals")
    if not goals_raw:
        raise ScenarioError("the scenario needs at least one [[goals]] entry with x = [5 numbers]")
    goals = []
    for k, g in enumerate(goals_raw):
        if not isinstance(g, dict):
            raise ScenarioError(f"goals[{k}] must be a table with x = [5 numbers]")
        _check_table(g, "goals")
        if "x" not in g:
            raise ScenarioError(f"goals[{k}] needs x = [mu1, mu2, theta, s1, s2]")
        after = g.get("after_s")
        if after is not None:
            after = _positive(after, f"goals[{k}].after_s", True)
        goals.append(Goal(_check_goal(g["x"], f"goals[{k}].x"), after))

    spacing = rb.get("start_spacing_m", robot.epsilon)
    return Scenario(
        name=data.get("name", Path(source).stem),
        description=data.get("description", ""),
        seed=data.get("seed", 0),
        duration_s=_positive(data.get("duration_s", 60.0), "duration_s"),
        robots=count,
        robot=robot,
        control=control,
        rate_hz=_check_rate(rb.get("rate_hz", [8.0, 15.0]), "robots.rate_hz"),
        phase=phase,
        start_region=region,
        region_robots=count,
        start_spacing_m=_positive(spacing, "robots.start_spacing_m"),
        observer_rate_hz=_positive(ob.get("rate_hz", 20.0), "observer.rate_hz"),
        observer_mode=mode,
        observer_noise_m=_positive(ob.get("noise_m", 0.0), "observer.noise_m", True),
        goals=tuple(goals),
        tolerance=(
            _positive(cv.get("position_m", 0.05), "convergence.position_m"),
            _positive(cv.get("angle_rad", 0.05), "convergence.angle_rad"),
            _positive(cv.get("shape_m2", 0.05), "convergence.shape_m2"),
        ),
        hold_s=_positive(cv.get("hold_s", 1.0), "convergence.hold_s", True),
        dt_s=_positive(data.get("dt_s", 0.001), "dt_s"),
        source=source,
        raw=data,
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
    return rates, phases


def initial_poses(sc: Scenario, rng: np.random.Generator) -> np.ndarray:
    """Initial axle poses (N, 3) drawn without overlap in the start region.

    Reference points P are drawn uniformly with pairwise distance >= the start
    spacing; the region is scaled by sqrt(N / N_region) about its centre so that
    the density stays that of the scenario when ``-n`` changes N.  Headings are
    uniform.  Raises ScenarioError if the region is too crowded.
    """
    xmin, ymin, xmax, ymax = sc.start_region
    scale = math.sqrt(sc.robots / sc.region_robots)
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    hx, hy = (xmax - xmin) / 2 * scale, (ymax - ymin) / 2 * scale
    spacing = sc.start_spacing_m
    cell = spacing / math.sqrt(2)
    grid: dict[tuple[int, int], int] = {}
    pts = np.zeros((sc.robots, 2))
    placed = 0
    attempts = 0
    limit = 2000 * sc.robots
    while placed < sc.robots:
        attempts += 1
        if attempts > limit:
            raise ScenarioError(
                f"cannot place {sc.robots} robots {spacing} m apart in the start region "
                f"{list(sc.start_region)}: make it larger or lower robots.start_spacing_m"
            )
        p = np.array([rng.uniform(cx - hx, cx + hx), rng.uniform(cy - hy, cy + hy)])
        ci, cj = int(math.floor(p[0] / cell)), int(math.floor(p[1] / cell))
        ok = True
        for di in (-2, -1, 0, 1, 2):
            for dj in (-2, -1, 0, 1, 2):
                k = grid.get((ci + di, cj + dj))
                if k is not None and math.dist(pts[k], p) < spacing:
                    ok = False
                    break
            if not ok:
                break
        if ok:
            grid[(ci, cj)] = placed
            pts[placed] = p
            placed += 1
    psi = rng.uniform(-math.pi, math.pi, sc.robots)
    axle = pts - sc.robot.offset_m * np.column_stack((np.cos(psi), np.sin(psi)))
    return np.column_stack((axle, psi))
