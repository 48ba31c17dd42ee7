"""The consensus estimator alone (swarm/core/consensus.py, docs/consensus.md): the map from
moments to the abstract state, the gains' stability test, the membership flood, and the
PI+FF estimator against the true moments of a moving swarm, with asynchronous ticks,
delays and a limited radio range."""

from __future__ import annotations

import heapq
import math

import numpy as np
import pytest

from swarm.core.abstraction import abstract_error, abstract_state
from swarm.core.consensus import (
    EstimatorParams,
    MembershipFlood,
    abstract_of_moments,
    extrapolated,
    frame_of,
    into_frame,
    metropolis,
    out_of_frame,
    phi,
    stable_gains,
)
from swarm.core.trajectory import Trajectory
from swarm.nodes.estimate import GroupEstimate


def _moments(q: np.ndarray) -> np.ndarray:
    x, y = q[:, 0], q[:, 1]
    return np.array([x.mean(), y.mean(), (x * x).mean(), (x * y).mean(), (y * y).mean()])


def test_moments_give_the_abstract_state(spread_configuration):
    rng = np.random.default_rng(3)
    for _ in range(200):
        n = int(rng.integers(3, 40))
        q = spread_configuration(rng, n, 3.0) + rng.uniform(-8, 8, 2)
        got = abstract_of_moments(_moments(q), n)
        want = abstract_state(q)
        assert got is not None
        assert np.allclose(got[[0, 1, 3, 4]], want[[0, 1, 3, 4]], rtol=1e-9, atol=1e-9)
        assert abs(abstract_error(want, got)[2]) < 1e-8


def test_unusable_moments():
    q = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])  # collinear: s2 = 0
    assert abstract_of_moments(_moments(q), 3) is None
    assert abstract_of_moments(_moments(q[:2]), 2) is None
    z = _moments(np.array([[0.0, 0.0], [1.0, 0.2], [0.3, 1.0]]))
    assert abstract_of_moments(z, 3) is not None
    assert abstract_of_moments(z, 3, s_min=10.0) is None


def test_extrapolation_is_exact_for_constant_velocity():
    q, u, age = np.array([1.0, -2.0]), np.array([0.3, 0.1]), 0.25
    z = np.array(phi(*q)) + 0.1  # any estimate: only the difference of phi is added
    got = np.array(extrapolated(z, q, u, age))
    want = z + np.array(phi(*(q + u * age))) - np.array(phi(*q))
    assert np.allclose(got, want)


def test_stability_test():
    assert stable_gains(11.0, 6.5, 0.2, 1 / 8)
    assert not stable_gains(8.0, 8.0, 0.5, 1 / 8)  # breaks the first condition above 1.06
    assert not stable_gains(11.0, 6.5, 0.2, 0.15)  # why late steps are clipped to 1/8 s
    # the test agrees with the spectral radius of the synchronous step
    for lam in (0.1, 1.0, 1.9):
        for dt in (0.05, 0.125):
            a = np.array([[1 - dt * (0.2 + 11 * lam), dt * 6.5 * lam], [-dt * 6.5 * lam, 1]])
            assert max(abs(np.linalg.eigvals(a))) < 1.0


def test_membership_flood_counts_and_forgets():
    """A path 0-1-2-3-4 with relays; robot 4 dies at 1 s.  The others forget it at
    different times, and keep relaying what they hold: it must not come back."""
    floods = {i: MembershipFlood(i) for i in range(5)}
    line = [(0, 1), (1, 2), (2, 3), (3, 4)]  # a path: 0 hears only 1, and so on
    counts = []
    for step in range(1, 100):
        t = step * 0.1
        alive = range(5) if t < 1.0 else range(4)  # robot 4 dies at 1 s
        for i in alive:
            floods[i].beat(step, t)
        tables = {i: floods[i].pairs() for i in alive}  # what each published last
        for a, b in line:
            if a in alive and b in alive:
                floods[a].merge(tables[b], t)
                floods[b].merge(tables[a], t)
        counts.append([floods[i].count(t, 1.5) for i in alive])
    assert counts[8] == [5] * 5  # relayed along the path within a few steps
    assert all(c == [4] * 4 for c in counts[40:])  # forgotten, and for good
    assert all(4 not in dict(floods[i].pairs()) for i in range(4))


def test_metropolis_weights_are_symmetric():
    assert metropolis(3, 5) == metropolis(5, 3) == pytest.approx(1 / 6)


# --- the estimator on a moving swarm ---------------------------------------------------

def _simulate(params: EstimatorParams, radius: float, motion, t_end: float, seed: int = 1,
              kill: tuple[set[int], float] | None = None, frame=None):
    """20 robots tick at 8-15 Hz with random phases; each runs the robot node's own
    estimator (:class:`GroupEstimate`: its inbox, staleness, Metropolis weights, flood
    count) and sends its state with its estimator tail to the robots within ``radius``,
    each copy delayed U(0, 50 ms).  Returns (times, per-robot abstract estimates, true
    abstract states)."""
    rng = np.random.default_rng(seed)
    n = 20
    q0 = []
    while len(q0) < n:
        c = rng.uniform(-2, 2, 2)
        if all(np.hypot(*(c - o)) >= 0.6 for o in q0):
            q0.append(c)
    q0 = np.array(q0)
    period = 1.0 / rng.uniform(8, 15, n)
    est = [GroupEstimate(i, params, q0[i], 0) for i in range(n)]
    mail: list[tuple[float, int, int, tuple]] = []  # (arrival, to, from, message)
    ticks = [(rng.uniform(0, period[i]), i) for i in range(n)]
    heapq.heapify(ticks)
    dead: set[int] = set()
    out_t, out_est, out_true = [], [], []
    while ticks:
        t, i = heapq.heappop(ticks)
        if t > t_end:
            break
        if kill is not None and t >= kill[1]:
            dead = kill[0]
        while mail and mail[0][0] <= t:
            _, to, frm, (t_ns, qj, uj, tail) = heapq.heappop(mail)
            est[to].hear(frm, 0, t_ns, qj[0], qj[1], uj[0], uj[1], tail)
        if i in dead:
            continue
        q, u = motion(q0, t)
        t_ns = round(t * 1e9)
        x = est[i].step(t_ns, q[i], 0, frame=frame)
        msg = (t_ns, q[i].copy(), u[i].copy(), est[i].tail())
        for j in range(n):
            if j != i and j not in dead and np.hypot(*(q[j] - q[i])) <= radius:
                heapq.heappush(mail, (t + rng.uniform(0, 0.05), j, i, msg))
        heapq.heappush(ticks, (t + period[i], i))
        alive = [k for k in range(n) if k not in dead]
        out_t.append(t)
        out_est.append((i, x))
        out_true.append(abstract_state(q[alive]))
    return out_t, out_est, out_true


def _errors(t, est, true, since: float, until: float = math.inf) -> np.ndarray:
    rows = []
    for tk, (_, x), xt in zip(t, est, true, strict=True):
        if since <= tk <= until and x is not None:
            rows.append(np.abs(abstract_error(xt, x)))
    return np.array(rows)


def _still(q0, t):
    return q0, np.zeros_like(q0)


def _moving(q0, t, v=(0.2, 0.2), w=0.05):
    """Translation, rotation about the start centroid and a slow stretch along x."""
    c = q0.mean(axis=0)
    a = w * t
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    stretch = np.array([1.0 + 0.02 * t, 1.0])
    q = (q0 - c) * stretch @ rot.T + c + np.array(v) * t
    # velocity by a central difference (the robots broadcast their commanded u)
    h = 1e-4
    a2 = w * (t + h)
    rot2 = np.array([[math.cos(a2), -math.sin(a2)], [math.sin(a2), math.cos(a2)]])
    q2 = (q0 - c) * np.array([1.0 + 0.02 * (t + h), 1.0]) @ rot2.T + c + np.array(v) * (t + h)
    return q, (q2 - q) / h


def test_estimates_settle_on_a_still_swarm():
    p = EstimatorParams.at_control_rate()
    t, est, true = _simulate(p, 2.1, _still, 8.0)
    e5 = _errors(t, est, true, 4.9, 5.1)
    assert np.median(e5[:, [0, 1]]) <= 0.05 and np.median(e5[:, 3:]) <= 0.05
    e8 = _errors(t, est, true, 7.5)
    assert e8.max() < 0.05


def test_estimates_track_a_moving_swarm():
    p = EstimatorParams.at_control_rate()
    t, est, true = _simulate(p, 2.1, _moving, 20.0)
    e = _errors(t, est, true, 8.0)
    # the centroid is exact in a rigid motion (the feed-forward and extrapolation)
    assert np.median(e[:, :2]) < 0.02 and np.percentile(e[:, :2], 99) < 0.1
    assert np.median(e[:, 3:]) < 0.1


def test_without_extrapolation_the_common_motion_drags_the_estimate(monkeypatch):
    """The estimator without step 3 (neighbour values not moved on by their age) lags the
    translation: what the test above would show if extrapolated() were wrong."""
    p = EstimatorParams.at_control_rate()
    monkeypatch.setattr("swarm.nodes.estimate.extrapolated", lambda z, q, u, age: list(z))
    t, est, true = _simulate(p, 2.1, _moving, 20.0)
    e = _errors(t, est, true, 8.0)
    assert np.median(e[:, :2]) > 0.05


def test_dead_robots_leave_the_average():
    p = EstimatorParams.at_control_rate()
    t, est, true = _simulate(p, 2.1, _still, 25.0, kill=({3, 11}, 8.0))
    e = _errors(t, est, true, 22.0)
    assert np.median(e[:, :2]) < 0.03 and np.median(e[:, 3:]) < 0.05


# --- the moving frame of a trajectory (docs/consensus.md section 8) -------------------

def test_moments_move_into_a_frame_and_back():
    rng = np.random.default_rng(4)
    q = rng.normal(size=(30, 2)) * [2.0, 0.7] + [3.0, -1.0]
    x = abstract_state(q)
    f = frame_of(x)
    c, a = np.array(f[:2]), np.array(f[2:]).reshape(2, 2)
    p = np.linalg.solve(a, (q - c).T).T
    # in the frame of its own state a group has mean 0 and covariance I
    assert np.allclose(p.mean(axis=0), 0.0, atol=1e-12)
    assert np.allclose(np.cov(p.T), np.eye(2), atol=1e-9)
    m = list(_moments(q)) + [7.0, 8.0, 9.0]  # the stress channels pass through
    into = into_frame(m, f)
    assert np.allclose(into[:5], _moments(p)) and into[5:] == [7.0, 8.0, 9.0]
    assert np.allclose(out_of_frame(into, f)[:5], m[:5])
    # the linear part maps differences of moments
    m2 = _moments(q[:9])
    d = np.array(into_frame(list(_moments(q) - m2), f, linear=True)[:5])
    assert np.allclose(d, np.array(into[:5]) - _moments(p[:9]))
    assert frame_of([0.0, 0.0, 0.0, 1.0, 0.0]) is None


# a reference that translates, turns and breathes (10 s a leg)
_TRAJ = Trajectory.through([0.0, 10.0, 20.0, 30.0],
                           [[0.0, 0.0, 0.0, 1.5, 0.8], [2.0, 0.5, 0.6, 2.2, 0.8],
                            [3.0, 2.0, 1.4, 1.6, 1.0], [2.0, 3.5, 2.0, 2.0, 0.8]])


def _following(q0, t):
    """Every robot keeps its coordinates in the frame of x_d(t): the group follows the
    reference exactly."""
    f0 = frame_of(abstract_state(q0))
    c0, a0 = np.array(f0[:2]), np.array(f0[2:]).reshape(2, 2)
    b = np.linalg.solve(a0, (q0 - c0).T).T

    def at(tt):
        f = frame_of(_TRAJ.at(tt)[0])
        return np.array(f[:2]) + b @ np.array(f[2:]).reshape(2, 2).T

    h = 1e-4
    return at(t), (at(t + h) - at(t)) / h


def _ref_frame(t_ns: int):
    return frame_of(_TRAJ.at(t_ns * 1e-9)[0])


def test_in_the_moving_frame_the_estimate_follows_a_reference_closely():
    """A group that follows its reference stands still in the reference's frame, so an
    estimator run there has only what the robots do besides to follow: against the same
    run in the plane's own frame, the shape errors are several times smaller (3 to 4
    times over seeds 1-3: the bound leaves room)."""
    p = EstimatorParams.at_control_rate()
    plane = _errors(*_simulate(p, 2.5, _following, 30.0), since=8.0)
    moving = _errors(*_simulate(p, 2.5, _following, 30.0, frame=_ref_frame), since=8.0)
    shape = [2, 3, 4]
    assert np.percentile(moving[:, shape], 95) < 0.5 * np.percentile(plane[:, shape], 95)
    assert np.percentile(moving, 95) < 0.04


# --- GroupEstimate, the robot node's part, on fixed inputs -----------------------------

S_NS = 1_000_000_000


def _tail_of(rid: int, q, params) -> tuple:
    return GroupEstimate(rid, params, q, 0).tail()


def test_a_lone_robot_has_no_usable_estimate():
    p = EstimatorParams.at_control_rate()
    e = GroupEstimate(0, p, (0.0, 0.0), 0)
    assert e.step(S_NS // 10, (0.0, 0.0), 0) is None
    assert e.n == 1 and e.degree == 0


def test_only_fresh_neighbours_of_the_same_group_within_the_cells_are_used():
    p = EstimatorParams.at_control_rate()
    e = GroupEstimate(0, p, (0.5, 0.5), 0)
    t = S_NS
    e.hear(0, 0, t, 0.5, 0.5, 0, 0, _tail_of(0, (0.5, 0.5), p))  # itself: ignored
    e.hear(1, 0, t, 1.2, 0.5, 0, 0, _tail_of(1, (1.2, 0.5), p))  # next cell: used
    e.hear(2, 1, t, 0.9, 0.5, 0, 0, _tail_of(2, (0.9, 0.5), p))  # another group
    e.hear(3, 0, t, 2.5, 0.5, 0, 0, _tail_of(3, (2.5, 0.5), p))  # two cells away
    stale = t - round(2 * p.t_stale * 1e9)
    e.hear(4, 0, stale, 0.7, 0.5, 0, 0, _tail_of(4, (0.7, 0.5), p))  # too old
    e.step(t, (0.5, 0.5), 0, cell_m=1.0)
    assert e.degree == 1
    assert set(e.inbox) == {1, 2, 3, 4}
    e.step(t, (0.5, 0.5), 0)  # without the cell rule robot 3 counts too
    assert e.degree == 2
    # an older copy does not replace the newest; a neighbour long silent is dropped
    e.hear(1, 0, t - 5, 9.0, 9.0, 0, 0, _tail_of(1, (9.0, 9.0), p))
    assert e.inbox[1][2] == 1.2
    e.step(t + round(11 * p.t_stale * 1e9), (0.5, 0.5), 0)
    assert 4 not in e.inbox


def test_three_robots_that_hear_each_other_agree_on_their_state():
    p = EstimatorParams.at_control_rate()
    pts = [(0.0, 0.0), (1.0, 0.0), (0.0, 0.5)]
    es = [GroupEstimate(i, p, q, 0) for i, q in enumerate(pts)]
    true = abstract_state(np.array(pts))
    for k in range(1, 200):
        t = k * S_NS // 20
        tails = [e.tail() for e in es]
        for i, e in enumerate(es):
            for j, q in enumerate(pts):
                if j != i:
                    e.hear(j, 0, t, q[0], q[1], 0.0, 0.0, tails[j])
        xs = [e.step(t, pts[i], 0) for i, e in enumerate(es)]
    assert all(e.n == 3 and e.degree == 2 for e in es)
    for x in xs:
        assert x is not None
        np.testing.assert_allclose(abstract_error(true, x), 0.0, atol=1e-3)
