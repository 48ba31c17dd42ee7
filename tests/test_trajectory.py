"""Time-parameterised trajectories (docs/math.md section 12): the spline, the speed
bound, min-time timing, the timing of plans, and tracking with feed-forward."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import PchipInterpolator

from swarm.core.abstraction import abstract_error, body_coordinates
from swarm.core.control import commanded_zeta, min_energy_velocity_body
from swarm.core.trajectory import (
    Trajectory,
    min_time_knots,
    reach_sigmas,
    robot_speed_bound,
    unwrap_knots,
)
from swarm.mission.groups import Mission, planned_goals
from swarm.mission.planning import admissible_states
from swarm.mission.scenario import ScenarioError, load_scenario, parse_scenario
from swarm.mission.timing import plan_timing, timed_knots, trajectory_maker
from swarm.sim.twin import run_twin
from swarm.wire import decode, encode, trajectory_msg

KNOTS = np.array([[0.0, 0.0, 0.0, 1.0, 0.5],
                  [1.0, 0.5, 0.4, 1.5, 0.5],
                  [2.0, 0.5, 1.4, 2.0, 0.7],
                  [2.5, 1.5, 1.5, 1.2, 0.7],
                  [4.0, 2.0, 1.2, 1.0, 0.9]])
TIMES = np.array([0.0, 2.0, 5.0, 6.0, 10.0])


def test_the_spline_is_scipys_pchip_through_the_knots():
    traj = Trajectory.through(TIMES, KNOTS)
    ref = PchipInterpolator(TIMES, KNOTS, axis=0)
    for t in np.linspace(0.01, 9.99, 157):
        x, xdot = traj.at(float(t))
        np.testing.assert_allclose(x, ref(t), atol=1e-12)
        np.testing.assert_allclose(xdot, ref(t, 1), atol=1e-12)


def test_the_spline_is_c1_and_holds_its_ends():
    traj = Trajectory.through(TIMES, KNOTS)
    for tk, xk in zip(TIMES[1:-1], KNOTS[1:-1], strict=True):
        (a, da), (b, db) = traj.at(tk - 1e-9), traj.at(tk + 1e-9)
        np.testing.assert_allclose(a, xk, atol=1e-6)
        np.testing.assert_allclose(b, xk, atol=1e-6)
        np.testing.assert_allclose(da, db, atol=1e-6)
    for t, k in ((-3.0, 0), (0.0, 0), (10.0, -1), (99.0, -1)):
        x, xdot = traj.at(t)
        np.testing.assert_array_equal(x, KNOTS[k])
        assert not xdot.any()


def test_rest_ends_start_and_stop_at_rest_between_the_same_knots():
    traj = Trajectory.through(TIMES, KNOTS, rest_ends=True)
    assert not traj.at(1e-9)[1].any() or np.abs(traj.at(1e-9)[1]).max() < 1e-6
    assert np.abs(traj.at(10.0 - 1e-9)[1]).max() < 1e-6
    np.testing.assert_allclose(traj.at(5.0)[0], KNOTS[2], atol=1e-12)


def test_monotone_knots_are_never_overshot():
    t = np.array([0.0, 1.0, 1.5, 4.0])
    x = np.zeros((4, 5)) + [0, 0, 0, 1, 0.5]
    x[:, 0] = [0.0, 2.0, 2.0, 3.0]  # a flat run: a cubic through it must not overshoot
    traj = Trajectory.through(t, x)
    mu1 = [traj.at(v)[0][0] for v in np.linspace(0, 4, 400)]
    assert min(mu1) >= -1e-12 and max(mu1) <= 3.0 + 1e-12
    assert all(abs(traj.at(v)[0][0] - 2.0) < 1e-12 for v in np.linspace(1.0, 1.5, 20))


def test_theta_is_unwrapped_mod_pi_along_the_knots():
    x = np.array([[0, 0, 1.4, 2.0, 1.0], [1, 0, -1.5, 2.0, 1.0], [2, 0, -1.2, 2.0, 1.0]],
                 dtype=float)
    u = unwrap_knots(x)
    np.testing.assert_allclose(u[:, 2], [1.4, -1.5 + math.pi, -1.2 + math.pi])
    traj = Trajectory.through([0, 1, 2], x)
    thetas = [traj.at(v)[0][2] for v in np.linspace(0, 2, 50)]
    assert np.all(np.diff(thetas) >= -1e-12)  # turns one way, no jump of pi


def test_bad_knots_are_refused():
    with pytest.raises(ValueError, match="increase"):
        Trajectory.through([0.0, 1.0, 1.0], KNOTS[:3])
    with pytest.raises(ValueError, match="K >= 2"):
        Trajectory.through([0.0], KNOTS[:1])
    with pytest.raises(ValueError, match="finite"):
        Trajectory.through([0.0, math.nan], KNOTS[:2])


def test_the_message_carries_the_same_trajectory():
    traj = Trajectory.through(TIMES, KNOTS, rest_ends=True)
    m = decode(encode(trajectory_msg(0, 1, 5, 3, traj.t, traj.x, traj.m,
                                     [1, 1, 0.8, 0.8, 0.8])), "trajectory")
    back = Trajectory.of_message(m)
    for t in np.linspace(-1, 11, 50):
        for a, b in zip(back.at(float(t)), traj.at(float(t)), strict=True):
            np.testing.assert_array_equal(a, b)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_the_speed_bound_covers_every_robot_within_far_sigmas(seed):
    """The min-energy law's velocity of any robot inside the far_sigmas ellipse is at most
    robot_speed_bound (docs/math.md section 12)."""
    rng = np.random.default_rng(seed)
    s2 = rng.uniform(0.1, 2.0)
    x = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-1.5, 1.5), s2 * rng.uniform(1, 4), s2])
    xdot = rng.normal(0, 0.3, 5)
    far = rng.uniform(1.0, 2.5)
    # robots in the ellipse of semi-axes far sqrt(s1), far sqrt(s2), its edge included
    a = rng.uniform(0, 2 * math.pi, 200)
    r = np.sqrt(rng.uniform(0, 1, 200))
    r[:20] = 1.0
    p = np.column_stack((far * math.sqrt(x[3]) * r * np.cos(a),
                         far * math.sqrt(x[4]) * r * np.sin(a)))
    zeta = commanded_zeta(x, x, np.zeros((5, 5)), xdot)  # Gamma^T xdot
    speeds = np.hypot(*min_energy_velocity_body(p, x, zeta).T)
    bound = robot_speed_bound(x, xdot, 20, far)
    assert speeds.max() <= bound + 1e-9
    assert speeds.max() >= 0.5 * bound  # and not loose by much more than its triangle


def test_reach_is_the_farthest_robot_in_standard_deviations():
    x = np.array([0.0, 0.0, 0.3, 2.0, 0.5])
    c, s = math.cos(0.3), math.sin(0.3)
    q = np.array([[c * 2 * math.sqrt(2.0), s * 2 * math.sqrt(2.0)], [0.1, 0.0]])
    assert reach_sigmas(body_coordinates(q, x), x) == pytest.approx(2.0)


def _worst_ratio(t, knots, v_max, w_max, far, n=20):
    traj = Trajectory.through(t, knots, rest_ends=True)
    worst = 0.0
    for v in np.linspace(0, t[-1], 4000):
        xd, xv = traj.at(float(v))
        worst = max(worst, robot_speed_bound(xd, xv, n, far) / v_max, abs(xv[2]) / w_max)
    return worst


def test_min_time_knots_keep_the_farthest_robot_within_the_margin_and_use_it():
    knots = unwrap_knots(KNOTS)
    t = min_time_knots(knots, 20, 0.3, 1.0, margin=0.9, far_sigmas=2.0)
    worst = _worst_ratio(t, knots, 0.3, 1.0, 2.0)
    assert worst <= 0.9 * 1.01  # within the margin (between the samples, 1 %)
    assert worst >= 0.85  # as fast as it may be: the limit is reached somewhere
    slower = min_time_knots(knots, 20, 0.3, 1.0, margin=0.45, far_sigmas=2.0)
    assert slower[-1] > 1.8 * t[-1]


def test_timed_knots_avoid_the_obstacles_of_a_plan():
    sc = load_scenario("plan-obstacles")
    x0 = np.array(sc.plan.start) if sc.plan.start is not None else np.array(
        [2.0, 15.0, 1.4, 0.6, 0.4])
    goals, res = planned_goals(sc, x0)
    traj, lead = trajectory_maker(sc, sc.robots)(x0, goals, None, 1.5)
    assert lead == 0.0
    np.testing.assert_allclose(traj.x[0], unwrap_knots(np.array([x0, x0]))[0], atol=1e-9)
    assert abstract_error(traj.at(traj.end)[0], np.array(goals[-1].x)) == pytest.approx(
        np.zeros(5), abs=1e-9)
    xs = np.array([traj.at(float(v))[0] for v in np.arange(0, traj.end, 0.1)])
    p = sc.plan
    bounds = None if p.bounds is None else (p.bounds[0], p.bounds[2], p.bounds[1], p.bounds[3])
    assert np.all(admissible_states(xs, list(sc.obstacles), p.k_sigma, sc.robot.rho, bounds))


def test_plan_timing_reports_the_duration_against_the_centroid_limit():
    sc = load_scenario("plan-obstacles")
    x0 = np.array([2.0, 15.0, 1.4, 0.6, 0.4])
    goals, _ = planned_goals(sc, x0)
    out = plan_timing(sc, x0, goals, 1.5)
    assert out["timing"] == "min-time"
    assert out["duration_s"] == pytest.approx(out["knots"][-1]["t"], abs=1e-3)
    assert out["limit_s"] == pytest.approx(out["path_m"] / sc.robot.v_max_mps, abs=1e-2)
    assert 1.0 < out["ratio"] < 1.6
    # every chord at the robots' pace: more than the centroid alone, less than the spline
    assert out["limit_s"] < out["chords_s"] <= out["duration_s"]
    way = plan_timing(dataclasses.replace(sc, plan_timing="waypoints"), x0, goals, 1.5)
    assert "duration_s" not in way and way["limit_s"] == out["limit_s"]


def test_a_straight_run_without_obstacles_is_one_chord():
    plan = timed_knots(np.array([0, 0, 0, 1, 0.5]), [np.array([3, 0, 0, 1, 0.5])], 20,
                       0.3, 1.0, margin=1.0, far_sigmas=2.0)
    # pure translation: the time is the distance at v_max, plus starting and stopping
    assert 10.0 < plan.duration_s < 10.0 * 1.6


def test_given_times_start_with_a_lead_in_and_keep_the_spacing():
    sc = load_scenario("trajectory-circle")
    kn = sc.trajectory.knots
    make = trajectory_maker(sc, sc.robots)
    start = np.array([0.5, -0.5, 1.2, 1.2, 1.1])
    traj, lead = make(start, tuple(_goal(x) for _, x in kn), tuple(t for t, _ in kn), 1.4)
    assert lead > 0.0
    np.testing.assert_allclose(traj.at(0.0)[0][:2], start[:2], atol=1e-9)
    for t, x in kn:
        got = traj.at(lead + t)[0]
        assert abstract_error(np.array(x), got) == pytest.approx(np.zeros(5), abs=1e-9)


def _goal(x):
    from swarm.mission.scenario import Goal

    return Goal(tuple(x))


def test_the_circle_example_asks_about_017_mps_of_its_farthest_robot():
    sc = load_scenario("trajectory-circle")
    t = [k[0] for k in sc.trajectory.knots]
    traj = Trajectory.through(t, np.array([k[1] for k in sc.trajectory.knots]))
    peak = max(robot_speed_bound(*traj.at(float(v)), sc.robots, 2.0)
               for v in np.linspace(1, t[-1] - 1, 600))
    assert 0.15 < peak < 0.2 < sc.robot.v_max_mps


@pytest.mark.parametrize("mutate,needle", [
    (lambda d: d["trajectory"].update(knots=[{"t": 0, "x": [0, 0, 0, 1, 1]}]), "at least 2"),
    (lambda d: d["trajectory"]["knots"][1].update(t=0.0), "must increase"),
    (lambda d: d["trajectory"]["knots"][1].pop("t"), "give no t"),
    (lambda d: d["trajectory"].update(timing="given") or d["trajectory"]["knots"][1].pop("t"),
     "every knot needs t"),
    (lambda d: d["trajectory"].update(margin=1.5), "margin must be in"),
    (lambda d: d["trajectory"].update(timing="fast"), "timing must be"),
    (lambda d: d.update(goals=[{"x": [0, 0, 0, 1, 1]}]), "leave out"),
    (lambda d: d["trajectory"]["knots"][0].update(x=[0, 0, 0, 0, 1]), "must be > 0"),
])
def test_bad_trajectory_tables_are_refused_in_one_line(mutate, needle):
    import copy

    raw = copy.deepcopy(load_scenario("trajectory-circle").raw)
    mutate(raw)
    with pytest.raises(ScenarioError, match=needle) as exc:
        parse_scenario(raw, "t.toml")
    assert "\n" not in str(exc.value)


def test_knots_without_times_are_timed_min_time():
    import copy

    raw = copy.deepcopy(load_scenario("trajectory-circle").raw)
    raw["trajectory"] = {"knots": [{"x": k["x"]} for k in raw["trajectory"]["knots"][:6]]}
    sc = parse_scenario(raw, "t.toml")
    assert sc.trajectory.timing == "min-time"
    m = Mission(sc)
    ref = m.groups[0].timed
    assert ref is not None and not ref.ready
    m.update(0.0, {0: np.array([0.0, 0.0, 0.0, 1.5, 1.0])}, {0: 1.5})
    assert ref.ready and ref.lead_s == 0.0 and ref.traj.end > 0


# --- tracking, in the twin --------------------------------------------------------------

@pytest.fixture(scope="module")
def circle_runs():
    sc = load_scenario("trajectory-circle").with_overrides(duration_s=40.0)
    with_ff = run_twin(sc, stop_when_converged=False).summary
    return with_ff


def test_the_twin_tracks_the_circle_closely_and_safely(circle_runs):
    s = circle_runs
    err = s["tracking_error"]
    assert set(err) == {"mu1", "mu2", "theta", "s1", "s2"}
    for k in ("mu1", "mu2", "theta", "s1", "s2"):
        assert err[k]["p95"] <= 0.05, (k, err[k])
        assert err[k]["median"] <= err[k]["p95"] <= err[k]["max"]
    assert s["collisions_true"] == 0
    assert not s["converged"]  # 40 s of a 150 s trajectory: not at its end yet


def test_without_feed_forward_the_group_lags_behind(monkeypatch, circle_runs):
    """The same run with xdot_d dropped from the law (feedback on x_d(t) alone): the error
    is many times larger; feed-forward is what keeps the group on its reference."""
    import swarm.core.tick as tick

    real = tick._nominal

    def no_ff(*args):  # (..., stress, goal_rate): the last one dropped
        assert len(args) == 11
        return real(*args[:10])

    monkeypatch.setattr(tick, "_nominal", no_ff)
    sc = load_scenario("trajectory-circle").with_overrides(duration_s=40.0)
    lag = run_twin(sc, stop_when_converged=False).summary["tracking_error"]
    ours = circle_runs["tracking_error"]
    assert lag["mu1"]["p95"] > 3 * ours["mu1"]["p95"]
    assert lag["theta"]["p95"] > 3 * ours["theta"]["p95"]


def _consensus_circle(moving_frame: bool) -> dict:
    sc = load_scenario("trajectory-circle").with_overrides(duration_s=40.0,
                                                           estimator="consensus")
    sc = dataclasses.replace(sc, estimator_params=dataclasses.replace(
        sc.estimator_params, moving_frame=moving_frame))
    return run_twin(sc, stop_when_converged=False).summary


def test_in_consensus_mode_the_moving_frame_keeps_the_group_on_its_reference():
    """Each robot estimates its group's state in the frame of x_d(t) (docs/consensus.md
    section 8): the same run in the plane's own frame tracks the circle several times
    worse in every component (its first 40 s; the medians: the p95 of so short a run is
    the transient after the lead-in, the same in both)."""
    ours = _consensus_circle(True)
    plane = _consensus_circle(False)
    assert ours["collisions_true"] == 0 and plane["collisions_true"] == 0
    o, p = ours["tracking_error"], plane["tracking_error"]
    for k in ("mu1", "mu2", "theta", "s1", "s2"):
        assert o[k]["median"] <= 0.005, (k, o[k])
        assert o[k]["median"] < 0.5 * p[k]["median"], (k, o[k], p[k])
