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

from agents.agent import cell_of
from observer.observer import BODY_GRACE_S
from swarm.bus import Bus, free_port, wait_for_port
from swarm.drive import reference_point_of
from swarm.scenario import initial_poses, load_scenario
from swarm.tick import stop_tick
from swarm.wire import SCHEMA_VERSION, encode_brief, keys, robot_state_msg

pytestmark = pytest.mark.slow

SCENARIO = EXAMPLES / "paper-4-robots.toml"
DEAD = 3  # the robot that dies before robot 0 starts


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


def test_a_robot_that_never_heard_a_dead_robot_keeps_clear_of_its_body():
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
        procs.append(subprocess.Popen(
            swarm_cmd("observer", str(SCENARIO), "--connect", connect[0]), cwd=ROOT,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        with Bus("swarm", connect=connect) as bus:
            up: set[str] = set()
            bus.watch_alive("observer", lambda ident, alive: up.add(ident) if alive else None)
            bus.subscribe(keys.bodies("swarm"), lambda k, m, t: bodies.append(m), "bodies")
            bus.subscribe("swarm/robot/0/state/**", lambda k, m, t: states.append(m),
                          "robot_state")
            assert wait_until(lambda: up, 30.0), "the observer did not come up"
            _publish_then_die(connect, body)
            died = time.monotonic()
            # the observer tells where it stopped, once it has been silent for the grace
            assert wait_until(lambda: any(b[0] == DEAD for m in bodies for b in m["bodies"]),
                              BODY_GRACE_S + 10.0), "no bodies message"
            assert time.monotonic() - died >= BODY_GRACE_S - 0.2
            listed = next(b for m in bodies for b in m["bodies"] if b[0] == DEAD)
            assert listed[1:3] == pytest.approx(body)

            # robot 0 starts only now: no state of the dead robot will ever reach it.
            # This process stands in for the observer's abstract state (one robot makes
            # none) and the supervisor's goal, equal to it: the robot holds still.
            x = [p0[0], p0[1], 0.0, 0.5, 0.2]

            def world() -> None:
                seq = 0
                while not stop.wait(0.05):
                    seq += 1
                    t_ns = time.time_ns()
                    bus.put(keys.abstract("swarm", 0), {
                        "schema": SCHEMA_VERSION, "group": 0, "seq": seq, "t_ns": t_ns,
                        "x": x, "n": 4, "members": [0, 1, 2, 3]})
                    bus.put(keys.goal("swarm", 0), {
                        "schema": SCHEMA_VERSION, "group": 0, "seq": seq, "t_ns": t_ns,
                        "x": x, "gains": [1.0] * 5, "index": 0, "final": True})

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
            stop.set()
            feeder.join(5.0)
    finally:
        stop.set()
        for proc in reversed(procs):
            end_process(proc)
