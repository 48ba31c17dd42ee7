"""Silent bodies: a robot that never heard a dead robot still avoids where it stopped.

With ``--scope cells`` a robot hears only the states published in the cells around
it, and only after it subscribed to them.  A robot killed before another one came
near is an obstacle nobody there has heard of; the observer, which hears every robot,
tells where it stopped (``{prefix}/bodies``).
"""

from __future__ import annotations

import subprocess
import threading
import time

import numpy as np
import pytest
from helpers_proc import EXAMPLES, ROOT, end_process, swarm_cmd, wait_until

from swarm.core.drive import reference_point_of
from swarm.core.tick import stop_tick
from swarm.mission.scenario import initial_poses, load_scenario
from swarm.net.ports import free_port, wait_for_port
from swarm.net.zenoh_bus import Bus
from swarm.nodes.bodies import BODY_GRACE_S, GoneTracker
from swarm.nodes.robot import cell_of
from swarm.wire import abstract_msg, encode_brief, goal_msg, keys, robot_state_msg


def test_a_robot_is_a_body_once_gone_for_the_grace_with_the_hub_up_as_long():
    g = GoneTracker(grace_s=2.0)
    assert g.bodies(0.0) == []
    g.hub(True, 0.0)
    g.token(1, False, 1.0)
    g.token(2, False, 1.5)
    assert g.gone(1) and g.bodies(2.9) == []
    assert g.bodies(3.0) == [1] and g.bodies(3.6) == [1, 2]
    g.token(2, True, 3.7)  # back: not a body
    assert g.bodies(4.0) == [1] and not g.gone(2)
    # the hub restarts: every token goes at once, and comes back a second later
    g.hub(False, 5.0)
    for rid in (2, 3, 4):
        g.token(rid, False, 5.0)
    assert g.bodies(6.0) == []  # no hub
    g.hub(True, 7.0)
    for rid in (2, 3):
        g.token(rid, True, 7.8)
    assert g.hub_up_for(8.5) == pytest.approx(1.5)
    assert g.bodies(8.5) == []  # gone for 3.5 s, but the hub is up for only 1.5 s
    assert g.bodies(9.0) == [1, 4]  # 4 never came back



SCENARIO = EXAMPLES / "paper-4-robots.toml"
DEAD = 3  # the robot that dies before robot 0 starts


def _observer(connect: list[str]) -> subprocess.Popen:
    return subprocess.Popen(swarm_cmd("observer", str(SCENARIO), "--connect", connect[0]),
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _start_of_robot_0() -> tuple[float, float]:
    sc = load_scenario(SCENARIO)
    pose = initial_poses(sc, np.random.default_rng(sc.seed))[0]
    return reference_point_of(pose, sc.robot.offset_m)


def _publish_then_die(connect: list[str], p: tuple[float, float]) -> None:
    """A robot that holds a token and publishes a few states at ``p``, then is gone."""
    with Bus("swarm", connect=connect) as bus:
        bus.declare_alive("agent", DEAD)
        time.sleep(0.3)  # the token reaches the observer
        pose = (p[0] - 0.1, p[1], 0.0)  # axle 0.1 m behind P, heading +x
        for seq in range(1, 6):
            t_ns = time.time_ns()
            msg = robot_state_msg(DEAD, seq, t_ns, 0, pose, p, stop_tick("watchdog"), 0.1,
                                  0.1, -1.0, -1.0)
            bus.put(keys.robot_state("swarm", DEAD, cell_of(p, 1.0)), msg,
                    encode_brief(DEAD, 0, t_ns, p, (0.0, 0.0)))
            time.sleep(0.1)


@pytest.mark.slow
def test_a_robot_that_never_heard_a_dead_robot_keeps_clear_of_its_body():
    """And an observer restarted after the death learns of the body from the robots."""
    port = free_port()
    connect = [f"tcp/127.0.0.1:{port}"]
    procs: list[subprocess.Popen] = []
    stop = threading.Event()
    p0 = _start_of_robot_0()
    body = (p0[0] + 0.4, p0[1])  # inside robot 0's safety reach from its first tick
    bodies: list[dict] = []
    states: list[dict] = []
    try:
        procs.append(subprocess.Popen(swarm_cmd("hub", "--port", str(port)), cwd=ROOT,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        assert wait_for_port("127.0.0.1", port, 30.0), "the hub did not listen"
        procs.append(_observer(connect))
        with Bus("swarm", connect=connect) as bus:
            up: set[str] = set()
            bus.watch_alive("observer",
                            lambda ident, alive: (up.add if alive else up.discard)(ident))
            bus.subscribe(keys.bodies("swarm"), lambda k, m, t: bodies.append(m), "bodies")
            bus.subscribe(keys.one_robot_states("swarm", 0), lambda k, m, t: states.append(m),
                          "robot_state")
            assert wait_until(lambda: up, 30.0), "the observer did not come up"
            _publish_then_die(connect, body)
            died = time.monotonic()
            # the observer tells where it stopped, once it has been silent for the grace
            assert wait_until(lambda: any(b["id"] == DEAD for m in bodies for b in m["bodies"]),
                              BODY_GRACE_S + 10.0), "no bodies message"
            assert time.monotonic() - died >= BODY_GRACE_S - 0.2
            listed = next(b for m in bodies for b in m["bodies"] if b["id"] == DEAD)
            assert (listed["x"], listed["y"]) == pytest.approx(body)

            # robot 0 starts only now: no state of the dead robot will ever reach it.
            # This process stands in for the observer's abstract state (one robot makes
            # none) and the supervisor's goal, equal to it: the robot holds still.
            x = [p0[0], p0[1], 0.0, 0.5, 0.2]

            def world() -> None:
                seq = 0
                while not stop.wait(0.05):
                    seq += 1
                    t_ns = time.time_ns()
                    bus.put(keys.abstract("swarm", 0),
                            abstract_msg(0, seq, t_ns, x, [0, 1, 2, 3]))
                    bus.put(keys.goal("swarm", 0),
                            goal_msg(0, seq, t_ns, x, [1.0] * 5, 0, True))

            feeder = threading.Thread(target=world, daemon=True)
            feeder.start()
            procs.append(subprocess.Popen(
                swarm_cmd("agent", str(SCENARIO), "--id", "0", "--connect", connect[0],
                          "--scope", "cells"), cwd=ROOT,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            # it counts the body among its neighbours in range, and a safety row for it
            assert wait_until(lambda: any(m["mode"] == "run" and m["neighbours"] >= 1
                                          for m in states), 30.0), \
                (states[-1] if states else "robot 0 published nothing")
            seen = next(m for m in states if m["mode"] == "run" and m["neighbours"] >= 1)
            assert np.hypot(seen["p"][0] - body[0], seen["p"][1] - body[1]) < 0.6

            # a new observer never saw the dead robot: it asks the robots (robot 0 holds
            # the body) and tells of it again
            end_process(procs[1])
            assert wait_until(lambda: not up, 10.0)
            procs[1] = _observer(connect)
            assert wait_until(lambda: up, 30.0), "the new observer did not come up"
            bodies.clear()
            assert wait_until(lambda: any(b["id"] == DEAD for m in bodies for b in m["bodies"]),
                              BODY_GRACE_S + 10.0), "the new observer told of no body"
            listed = next(b for m in bodies for b in m["bodies"] if b["id"] == DEAD)
            assert (listed["x"], listed["y"]) == pytest.approx(body)
            stop.set()
            feeder.join(5.0)
    finally:
        stop.set()
        for proc in reversed(procs):
            end_process(proc)
