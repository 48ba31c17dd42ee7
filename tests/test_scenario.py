"""Scenario files: schema, refusals in one line, initial conditions (swarm/mission/scenario.py)."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from swarm.core.drive import reference_point
from swarm.mission.scenario import (
    EXAMPLES_DIR,
    ScenarioError,
    initial_poses,
    load_scenario,
    parse_goal,
    parse_rate,
    parse_scenario,
    robot_rates,
)

PAPER4 = EXAMPLES_DIR / "paper-4-robots.toml"
PAPER20 = EXAMPLES_DIR / "paper-20-robots.toml"


def _doc(path=PAPER4) -> dict:
    return tomllib.loads(path.read_text())


def test_examples_load_with_the_paper_parameters():
    for path, n, goal in ((PAPER4, 4, (2.0, 2.0, 0.5, 0.2, 0.1)),
                          (PAPER20, 20, (3.0, 3.0, 0.5, 1.5, 1.0))):
        sc = load_scenario(path)
        assert sc.robots == n and sc.region_robots == n
        assert sc.goals[-1].x == pytest.approx(goal)
        assert sc.robot.rho == pytest.approx(0.25) and sc.robot.epsilon == pytest.approx(0.6)
        assert sc.control.gains == (1.0, 1.0, 0.8, 0.8, 0.8)
        assert sc.rate_hz == (8.0, 15.0)
        assert sc.name == path.stem
        assert np.allclose(np.diag(sc.control.gain_matrix()), sc.control.gains)


def test_example_by_bare_name():
    assert load_scenario("paper-4-robots") == load_scenario(PAPER4)


def test_goal_with_s1_below_s2_is_normalised():
    d = _doc()
    d["goals"] = [{"x": [0.0, 0.0, 0.2, 0.1, 0.3]}]
    x = parse_scenario(d).goals[0].x
    assert x[3] == 0.3 and x[4] == 0.1
    assert x[2] == pytest.approx(0.2 + math.pi / 2 - math.pi)


def _refused_text(tmp_path, text: str) -> str:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    msg = str(exc.value)
    assert "\n" not in msg and msg
    return msg


_GOOD = PAPER4.read_text()


def _set(section: str, key: str, value: str) -> str:
    """The 4-robot example with one assignment added or replaced in a section ("" is the
    top level)."""
    out, inside, done = [], section == "", False
    for line in _GOOD.splitlines():
        if line.startswith("["):
            if inside and not done:
                out.append(f"{key} = {value}")
                done = True
            inside = line.strip() in (f"[{section}]", f"[[{section}]]")
        elif inside and line.split("=")[0].strip() == key:
            line, done = f"{key} = {value}", True
        out.append(line)
    if inside and not done:
        out.append(f"{key} = {value}")
    return "\n".join(out) + "\n"


@pytest.mark.parametrize("section,key,value,needle", [
    ("", "colour", '"red"', "colour"),  # unknown key at top level
    ("robots", "speed", "1.0", "speed"),  # unknown key in a table
    ("goals", "weight", "1.0", "weight"),  # unknown key in a goal
    ("robots", "count", '"four"', "count"),  # wrong type
    ("robots", "count", "4.0", "count"),
    ("robots", "count", "true", "count"),
    ("", "seed", "1.5", "seed"),
    ("robots", "rate_hz", "10", "rate_hz"),
    ("", "duration_s", '"long"', "duration_s"),
    ("robots", "count", "2", "count"),  # fewer than 3 robots
    ("robots", "radius_m", "-0.1", "radius_m"),  # negative radius
    ("robots", "offset_m", "0", "offset_m"),
    ("goals", "x", "[2.0, 2.0, 0.5, 0.2, 0.0]", "s1, s2"),  # shape variable <= 0
    ("goals", "x", "[2.0, 2.0, 0.5, -0.2, 0.1]", "s1, s2"),
    ("goals", "x", "[2.0, 2.0, 0.5, 0.2]", "goals[0].x"),
    ("goals", "x", '[2.0, 2.0, 0.5, 0.2, "a"]', "goals[0].x"),
    ("robots", "rate_hz", "[15.0, 8.0]", "rate_hz"),  # rate LO > HI
    ("robots", "rate_hz", "[0.0, 8.0]", "rate_hz"),
    ("robots", "rate_hz", "[8.0, 5000.0]", "rate_hz"),
    ("robots", "phase", '"sync"', "phase"),
    ("robots", "start_region", "[1.0, 1.0, -1.0, -1.0]", "start_region"),
    ("control", "gains", "[1.0, 1.0, 0.8, 0.8]", "gains"),
    ("control", "gains", "[1.0, 1.0, 0.8, 0.8, 0.0]", "gains"),
    ("control", "safety", '"none"', "safety"),
    ("control", "max_neighbours", "0", "max_neighbours"),
    ("control", "stuck_progress", "1.5", "stuck_progress"),
    ("control", "stuck_progress", "-0.1", "stuck_progress"),
    ("convergence", "stall_fraction", "1.0", "stall_fraction"),
    ("observer", "mode", '"psychic"', "mode"),
    ("observer", "rate_hz", "-20.0", "rate_hz"),
    ("", "dt_s", "0.0", "dt_s"),
    ("", "duration_s", "nan", "duration_s"),
    ("", "duration_s", "inf", "duration_s"),
])
def test_bad_values_are_refused_in_one_line(tmp_path, section, key, value, needle):
    msg = _refused_text(tmp_path, _set(section, key, value))
    assert needle in msg
    assert "bad.toml" in msg  # the message names the file


def test_bad_structure_is_refused_in_one_line(tmp_path):
    assert "TOML" in _refused_text(tmp_path, "name = \n[robots\ncount = 4\n")  # invalid TOML
    assert "unknown key 'goal'" in _refused_text(tmp_path, _GOOD.replace("[[goals]]",
                                                                         "[[goal]]"))
    no_goals = "\n".join(line for line in _GOOD.splitlines()
                         if not line.startswith(("[[goals]]", "x =")))
    assert "goals" in _refused_text(tmp_path, no_goals)
    assert "robots" in _refused_text(tmp_path, "robots = 5\n" + no_goals.replace("[robots]",
                                                                                 "[other]"))
    assert "needs x" in _refused_text(tmp_path, _GOOD.replace("x = [2.0", "after_s = 1.0\n#"))
    assert "goals[0]" in _refused_text(tmp_path, "goals = [1, 2]\n" + no_goals)


def test_missing_or_unreadable_file_is_refused_in_one_line(tmp_path):
    for path in (tmp_path / "nope.toml", tmp_path):
        with pytest.raises(ScenarioError) as exc:
            load_scenario(path)
        assert "\n" not in str(exc.value)
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(b"name = \"caf\xe9\"\n")
    with pytest.raises(ScenarioError) as exc:
        load_scenario(bad)
    assert "\n" not in str(exc.value)


# --- initial conditions ----------------------------------------------------------------

def _check_start(sc, poses):
    n = sc.robots
    assert poses.shape == (n, 3)
    p = reference_point(poses, sc.robot.offset_m)
    d = np.hypot(*(p[:, None, :] - p[None, :, :]).transpose(2, 0, 1))
    d[np.diag_indices(n)] = np.inf
    assert d.min() >= sc.start_spacing_m
    xmin, ymin, xmax, ymax = sc.start_region
    scale = math.sqrt(n / sc.region_robots)
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    hx, hy = (xmax - xmin) / 2 * scale, (ymax - ymin) / 2 * scale
    assert np.all(np.abs(p[:, 0] - cx) <= hx) and np.all(np.abs(p[:, 1] - cy) <= hy)
    assert np.all(np.abs(poses[:, 2]) <= math.pi)
    return p


@pytest.mark.parametrize("robots", [None, 3, 20, 80, 300])
def test_initial_poses_respect_spacing_and_region(robots):
    sc = load_scenario(PAPER20).with_overrides(robots=robots)
    p = _check_start(sc, initial_poses(sc, np.random.default_rng(0)))
    if robots == 300:  # the region grew by sqrt(300/20): points reach beyond the file's box
        assert np.abs(p).max() > 2.0


def test_initial_poses_are_deterministic_for_a_seed():
    sc = load_scenario(PAPER4)
    a = initial_poses(sc, np.random.default_rng(5))
    b = initial_poses(sc, np.random.default_rng(5))
    c = initial_poses(sc, np.random.default_rng(6))
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_crowded_region_is_refused_in_one_line():
    d = _doc()
    d["robots"]["start_spacing_m"] = 5.0
    sc = parse_scenario(d)
    with pytest.raises(ScenarioError) as exc:
        initial_poses(sc, np.random.default_rng(0))
    assert "\n" not in str(exc.value)


def test_robot_rates():
    sc = load_scenario(PAPER20)
    rates, phases = robot_rates(sc, np.random.default_rng(1))
    assert np.all((rates >= 8.0) & (rates <= 15.0)) and rates.min() < rates.max()
    assert np.all((phases >= 0.0) & (phases < 1.0)) and phases.max() > 0
    rates2, phases2 = robot_rates(sc, np.random.default_rng(1))
    assert np.array_equal(rates, rates2) and np.array_equal(phases, phases2)
    d = _doc(PAPER20)
    d["robots"]["rate_hz"] = [10.0, 10.0]
    d["robots"]["phase"] = "aligned"
    rates, phases = robot_rates(parse_scenario(d), np.random.default_rng(1))
    assert np.all(rates == 10.0) and np.all(phases == 0.0)


# --- overrides ---------------------------------------------------------------------------

def test_with_overrides_applies_and_keeps_the_original():
    sc = load_scenario(PAPER20)
    sc2 = sc.with_overrides(robots=7, seed=9, goal=(1.0, 2.0, 0.1, 0.5, 2.0), duration_s=3.5,
                            rate_hz=(5.0, 6.0))
    assert (sc2.robots, sc2.seed, sc2.duration_s, sc2.rate_hz) == (7, 9, 3.5, (5.0, 6.0))
    assert sc2.region_robots == 20  # the region scales from the file's robot count
    x = sc2.final_goal
    assert x[3] == 2.0 and x[4] == 0.5  # normalised
    assert len(sc2.goals) == 1
    assert (sc.robots, sc.seed, sc.duration_s) == (20, 1, 90.0)
    assert sc.with_overrides() == sc


@pytest.mark.parametrize("kwargs", [
    {"robots": 2}, {"robots": -5}, {"duration_s": 0.0}, {"duration_s": -1.0},
    {"duration_s": math.nan}, {"duration_s": math.inf}, {"rate_hz": (5.0, 1.0)},
    {"rate_hz": (0.0, 1.0)}, {"goal": (0.0, 0.0, 0.0, 1.0, 0.0)}, {"goal": (0.0, 0.0, 0.0)},
    {"goal": (0.0, 0.0, 0.0, 1.0, math.nan)},
])
def test_bad_overrides_are_refused_in_one_line(kwargs):
    with pytest.raises(ScenarioError) as exc:
        load_scenario(PAPER4).with_overrides(**kwargs)
    assert "\n" not in str(exc.value)


def test_parse_goal_and_rate():
    assert parse_goal("1,2,0.5,1.5,1") == (1.0, 2.0, 0.5, 1.5, 1.0)
    assert parse_rate("8:15") == (8.0, 15.0)
    assert parse_rate("10") == (10.0, 10.0)
    for bad in ("1,2,3,4", "1,2,3,4,0", "a,b,c,d,e", "1,2,3,4,5,6"):
        with pytest.raises(ScenarioError):
            parse_goal(bad)
    for bad in ("15:8", "x:y", "0", "1:2:3"):
        with pytest.raises(ScenarioError):
            parse_rate(bad)
