"""Deadlock: robots that cannot move say so and detour, groups that cannot converge say so,
and runs that stood still with the detour off converge with it on (docs/math.md
section 5, "Deadlock"; swarm/core/tick.py, swarm/nodes/robot.py, swarm/nodes/supervisor.py).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib

import numpy as np
import pytest

from swarm.core.deadlock import (
    blocking_direction,
    detour_side,
    detour_velocity,
    escape_direction,
)
from swarm.core.params import ControlParams, RobotParams
from swarm.core.qp import SafetyQP
from swarm.core.tick import Neighbours, Steer, control_tick
from swarm.mission.faults import parse_fault_args
from swarm.mission.groups import StallWatch
from swarm.mission.scenario import EXAMPLES_DIR, load_scenario, parse_scenario
from swarm.nodes.robot import RobotConfig, RobotNode
from swarm.sim.twin import run_twin
from swarm.wire import abstract_msg, goal_msg, validate

S = 1_000_000_000


def _detour(sc, on: bool):
    return dataclasses.replace(sc, control=dataclasses.replace(sc.control, detour=on))


# ----------------------------------------------------------------------------- the math

def test_the_blocking_direction_is_where_the_pressed_rows_push_back_from():
    n = (1.0, 0.0)  # a body on the robot's -x side
    assert blocking_direction((-0.3, 0.0), [n], [0.0]) == pytest.approx(n)
    assert blocking_direction((0.3, 0.1), [n], [0.0]) is None  # u* leaves it
    # a barrier row lets the robot approach at 0.1 m/s: u* at 0.3 breaks it, at 0.05 not
    assert blocking_direction((-0.3, 0.0), [n], [-0.1]) == pytest.approx(n)
    assert blocking_direction((-0.05, 0.0), [n], [-0.1]) is None
    assert blocking_direction((0.05, 0.0), [n], [0.1]) is None  # leaves, though slowly
    two = blocking_direction((-0.3, -0.3), [(1.0, 0.0), (0.0, 1.0)], [0.0, 0.0])
    assert two == pytest.approx((math.sqrt(0.5), math.sqrt(0.5)))


def test_a_detour_runs_along_the_tangent_on_the_side_nearer_u_star():
    n = (1.0, 0.0)
    assert detour_side((-0.3, 0.05), n) == 1  # u* leans to +y: the left tangent
    assert detour_side((-0.3, -0.05), n) == -1
    assert detour_side((-0.3, 0.0), n) == 1  # dead on: the fixed rule, left
    vx, vy = detour_velocity((-0.3, 0.05), n, 1, 0.3)
    assert (vx, vy) == pytest.approx((0.0, 0.3))  # at the speed of u*, at most v_max
    assert detour_velocity((-0.1, 0.0), n, -1, 0.3) == pytest.approx((0.0, -0.1))
    # two robots meeting head on pass on the same side: opposite tangents of opposite n
    a = detour_velocity((-0.2, 0.0), (1.0, 0.0), detour_side((-0.2, 0.0), (1.0, 0.0)), 0.3)
    b = detour_velocity((0.2, 0.0), (-1.0, 0.0), detour_side((0.2, 0.0), (-1.0, 0.0)), 0.3)
    assert a == pytest.approx((-b[0], -b[1]))


def test_a_detouring_tick_slides_along_a_body_without_its_convergence_row():
    robot, control = RobotParams(), ControlParams()
    pose = np.array([0.0, 0.0, 0.0])  # P at (0.1, 0); a body 0.55 m straight ahead
    body = Neighbours([7], [(BODY_X, 0.0)], [(0.0, 0.0)], [0.0], [True])
    x = np.array([0.0, 0.0, 0.0, 1.0, 0.5])
    goal = np.array([3.0, 0.0, 0.0, 1.0, 0.5])  # the group must move +x: into the body
    k = np.diag([1.0, 1.0, 0.8, 0.8, 0.8])
    held = control_tick(pose, x, 5, goal, k, body, robot, control, SafetyQP(), 0.1)
    assert held.mode == "run" and np.hypot(*held.u) < 1e-6  # the deadlock
    assert held.blocked_from == pytest.approx((-1.0, 0.0))
    d = control_tick(pose, x, 5, goal, k, body, robot, control, SafetyQP(), 0.1,
                     steer=Steer(detour=1))
    assert d.mode == "detour"
    assert np.hypot(*d.u) > 0.05  # it moves ...
    assert d.u[0] <= 1e-9  # ... never toward the body (the safety row holds) ...
    assert abs(d.u[1]) > 0.9 * np.hypot(*d.u)  # ... along its tangent


def test_an_escape_goes_round_the_cluster_of_bodies_on_the_side_nearer_the_wish():
    r = RobotParams().epsilon + 0.05
    # two bodies 0.9 m apart (no way between them) across the way up; the robot below,
    # against body 2; body 1 is part of the cluster through the narrow gap
    bodies = [(1, -0.45, 0.75), (2, 0.45, 0.75), (3, 5.0, 5.0)]
    q, wish = (0.2, 0.0), (0.0, 0.3)
    esc = escape_direction(q, wish, bodies, r)
    assert esc is not None and esc.seeds == (2,)
    # the cluster's right edge is nearer the wish than its left: round the right (-1)
    assert esc.side == -1
    right = math.atan2(0.75, 0.25) - math.asin(r / math.hypot(0.25, 0.75)) - 0.15
    assert math.atan2(esc.direction[1], esc.direction[0]) == pytest.approx(right)
    # the side is kept, wherever the wish turns, while the cluster blocks it
    again = escape_direction(q, (-0.1, 0.3), bodies, r, esc.side, esc.seeds)
    assert again.side == -1 and again.direction == pytest.approx(esc.direction)
    # past the cluster's edge the way is clear: nothing left to escape
    assert escape_direction((1.4, 0.3), wish, bodies, r, -1, esc.seeds) is None
    # a wish that does not point into the cluster, no body near, or a ring all round
    assert escape_direction(q, (0.3, -0.1), bodies, r) is None
    assert escape_direction((3.0, -3.0), wish, bodies, r) is None
    ring = [(k, 0.7 * math.cos(a), 0.7 * math.sin(a))
            for k, a in enumerate(np.linspace(0, 2 * math.pi, 8, endpoint=False))]
    assert escape_direction((0.0, 0.0), wish, ring, r) is None


def test_bodies_with_a_gap_wider_than_two_radii_are_two_clusters():
    r = RobotParams().epsilon + 0.05
    bodies = [(1, -0.8, 0.7), (2, 0.8, 0.7)]  # 1.6 m apart: a way between them
    esc = escape_direction((0.0, 0.0), (0.0, 0.3), bodies, r)
    assert esc is None  # the wish goes up between them, clear of either
    esc = escape_direction((-0.75, 0.0), (0.0, 0.3), bodies, r)
    assert esc is not None and esc.seeds == (1,)


# ------------------------------------------------------------------------ the robot node

BODY_X = 0.1 + RobotParams().epsilon  # P starts at (0.1, 0)


def _blocked_robot(detour: bool) -> RobotNode:
    cfg = RobotConfig(rid=0, pose=(0.0, 0.0, 0.0), period_s=0.1, phase=0.0,
                      control=dataclasses.replace(ControlParams(), detour=detour))
    return RobotNode(cfg, start_ns=0)


def _run(node: RobotNode, seconds: float, body: bool = True, mu1=lambda _t: 0.0,
         at=((BODY_X, 0.0),)) -> list:
    """Tick the node with a fresh abstract state and goal pulling it into a body (or, with
    ``body`` False, into a live robot that does not move); ``mu1(t_s)``: the group's
    centroid, to make its L fall; ``at``: where the bodies are."""
    outs = []
    t = 0
    while t <= seconds * S:
        node.on_message("abstract_brief", "k", abstract_msg(
            0, 1, t, [mu1(t / S), 0, 0, 1.0, 0.5], [0, 1, 2, 3]), t)
        node.on_message("goal", "k", goal_msg(0, 1, t, [3, 0, 0, 1.0, 0.5], [1, 1, .8, .8, .8],
                                              0, True), t)
        # the bodies keep saying where they are (by default: epsilon ahead of P, where the
        # barrier holds)
        for k, (bx, by) in enumerate(at):
            node.on_brief((7 + k, 0, t, bx, by, 0.0, 0.0), t)
        if body:
            node.table.confirm_bodies([7 + k for k in range(len(at))])
        outs += node.step(t, lambda t=t: t)
        t = node.next_step_ns()
    return outs


def test_a_robot_against_two_bodies_with_no_way_between_goes_round_them():
    wall = ((0.75, -0.45), (0.75, 0.45))  # 0.9 m apart: no way between them
    node = _blocked_robot(detour=True)
    outs = _run(node, 12.0, at=wall)
    states = [o.msg for o in outs if o.kind == "robot_state"]
    events = [validate(o.msg, "event") for o in outs if o.kind == "event"]
    assert events[0]["kind"] == "stuck" and "escape round bodies" in events[0]["text"]
    d = [min(math.hypot(m["p"][0] - bx, m["p"][1] - by) for bx, by in wall) for m in states]
    assert min(d) >= 0.5  # never into a body
    assert states[-1]["p"][0] > 1.0 and node.deadlock.detours <= 2  # round them, at once
    # with the detour off the robot is held there
    still = _run(_blocked_robot(detour=False), 12.0, at=wall)
    assert [o.msg for o in still if o.kind == "robot_state"][-1]["p"][0] < 0.5


def test_a_robot_behind_a_body_tells_it_is_stuck_and_with_the_detour_off_stays():
    node = _blocked_robot(detour=False)
    outs = _run(node, 3.0)
    states = [o.msg for o in outs if o.kind == "robot_state"]
    events = [validate(o.msg, "event") for o in outs if o.kind == "event"]
    assert [e["kind"] for e in events] == ["stuck"]
    assert events[0]["robot"] == 0 and events[0]["side"] == 0
    assert 1.0 <= events[0]["stuck_s"] <= 1.1
    assert all(np.hypot(*m["u"]) < 1e-6 for m in states)  # it never moved
    assert states[-1]["stuck_s"] >= 2.9 and states[-1]["detours"] == 0


def test_a_robot_behind_a_body_detours_round_it_with_the_detour_on():
    node = _blocked_robot(detour=True)
    outs = _run(node, 6.0)
    states = [o.msg for o in outs if o.kind == "robot_state"]
    events = [o.msg for o in outs if o.kind == "event"]
    assert events[0]["kind"] == "stuck" and events[0]["side"] == 1
    modes = [m["mode"] for m in states]
    assert "detour" in modes and node.deadlock.detours >= 1
    # it went round: never into the body, and past it
    d = [math.hypot(m["p"][0] - BODY_X, m["p"][1]) for m in states]
    assert min(d) >= 0.5 - 1e-6
    assert states[-1]["p"][0] > BODY_X


def _first_detour_s(outs: list) -> float | None:
    t = [o.msg["t_ns"] / S for o in outs if o.kind == "robot_state" and o.msg["mode"] == "detour"]
    return t[0] if t else None


def test_in_open_space_a_robot_puts_off_its_detour_while_its_group_still_progresses():
    # blocked by a live robot, with its group's L flat: stuck, and it detours after 1 s
    flat = _run(_blocked_robot(detour=True), 7.0, body=False)
    assert 1.0 <= _first_detour_s(flat) <= 1.2
    # the same, with its group's L falling fast (robots sorting themselves out near the
    # goal): slow, not stuck, until it has put its detour off for detour_max_s (4 s)
    falling = _run(_blocked_robot(detour=True), 7.0, body=False,
                   mu1=lambda ts: 2.9 * (1.0 - math.exp(-0.5 * ts)))
    assert 4.0 <= _first_detour_s(falling) <= 5.5
    # next to a body it detours at once, whatever its group does
    body = _run(_blocked_robot(detour=True), 7.0, mu1=lambda ts: 2.9 * (1.0 - math.exp(-0.5 * ts)))
    assert 1.0 <= _first_detour_s(body) <= 1.2


# ---------------------------------------------------------------------------- the group

def test_the_stall_watch_tells_a_flat_lyapunov_function_short_of_the_goal():
    w = StallWatch(window_s=10.0, fraction=0.05)
    changes = [(t, w.update(t, 2.0 * math.exp(-0.5 * t), False)) for t in range(0, 12)]
    assert not any(c for _, c in changes) and not w.stalled  # falling fast: no stall
    for t in range(12, 24):
        changed = w.update(t, 0.005, False)  # flat from 12 s on, below what came before
        if changed:
            break
    # the first time the window (10 s) holds only the flat stretch
    assert w.stalled and t == 22 and w.since_s == 12
    assert w.update(23, 0.005, True) and not w.stalled  # at the goal: not a stall
    w.reset()
    assert not w.update(24, 0.005, False)  # a new goal: no history, no verdict


def _paper4_with_a_block(seed: int, at=(1.0, 1.0), half: float = 0.15):
    data = tomllib.loads((EXAMPLES_DIR / "paper-4-robots.toml").read_text())
    data["seed"] = seed
    data["duration_s"] = 70.0
    x, y = at
    data["obstacles"] = [{"vertices": [[x - half, y - half], [x + half, y - half],
                                       [x + half, y + half], [x - half, y + half]]}]
    return parse_scenario(data, "paper-4-block")


@pytest.mark.slow
def test_a_block_of_a_robots_size_on_the_way_stalls_the_group_without_the_detour():
    sc = _paper4_with_a_block(seed=0, at=(1.5, 1.5))
    off = run_twin(_detour(sc, False)).summary
    assert not off["converged"] and off["stopped_because"] == "stalled"
    assert off["stalls"]["count"] >= 1 and not off["stalls"]["ended"]
    assert off["stalls"]["robots"] and off["detours"]["count"] == 0
    on = run_twin(_detour(sc, True)).summary
    assert on["converged"] and on["stopped_because"] == "converged"
    assert on["collisions_true"] == 0 and on["wall_contacts"] == 0
    assert on["detours"]["count"] >= 1 and on["detours"]["ticks"] > 0


@pytest.mark.slow
def test_survivors_behind_dropped_robots_get_there_with_the_detour():
    # seed 4 leaves survivors stuck beside the bodies, for good without the detour
    sc = load_scenario(EXAMPLES_DIR / "paper-20-robots.toml").with_overrides(seed=4,
                                                                            duration_s=120.0)
    plan = parse_fault_args(sc.robots, sc.seed, drops=["random:4@5"])
    # without the detour the survivors stand still for good (60 s shows it)
    off = run_twin(_detour(dataclasses.replace(sc, duration_s=60.0), False),
                   faults=plan).summary
    assert not off["converged"] and off["stopped_because"] == "stalled"
    events: list[dict] = []

    def sink(key: str, m: dict, _t: int) -> None:
        if key.endswith("/event") or "/event/" in key:
            events.append(m)

    on = run_twin(_detour(sc, True), faults=plan, sink=sink).summary
    assert on["converged"], on["final_error"]
    assert on["collisions"] == 0 and on["collisions_true"] == 0
    stuck = {e["robot"] for e in events if e["kind"] == "stuck"}
    assert stuck - set(on["dropped"])  # survivors were stuck, and got out
    # the stuck survivors are the ones the summary names, and every spell ended
    assert set(on["stalls"]["robots"]) == stuck and on["stalls"]["ended"]
    assert not on["stalled"]
