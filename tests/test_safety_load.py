"""Safety whatever the load (docs/math.md section 6, "Under any load"): a neighbour's old
state is a disc that grows with its age, a late robot's wheels stop, a robot that hears
nothing fresh stops.  Fixed inputs, then a property over random delays and late ticks."""

from __future__ import annotations

import heapq
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarm.core.abstraction import abstract_state
from swarm.core.params import ControlParams, RobotParams
from swarm.core.qp import SafetyQP
from swarm.core.tick import Neighbours, control_tick, safety_rows
from swarm.nodes.robot import RobotConfig, RobotNode
from swarm.wire import abstract_msg, brief_of, goal_msg

ROBOT = RobotParams()
CONTROL = ControlParams()
GAINS = np.diag([1.0, 1.0, 0.8, 0.8, 0.8])
S = 1_000_000_000
DT = 0.1
TOP = ROBOT.top_speed_mps


def _one(pos, vel, age: float, static: bool = False) -> Neighbours:
    return Neighbours(np.array([1]), np.array([pos], dtype=float),
                      np.array([vel], dtype=float), np.array([age]), np.array([static]))


@pytest.mark.parametrize("age", [0.5, 1.0, 2.0, 5.0])
@pytest.mark.parametrize("side", [+1, -1])
def test_an_old_state_keeps_a_robot_off_everywhere_the_neighbour_may_be(age, side):
    """A neighbour last heard ``age`` ago, standing then straight ahead: it may have moved
    anywhere within v_top * age since.  The robot, wanting to drive straight at it, must
    keep off that disc by its safety distance: just outside (``side`` +1) its row lets it
    close no faster than the barrier allows on the distance to the disc, just inside (-1)
    it must back away."""
    q = np.zeros(2)
    pose = np.array([-ROBOT.offset_m, 0.0, 0.0])  # P at the origin, heading +x
    disc = TOP * age  # how far the neighbour may have moved unseen
    d0 = ROBOT.epsilon + disc + side * 0.05
    nb = _one([d0, 0.0], [0.0, 0.0], age)
    normals, bounds, sel = safety_rows(q, nb, ROBOT, CONTROL, DT)
    assert sel == [0], "a live neighbour, however old its state, has a row"
    assert np.allclose(normals[0], [-1.0, 0.0])
    # b = alpha (D + m - d), capped at l omega_max (and the recovery term inside 2 rho + m)
    alpha = min(CONTROL.barrier_rate, 0.5 / DT)
    assert bounds[0] == pytest.approx(min(alpha * (ROBOT.epsilon + disc - d0),
                                          ROBOT.offset_m * ROBOT.omega_max_radps))
    # the whole tick: a goal straight through the neighbour
    x = np.array([0.0, 0.0, 0.0, 0.2, 0.1])
    goal = np.array([3.0, 0.0, 0.0, 0.2, 0.1])
    res = control_tick(pose, x, 3, goal, GAINS, nb, ROBOT, CONTROL, SafetyQP(16), DT)
    closing = float(res.u[0])  # toward the neighbour (+x)
    assert closing > 0.05 if side > 0 else closing < -0.05
    assert closing <= alpha * 0.05 + 1e-6
    # the most it closes while its command may run never brings it within the safety
    # distance of any point of the disc, let alone 2 rho
    run = CONTROL.drive_watchdog_periods * DT
    assert d0 - disc - max(closing, 0.0) * run >= min(d0 - disc, ROBOT.epsilon) - 1e-9
    # as it was before: a neighbour silent for 1 s was a static body, with no margin at all
    # (no row, or a weaker one)
    _, b_static, _ = safety_rows(q, _one([d0, 0.0], [0.0, 0.0], age, static=True), ROBOT,
                                 CONTROL, DT)
    assert not b_static or b_static[0] < bounds[0]


def test_a_body_is_where_it_stopped_and_a_live_silent_robot_is_not_a_body():
    """Its token gone, a robot is a static body at its last position (no dead reckoning,
    no margin); while its token stands it is dead-reckoned and its margin grows."""
    q = np.zeros(2)
    moving = _one([0.65, 0.0], [-0.3, 0.0], 2.0)
    body = _one([0.65, 0.0], [-0.3, 0.0], 2.0, static=True)
    _, b_live, _ = safety_rows(q, moving, ROBOT, CONTROL, DT)
    _, b_body, _ = safety_rows(q, body, ROBOT, CONTROL, DT)
    # dead reckoned for the capped horizon, and a margin of v_top * 2 s
    w = CONTROL.max_extrapolation_s
    d_live = 0.65 - 0.3 * min(2.0, w)
    alpha = min(CONTROL.barrier_rate, 0.5 / DT)
    cap = ROBOT.offset_m * ROBOT.omega_max_radps
    assert d_live == pytest.approx(0.35)
    # inside its disc: pushed apart at the most a row alone can ask, l omega_max
    assert 2 * ROBOT.rho + TOP * 2.0 - d_live > cap
    assert b_live[0] == pytest.approx(cap)
    assert b_body[0] == pytest.approx(min(alpha * (ROBOT.epsilon - 0.65), cap))


def test_squeezed_between_two_old_discs_a_robot_stops_rather_than_push_through():
    """Neighbours ahead and behind, 1 s unheard: both discs reach into this robot's
    safety distance, the rows (push apart at 0.1 and at 0.05 m/s) conflict, and the least
    violation would close on the one behind: it stops."""
    pose = np.array([-ROBOT.offset_m, 0.0, 0.0])
    behind = ROBOT.epsilon + TOP * 1.0 - 0.05 / CONTROL.barrier_rate
    nb = Neighbours(np.array([1, 2]), np.array([[0.7, 0.0], [-behind, 0.0]]),
                    np.zeros((2, 2)), np.array([1.0, 1.0]), np.array([False, False]))
    _, bounds, _ = safety_rows(np.zeros(2), nb, ROBOT, CONTROL, DT)
    assert bounds == pytest.approx([0.1, 0.05])
    x = np.array([0.0, 0.0, 0.0, 0.2, 0.1])
    goal = np.array([3.0, 0.0, 0.0, 0.2, 0.1])
    # (dead-reckoned for 0.127 s, as robot_configs sets it for 8-15 Hz robots)
    control = ControlParams(max_extrapolation_s=0.127)
    res = control_tick(pose, x, 3, goal, GAINS, nb, ROBOT, control, SafetyQP(16), DT)
    assert res.report.safety_relaxed
    assert res.mode == "fallback" and res.v == 0.0 and res.omega == 0.0
    # the same conflict with fresh neighbours: the rows hold them where they are, so the
    # least violation is driven (two robots squeezing past each other)
    fresh = Neighbours(nb.ids, nb.positions, nb.velocities, np.array([0.1, 0.1]), nb.static)
    near = ROBOT.epsilon + TOP * 0.1
    fresh.positions = np.array([[near - 0.05, 0.0], [-(near - 0.0125), 0.0]])
    res = control_tick(pose, x, 3, goal, GAINS, fresh, ROBOT, control, SafetyQP(16), DT)
    assert res.report.safety_relaxed and res.mode == "run"


# -- the property: random delays and late ticks, no pair ever inside 2 rho ------------

#: What the nodes may still lose to the arc of a turning robot's dead reckoning
#: (docs/math.md section 6, "Under any load": at most v_top omega_max W^2 / 2).
ARC_M = TOP * ROBOT.omega_max_radps * 0.2 ** 2 / 2


def _config(rid: int, pose, period_s: float) -> RobotConfig:
    # the dead-reckoning horizon of a swarm whose fastest robot runs at 12.5 Hz (what
    # robot_configs sets from a scenario): twice the least gap from a state to a tick
    control = ControlParams(max_extrapolation_s=2 * 0.95 * 0.08)
    return RobotConfig(rid=rid, pose=pose, period_s=period_s, phase=0.0, control=control,
                       scope="all")


def _swarm_run(seed: int, max_delay_s: float, late_p: float, late_max_s: float,
               stall: tuple[int, float, float] | None) -> float:
    """Three robots squeezed into a turn (their goal a rotation of a third of a turn and a
    thinner ellipse) under random delays of every state (0 to ``max_delay_s``, each state
    to each robot on its own), ticks late with probability ``late_p`` by up to
    ``late_max_s``, and one robot's loop stalled (id, start, length).  An ideal observer;
    every robot's true P checked every 10 ms.  Returns the smallest distance."""
    rng = np.random.default_rng(seed)
    poses = [(-0.75, 0.0, 0.3), (0.0, 0.05, 2.0), (0.75, -0.05, -1.0)]
    periods = [0.08, 0.1, 0.125]
    robots = [RobotNode(_config(i, p, periods[i]), start_ns=0) for i, p in enumerate(poses)]
    for r in robots:  # the start's handshake: every robot has heard the others at rest
        for o in robots:
            q0 = o.position_at(0)
            r.on_brief((o.cfg.rid, 0, 0, q0[0], q0[1], 0.0, 0.0), 0)
    goal = [0.0, 0.0, math.pi / 3, 0.25, 0.05]
    t_end = 12 * S
    inbox: list[tuple[int, int, int, tuple]] = []  # (arrival, n, to robot, brief)
    n_msg = 0
    due = [(r.next_step_ns(), r.cfg.rid) for r in robots]
    heapq.heapify(due)
    t_check = 0
    best = math.inf
    stall_ns = (0, 0) if stall is None else (round(stall[1] * S),
                                             round((stall[1] + stall[2]) * S))
    while due:
        t, rid = heapq.heappop(due)
        if t > t_end:
            break
        if stall is not None and rid == stall[0] and stall_ns[0] <= t < stall_ns[1]:
            heapq.heappush(due, (stall_ns[1], rid))  # its loop does not run meanwhile
            continue
        if rng.random() < late_p:  # the loop wakes late
            t += round(rng.uniform(0.0, late_max_s) * S)
        while t_check <= t:  # the true bodies, every 10 ms, up to this tick
            pts = [r.position_at(max(t_check, r.last_ns or 0)) for r in robots]
            for i in range(3):
                for j in range(i + 1, 3):
                    best = min(best, math.dist(pts[i], pts[j]))
            t_check += 10_000_000
        r = robots[rid]
        keep = []
        for item in inbox:
            if item[2] == rid and item[0] <= t:
                r.on_brief(item[3], item[0])
            else:
                keep.append(item)
        inbox[:] = keep
        q = np.array([rr.position_at(max(t, rr.last_ns or 0)) for rr in robots])
        x = abstract_state(q)
        r.on_message("abstract_brief", "k", abstract_msg(0, 1, t, x, [0, 1, 2]), t)
        r.on_message("goal", "k", goal_msg(0, 1, t, goal, [1.0, 1.0, 0.8, 0.8, 0.8], 0,
                                           True), t)
        for out in r.step(t, lambda t=t: t):
            if getattr(out, "kind", None) != "robot_state":
                continue
            f = brief_of(out.msg)
            for other in range(3):
                if other != rid:
                    n_msg += 1
                    inbox.append((t + round(rng.uniform(0.0, max_delay_s) * S), n_msg, other,
                                  f))
        heapq.heappush(due, (r.next_step_ns(), rid))
    return best


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), max_delay_s=st.sampled_from([0.0, 0.2, 0.8, 2.0, 5.0]),
       late_p=st.sampled_from([0.0, 0.2, 0.6]), late_max_s=st.sampled_from([0.05, 0.3, 1.5]),
       stall=st.one_of(st.none(), st.tuples(st.integers(0, 2), st.floats(0.5, 6.0),
                                            st.floats(0.2, 4.0))))
def test_no_pair_is_ever_inside_two_rho_whatever_the_delays_and_late_ticks(
        seed, max_delay_s, late_p, late_max_s, stall):
    best = _swarm_run(seed, max_delay_s, late_p, late_max_s, stall)
    assert best >= 2 * ROBOT.rho - ARC_M, best


def test_the_property_run_is_a_squeeze_where_the_rows_matter():
    """The run above, with no fault, does bring the robots to their safety distance (the
    property is not won by robots that never meet)."""
    best = _swarm_run(1, 0.0, 0.0, 0.05, None)
    assert best < ROBOT.epsilon + 0.05
