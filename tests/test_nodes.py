"""The nodes alone, as a pydrake system is tested: fixed messages in, a step, the messages
out; no network, no thread, no clock but the one given (swarm/nodes)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from swarm.core.abstraction import abstract_state
from swarm.mission.auction import bid, slot_values, split_benefit, stochastic_choice
from swarm.mission.scenario import EXAMPLES_DIR, load_scenario
from swarm.nodes.base import Put, Query
from swarm.nodes.bodies import BODY_GRACE_S
from swarm.nodes.observer import ObserverNode
from swarm.nodes.robot import GOAL_WATCHDOG_S, RobotConfig, RobotNode, block_of, cell_of
from swarm.nodes.supervisor import GOAL_PERIOD_S, SupervisorNode
from swarm.wire import (
    abstract_msg,
    bid_request,
    bodies_request,
    event_msg,
    goal_msg,
    keys,
    members_msg,
    validate,
)

S = 1_000_000_000
X = [0.0, 0.0, 0.3, 1.0, 0.5]  # the group's abstract state
GOAL = [2.0, 1.0, 0.3, 1.2, 0.6]
GAINS = [1.0, 1.0, 0.8, 0.8, 0.8]


def _robot(rid: int = 0, at=(0.5, 0.5), period_s: float = 0.1, **kw) -> RobotNode:
    x, y = at
    return RobotNode(RobotConfig(rid=rid, pose=(x - 0.1, y, 0.0), period_s=period_s, phase=0.0,
                                 **kw), start_ns=0)


def _tell(node, kind: str, msg: dict, t: int) -> None:
    node.on_message(kind, "k", msg, t)


def _steer(node: RobotNode, t: int, x=X, goal=GOAL) -> None:
    _tell(node, "abstract_brief", abstract_msg(0, 1, t, x, [0, 1, 2]), t)
    _tell(node, "goal", goal_msg(0, 1, t, goal, GAINS, 0, True), t)


def _states(out) -> list[dict]:
    return [o.msg for o in out if isinstance(o, Put) and o.kind == "robot_state"]


# --------------------------------------------------------------------- the robot node

def test_a_robot_without_a_group_state_holds_still_and_says_why():
    r = _robot()
    [m] = _states(r.step(0, lambda: 0))
    validate(m, "robot_state")
    assert m["mode"] == "no-group" and m["v_mps"] == 0.0 and m["seq"] == 1
    assert r.next_step_ns() == r.period_ns


def test_a_robot_with_an_abstract_state_and_a_goal_drives_toward_it():
    r = _robot()
    _steer(r, 0)
    [m] = _states(r.step(S // 100, lambda: S // 100))
    validate(m, "robot_state")
    assert m["mode"] == "run" and m["qp"]["status"] == "solved"
    # the group must move toward +x, +y: so does this robot's unconstrained optimum
    assert m["u_star"][0] > 0 and m["u_star"][1] > 0
    assert np.hypot(*m["u"]) > 0.05


def test_the_watchdog_stops_a_robot_on_a_stale_abstract_state_or_goal():
    r = _robot()
    _steer(r, 0)
    late = round((r.cfg.control.watchdog_s + 0.01) * S)
    assert _states(r.step(late, lambda: late))[0]["mode"] == "watchdog"
    # a fresh abstract state, but a goal older than the supervisor's silence allows
    r = _robot()
    _steer(r, 0)
    t = round((GOAL_WATCHDOG_S + 0.01) * S)
    _tell(r, "abstract_brief", abstract_msg(0, 2, t, X, [0, 1, 2]), t)
    assert _states(r.step(t, lambda: t))[0]["mode"] == "watchdog"
    t2 = t + S // 10
    _tell(r, "goal", goal_msg(0, 2, t2, GOAL, GAINS, 0, True), t2)
    _tell(r, "abstract_brief", abstract_msg(0, 3, t2, X, [0, 1, 2]), t2)
    assert _states(r.step(t2, lambda: t2))[0]["mode"] == "run"


def test_a_neighbour_in_reach_gets_a_safety_row_and_one_that_left_the_cells_is_dropped():
    r = _robot(at=(0.5, 0.5))
    _steer(r, 0)
    r.on_brief((1, 0, 0, 0.9, 0.5, 0.0, 0.0), 0)  # 0.4 m away, in our cell
    [m] = _states(r.step(S // 100, lambda: S // 100))
    assert m["neighbours"] == 1 and 1 in r.table
    r.on_brief((1, 0, S // 50, 5.5, 0.5, 0.0, 0.0), S // 50)  # its last word: far away
    assert 1 not in r.table


def test_a_robot_that_crosses_into_another_cell_tells_the_old_one_and_listens_around_the_new():
    r = _robot(at=(0.95, 0.5))  # heading +x, just short of the next cell
    _steer(r, 0, goal=[5.0, 0.0, 0.3, 1.0, 0.5])
    cells0, version0 = {s.key_expr for s in r.subscriptions()}, r.subs_version
    t, puts = 0, []
    while not puts or len(puts) == 1:
        t += r.period_ns
        _steer(r, t, goal=[5.0, 0.0, 0.3, 1.0, 0.5])
        puts = [o for o in r.step(t, lambda t=t: t) if isinstance(o, Put)]
        assert t < 20 * S
    old, new = puts
    assert old.msg is new.msg  # the same state, twice
    assert old.key == keys.robot_state("swarm", 0, (0, 0))
    assert new.key == keys.robot_state("swarm", 0, (1, 0))
    assert r.subs_version > version0
    cells = {s.key_expr for s in r.subscriptions()} - cells0
    assert cells == {keys.cell_states("swarm", (2, j)) for j in (-1, 0, 1)}
    assert block_of(cell_of(new.msg["p"], 1.0)) == block_of((1, 0))


def test_a_late_tick_skips_the_ticks_it_missed_and_the_next_waits_its_gap():
    r = _robot(period_s=0.1)
    assert r.min_gap_ns == round(0.1 * S)  # (a config of its own: W/2 = 0.5 s > the period)
    r.step(0, lambda: 0)
    [m] = _states(r.step(round(0.55 * S), lambda: round(0.55 * S)))
    # 0.1 to 0.5 missed; the grid's next tick, 0.6 s, is only 50 ms after this state: the
    # velocity sent must be driven for min_gap_ns (docs/math.md section 6, "Under any load")
    assert m["missed"] == 4 and r.next_step_ns() == round(0.65 * S)
    # one that is sent late within its tick (a busy machine) holds the next one back too
    [m] = _states(r.step(round(0.65 * S), lambda: round(0.72 * S)))
    assert r.next_step_ns() == round(0.82 * S) and m["t_ns"] == round(0.72 * S)
    # on time, the grid stands: the next tick a period later
    [m] = _states(r.step(round(0.82 * S), lambda: round(0.82 * S)))
    assert r.next_step_ns() == round(0.92 * S)


def test_the_drive_watchdog_stops_the_wheels_of_a_late_robot():
    # a robot driving straight on at v_max: its tick 1 s late drives 1.25 periods, no more
    r = _robot(period_s=0.1)
    r.step(0, lambda: 0)
    r.cmd = (0.3, 0.0)  # as if its tick had chosen full speed ahead
    x0, y0, psi0 = r.pose
    limit = r.cfg.control.drive_watchdog_periods * 0.1
    assert r.pose_at(round(1.0 * S)) == pytest.approx(
        (x0 + 0.3 * limit * math.cos(psi0), y0 + 0.3 * limit * math.sin(psi0), psi0))
    r.step(round(1.0 * S), lambda: round(1.0 * S))
    assert r.pose[:2] == pytest.approx((x0 + 0.3 * limit * math.cos(psi0),
                                        y0 + 0.3 * limit * math.sin(psi0)))
    assert r.cut == 1  # said in its state ("cut")


def test_the_bid_handler_bids_for_the_best_slot_holds_or_stays_out():
    centres = [(-2.0, 0.0), (2.0, 0.0)]
    r = _robot(rid=3, at=(1.5, 0.2))
    req = bid_request(7, 2, 0, [1, 3, 5], [3, 5], centres, [0, 0, 1], [0.0, 0.1, 0.2], 0.01)
    rep = r.on_query(keys.robot_bid("swarm", 3), req, 0)
    validate(rep, "bid_reply")
    benefit = split_benefit(np.array([r.own_p]), np.array(centres))[0]
    slot, price = bid(slot_values(benefit, np.array([0, 0, 1])), np.array([0.0, 0.1, 0.2]),
                      0.01)
    assert (rep["id"], rep["auction"], rep["round"]) == (3, 7, 2)
    assert rep["slot"] == slot == 2 and rep["bid"] == pytest.approx(price)
    held = r.on_query(keys.robot_bid("swarm", 3), {**req, "unassigned": [5]}, 0)
    assert held["slot"] == -1
    assert r.on_query(keys.robot_bid("swarm", 3), {**req, "members": [1, 5]}, 0) is None


def test_the_bodies_a_robot_holds_are_what_it_answers_the_observer():
    r = _robot()
    r.on_brief((4, 0, S, 1.2, 0.5, 0.1, 0.0), S)
    r.on_link(True, 0)
    r.on_alive("agent", "4", False, 2 * S)  # its token goes
    rep = r.on_query(keys.robot_bodies("swarm", 0), bodies_request(2 * S), 2 * S)
    validate(rep, "bodies")
    assert [b["id"] for b in rep["bodies"]] == [4]  # gone: the observer decides
    t = 2 * S + round(BODY_GRACE_S * S) + 1
    r.step(t, lambda: t)  # it confirms the body
    assert r.table.bodies() == [(4, 1.2, 0.5, S)]


def test_a_robot_draws_its_own_subgroup_in_a_stochastic_split():
    r = _robot(rid=5, seed=9)
    probs = [0.5, 0.5]
    r.on_message("event", "k", event_msg(S, "split-rule", "x", group=0, probs=probs,
                                         new_groups=[7, 8], members=[1, 5, 6]), S)
    assert r.group == [7, 8][stochastic_choice(np.array(probs), 9, 5)]
    # a membership of an older time does not undo it
    r.on_message("members", "k", members_msg(3, 1, S - 1, [5]), S)
    assert r.group in (7, 8)
    r.on_message("members", "k", members_msg(3, 2, S + 1, [5]), S)
    assert r.group == 3


# ------------------------------------------------------------------- the observer node

def _observe(obs: ObserverNode, pts: dict[int, tuple[float, float]], t: int, group: int = 0):
    for rid, (x, y) in pts.items():
        obs.on_alive("agent", str(rid), True, t)
        obs.on_brief((rid, group, t, x, y, 0.0, 0.0), t)


def test_the_observer_publishes_the_abstract_state_of_its_live_members():
    obs = ObserverNode(rate_hz=20.0)
    pts = {0: (0.0, 0.0), 1: (1.0, 0.2), 2: (0.3, 1.5), 3: (2.0, 2.0)}
    _observe(obs, pts, 0)
    obs.on_brief((9, 0, 0, 50.0, 50.0, 0.0, 0.0), 0)  # no token: a spoof, left out
    [put] = [o for o in obs.step(0, lambda: 0) if o.kind == "abstract"]
    m = validate(put.msg, "abstract")
    assert m["members"] == [0, 1, 2, 3]
    assert np.allclose(m["x"], abstract_state(np.array(list(pts.values()))), atol=1e-12)
    obs.on_alive("agent", "3", False, S // 20)  # 3 dies: the next state has three
    obs.on_brief((0, 0, S // 20, 0.0, 0.0, 0.0, 0.0), S // 20)
    [put] = [o for o in obs.step(S // 20, lambda: S // 20) if o.kind == "abstract"]
    assert put.msg["members"] == [0, 1, 2]
    # 1.5 s later only robot 0 spoke again: 1 and 2 are late (an overloaded machine),
    # but their tokens stand, so they are still counted, at their last positions
    t = S // 20 + 3 * S // 2
    obs.on_brief((0, 0, t, 0.0, 0.0, 0.0, 0.0), t)
    [put] = [o for o in obs.step(t, lambda: t) if o.kind == "abstract"]
    assert put.msg["members"] == [0, 1, 2]
    assert np.allclose(put.msg["x"], abstract_state(np.array([pts[0], pts[1], pts[2]])),
                       atol=1e-12)
    # their tokens go (killed, or frozen past their lease): fewer than 3, no state
    obs.on_alive("agent", "1", False, t)
    obs.on_alive("agent", "2", False, t)
    t += S // 20
    assert [o for o in obs.step(t, lambda: t) if o.kind == "abstract"] == []
    # an observer asked to, still leaves out the robots silent for its stale_s
    old = ObserverNode(rate_hz=20.0, stale_s=1.0)
    _observe(old, pts, 0)
    t = 3 * S // 2
    old.on_brief((0, 0, t, 0.0, 0.0, 0.0, 0.0), t)
    assert [o for o in old.step(t, lambda: t) if o.kind == "abstract"] == []


def test_the_observer_tells_where_bodies_are_and_asks_the_robots_when_it_starts():
    obs = ObserverNode()
    obs.on_link(True, 0)
    _observe(obs, {0: (0.0, 0.0), 1: (1.0, 0.2), 2: (0.3, 1.5)}, 0)
    outs = []
    t = 0
    while t <= 4 * S:
        if t == S // 2:
            obs.on_alive("agent", "2", False, t)  # 2 dies at 0.5 s
        for o in obs.step(t, lambda t=t: t):
            outs.append((t, o))
            if isinstance(o, Query):
                obs.on_replies(o.qid, [], t)  # nobody holds a body yet
        t = obs.next_step_ns()
    queries = [(t, o) for t, o in outs if isinstance(o, Query)]
    # once the hub has been up for a second, and again once every token had the grace
    assert [round(t / S, 2) for t, _ in queries] == [1.0, BODY_GRACE_S + 1.0]
    assert all(q.selector == keys.robots_bodies("swarm") for _, q in queries)
    bodies = [(t, o.msg) for t, o in outs if isinstance(o, Put) and o.kind == "bodies"]
    first = bodies[0][0]
    assert 0.5 * S + BODY_GRACE_S * S <= first <= 0.5 * S + (BODY_GRACE_S + 0.5) * S
    assert bodies[0][1]["bodies"] == [{"id": 2, "x": 0.3, "y": 1.5, "t_ns": 0}]


def test_a_new_observer_learns_a_body_from_the_robots():
    obs = ObserverNode()
    obs.on_link(True, 0)
    t = 3 * S  # the hub has been up for the grace: robots without a token are bodies
    obs.on_replies(1, [{"schema": 2, "t_ns": t, "seq": 0, "bodies": [
        {"id": 6, "x": 2.0, "y": -1.0, "t_ns": 5}]}], t)
    out = [o for o in obs.step(t, lambda: t) if isinstance(o, Put) and o.kind == "bodies"]
    assert out and out[0].msg["bodies"] == [{"id": 6, "x": 2.0, "y": -1.0, "t_ns": 5}]


# ----------------------------------------------------------------- the supervisor node

def _sup(name: str, **kw) -> SupervisorNode:
    sc = load_scenario(EXAMPLES_DIR / f"{name}.toml")
    return SupervisorNode(sc, **kw)


def test_the_supervisor_starts_when_every_robot_is_alive_then_publishes_goals():
    sup = _sup("paper-4-robots")
    assert sup.step(0, lambda: 0) == [] and not sup.started
    for r in range(4):
        sup.on_alive("agent", str(r), True, 0)
    t = sup.next_step_ns()
    out = sup.step(t, lambda: t)
    kinds = [o.kind for o in out]
    assert kinds == ["event", "members", "goal"]
    assert out[0].msg["kind"] == "start" and out[0].msg["robots"] == 4
    assert out[1].msg["members"] == [0, 1, 2, 3]
    assert validate(out[2].msg, "goal")["x"] == list(sup.sc.goals[0].x)
    t2 = sup.next_step_ns()
    assert t2 - t == round(GOAL_PERIOD_S * S)
    assert [o.kind for o in sup.step(t2, lambda: t2)] == ["goal"]


def test_the_supervisor_starts_anyway_after_its_timeout():
    sup = _sup("paper-4-robots", start_timeout_s=1.0)
    sup.on_alive("agent", "0", True, 0)
    t = 0
    while True:
        out = sup.step(t, lambda t=t: t)
        if sup.started:
            break
        t = sup.next_step_ns()
    assert 1.0 * S < t <= 1.06 * S and out[0].msg["kind"] == "start"


def test_the_supervisor_splits_by_auction_rounds_answered_by_robot_nodes():
    sup = _sup("split-auction")
    sc = sup.sc
    sup.sc = dataclasses.replace(sc, split=dataclasses.replace(sc.split, at_s=0.0))
    sup.mission.sc = sup.sc
    robots = [_robot(rid=r, at=(-3.0 + r, -3.0)) for r in range(8)]
    for r in range(8):
        sup.on_alive("agent", str(r), True, 0)
    t, rounds, split = 0, 0, None
    for _ in range(1000):
        out = sup.step(t, lambda t=t: t)
        for o in out:
            if isinstance(o, Query):
                rounds += 1
                assert o.selector == keys.robot_bids("swarm")
                replies = [r.on_query(keys.robot_bid("swarm", r.cfg.rid), o.request, t)
                           for r in robots]
                sup.on_replies(o.qid, [validate(x, "bid_reply") for x in replies if x], t)
            elif o.kind == "event" and o.msg["kind"] == "split":
                split = o.msg
        if split:
            break
        t = sup.next_step_ns()
    assert split is not None and split["rule"] == "auction"
    assert split["rounds"] == rounds >= 1 and split["out"] == []
    parts = [sorted(g.members) for g in sup.mission.active]
    assert sorted(len(p) for p in parts) == [4, 4]
    # the robots at x < 0.5 go to the subgroup centred on the left gap, the others right
    left = next(p for p in parts if 0 in p)
    assert left == [0, 1, 2, 3]


def test_the_supervisor_merges_when_it_is_time():
    sup = _sup("paper-merge-7")
    for r in range(7):
        sup.on_alive("agent", str(r), True, 0)
    t, merged = 0, []
    while t <= 9 * S:
        merged += [o for o in sup.step(t, lambda t=t: t) if o.kind == "members"]
        t = sup.next_step_ns()
    last = [o.msg for o in merged][-3:]
    assert [m["members"] for m in last] == [[], [], list(range(7))]
    assert len(sup.mission.active) == 1 and sup.mission.merges == 1


def test_a_robot_steers_by_the_trajectory_at_its_own_tick_time_not_the_goal_message():
    """x_d and xdot_d come from the trajectory the robot holds, at its tick time: a goal
    message seconds old does not matter, and the law carries the feed-forward."""
    from swarm.core.trajectory import Trajectory
    from swarm.wire import trajectory_msg

    knots = np.array([X, [3.0, 0.0, 0.3, 1.0, 0.5]])
    traj = Trajectory.through([0.0, 10.0], knots)  # +x at 0.3 m/s all along
    r = _robot()
    _steer(r, 0, goal=X)  # the goal message: the start (x_d at t = 0)
    _tell(r, "trajectory", trajectory_msg(0, 1, 0, 0, traj.t, traj.x, traj.m, GAINS), 0)
    t = 5 * S  # half way: x_d = (1.5, 0, ...), xdot_d = (0.3, 0, ...)
    _tell(r, "abstract_brief", abstract_msg(0, 2, t, [1.5, 0.0, 0.3, 1.0, 0.5], [0, 1, 2]), t)
    x_d, xdot_d = r._reference(t, r.goal[0])
    np.testing.assert_allclose(x_d, traj.at(5.0)[0])
    np.testing.assert_allclose(xdot_d, [0.3, 0, 0, 0, 0], atol=1e-12)
    _tell(r, "goal", goal_msg(0, 2, t, X, GAINS, 0, False), t)  # stale goal x, fresh msg
    [m] = _states(r.step(t, lambda: t))
    # on the reference, no error: the robot moves with the group's translation (+x)
    assert m["mode"] == "run"
    assert m["u_star"][0] == pytest.approx(0.3, abs=0.02)
    assert abs(m["u_star"][1]) < 0.02
    # after its end, the last knot is the set point
    x_end, rate = r._reference(11 * S, r.goal[0])
    assert rate is None


def test_the_supervisor_publishes_a_trajectory_once_it_knows_the_groups_state():
    sup = _sup("trajectory-circle")
    for r in range(20):
        sup.on_alive("agent", str(r), True, 0)
    t = sup.next_step_ns()
    out = sup.step(t, lambda: t)
    assert "trajectory" not in [o.kind for o in out]  # no state yet: nothing to start from
    x0 = [0.1, -0.1, 0.2, 1.4, 1.1]
    sup.on_message("abstract", "k", abstract_msg(0, 1, t, x0, list(range(20)), reach=1.6), t)
    t2 = sup.next_step_ns()
    out = sup.step(t2, lambda: t2)
    [tm] = [o.msg for o in out if o.kind == "trajectory"]
    validate(tm, "trajectory")
    assert tm["t0_ns"] == t2 and tm["lead_s"] > 0
    [gm] = [o.msg for o in out if o.kind == "goal"]
    np.testing.assert_allclose(gm["x"], x0, atol=1e-6)  # x_d(now): the group's own state
