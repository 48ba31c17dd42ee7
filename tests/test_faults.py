"""Reliability suite: faults injected into the emulator, and hostile input on every key.

Run apart with ``pytest -m reliability``; it is part of the default run too.
"""

from __future__ import annotations

import json
import math
import subprocess
import threading
import time

import msgpack
import numpy as np
import pytest
from helpers_proc import EXAMPLES, end_process, launch_summary, swarm_cmd, wait_until

from swarm.log.mcaplog import read_messages
from swarm.mission.faults import FaultError, parse_fault_args
from swarm.net.ports import free_port, wait_for_port
from swarm.net.zenoh_bus import Bus
from swarm.wire import BRIEF, SCHEMA_VERSION, encode, encode_brief

pytestmark = pytest.mark.reliability


def _run(tmp_path, *args: str) -> tuple[int, dict]:
    # recorded: the fault events must be in the log
    return launch_summary(tmp_path, *args, "--record", str(tmp_path / "run.mcap"))


def test_parse_faults_and_refuse_bad_ones():
    plan = parse_fault_args(20, 1, latency="50:20", loss="0.05", drops=["random:5@8", "2@3"],
                            freezes=["4@5"], kill_observer=["10:2"], kill_hub=["20"])
    assert plan.default_net.latency_ms == 50 and plan.default_net.jitter_ms == 20
    drops = [f for f in plan.timed if f.action == "drop"]
    assert len({f.target for f in drops}) == 6  # random picks avoid the explicit one
    assert [f.action for f in plan.timed if f.action.endswith("observer")] == [
        "kill-observer", "restart-observer"]
    assert [f.t_s for f in plan.timed] == sorted(f.t_s for f in plan.timed)
    # the same seed picks the same robots
    again = parse_fault_args(20, 1, drops=["random:5@8"])
    assert [f.target for f in again.timed] == [f.target for f in drops if f.t_s == 8]
    for kw in ({"latency": "x"}, {"loss": "1.5"}, {"drops": ["30@1"]}, {"drops": ["3"]},
               {"faults": ["1:speed=3"]}, {"drops": ["random:18@1"]}):
        with pytest.raises(FaultError) as exc:
            parse_fault_args(20, 1, **kw)
        assert "\n" not in str(exc.value)


def test_latency_loss_and_dropped_robots(tmp_path):
    """50 +- 20 ms latency, 5 % loss and a quarter of the robots SIGKILLed mid-run."""
    rc, s = _run(tmp_path, str(EXAMPLES / "paper-20-robots.toml"), "--latency", "50:20",
                 "--loss", "0.05", "--drop", "random:5@6", "--duration", "90")
    assert s["collisions"] == 0, s["collision_pairs"]
    assert s["converged"], s
    assert rc == 0
    assert len(s["dropped"]) == 5
    # the observer removed each dead robot from the abstract state within 1 s
    assert set(s["drop_detected_s"]) == {str(i) for i in s["dropped"]}
    assert max(s["drop_detected_s"].values()) < 1.0
    assert s["groups"]["0"]["n"] == 15
    # the observer, stamping each state on arrival, saw the injected 50 +- 20 ms
    lat = s["net_latency_ms"]["robot_to_observer"]
    assert 45 <= lat["median"] <= 62, lat
    # some messages were really lost, none crashed anything
    assert s["messages_lost"] > 0
    assert s["crashed"] == []
    # every fault was published as an event and recorded
    events = [m for _, kind, m, _, _ in read_messages(s["record"], kinds={"event"})
              if m["kind"] == "drop"]
    assert sorted(m["robot"] for m in events) == sorted(s["dropped"])


def test_frozen_robot_lost_observer_and_hub_restart(tmp_path):
    rc, s = _run(tmp_path, str(EXAMPLES / "paper-20-robots.toml"), "--freeze", "3@4",
                 "--kill-observer", "6:2", "--kill-hub", "12:2", "--duration", "100")
    assert s["collisions"] == 0
    assert s["converged"], s
    assert rc == 0
    # robots stopped on the watchdog while the observer and then the hub were down
    assert s["qp"]["watchdog_stops"] > 0
    # the frozen robot is left out of the abstract state once its token has gone (a late
    # robot is never counted gone: only its lease, 2 s, tells a frozen one from a late
    # one, counted from what it last sent, up to a keep-alive, 0.5 s, before the freeze;
    # here the observer and then the hub may restart on top of it)
    assert "3" in s["drop_detected_s"] and s["drop_detected_s"]["3"] >= 1.5
    assert s["groups"]["0"]["n"] == 19
    assert s["crashed"] == []


def _hostile_payloads(rng: np.random.Generator, rid: int) -> list[bytes]:
    good_state = {"schema": SCHEMA_VERSION, "id": rid, "seq": 1, "t_ns": time.time_ns(),
                  "group": 0, "pose": [0.0, 0.0, 0.0], "p": [0.1, 0.0]}
    out = [bytes(rng.integers(0, 256, rng.integers(0, 200), dtype=np.uint8))
           for _ in range(5)]
    out += [b"", b"\xc1", msgpack.packb([1, 2, 3]), msgpack.packb("state"),
            msgpack.packb({"schema": 99, "id": rid}),
            encode({**good_state, "p": [math.nan, 0.0]}),
            encode({**good_state, "p": [math.inf, 1e308]}),
            encode({**good_state, "pose": "here"}),
            encode({"schema": SCHEMA_VERSION, "group": 0, "seq": 1, "t_ns": 1,
                    "x": [0, 0, 0, -1.0, 2.0], "n": 3, "members": [0, 1, 2]}),
            encode({"schema": SCHEMA_VERSION, "group": 0, "seq": 1, "t_ns": 1,
                    "x": [0, 0, 0, 1e300, float("nan")], "gains": [1] * 5, "index": 0,
                    "final": True}),
            msgpack.packb({"schema": SCHEMA_VERSION, 1: 2, "id": 2**64 - 1})]
    return out


def test_hostile_messages_on_every_key_are_dropped_and_counted(tmp_path):
    port = free_port()
    out = tmp_path / "s.json"
    proc = subprocess.Popen(
        swarm_cmd("launch", str(EXAMPLES / "paper-4-robots.toml"), "--headless", "--no-record",
                  "--json",
                  str(out), "--port", str(port), "--duration", "60"),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
    sent = 0
    try:
        assert wait_for_port("127.0.0.1", port, 30.0)
        alive: set[str] = set()
        lock = threading.Lock()

        def on_alive(ident: str, up: bool) -> None:
            with lock:
                (alive.add if up else alive.discard)(ident)

        with Bus("swarm", connect=[f"tcp/127.0.0.1:{port}"]) as bus:
            bus.watch_alive("agent", on_alive)
            assert wait_until(lambda: len(alive) == 4, 60.0)
            rng = np.random.default_rng(7)
            # robots hear the states of the cells around them (the four start in
            # [-1, 1]^2), the observer every robot's state
            keys = ["swarm/robot/1/state", "swarm/robot/77/state",
                    "swarm/robot/1/state/cell/0/0", "swarm/robot/1/state/cell/-1/-1",
                    "swarm/group/0/abstract",
                    "swarm/group/0/goal", "swarm/group/0/members", "swarm/event/start",
                    "swarm/group/5/abstract"]
            # a well-formed state published under another robot's key: spoofed, dropped
            spoof = encode({"schema": SCHEMA_VERSION, "id": 2, "seq": 1, "t_ns": time.time_ns()})
            end = time.monotonic() + 3.0
            while time.monotonic() < end:
                for key in keys:
                    for data in _hostile_payloads(rng, 1) + [spoof]:
                        bus.put_bytes(key, data)
                        sent += 1
                # robot states with a bad neighbour brief attached (what agents and the
                # observer read first): random bytes, NaN, another robot's id
                for att in (bytes(rng.integers(0, 256, 49, dtype=np.uint8)),
                            BRIEF.pack(SCHEMA_VERSION, 1, 0, 1, math.nan, 0.0, 0.0, 0.0),
                            encode_brief(2, 0, time.time_ns(), (0.0, 0.0), (0.0, 0.0))):
                    for key in ("swarm/robot/1/state", "swarm/robot/1/state/cell/0/0"):
                        bus.put_bytes(key, spoof, attachment=att)
                        sent += 1
                time.sleep(0.05)
        rc = proc.wait(180)
    finally:
        end_process(proc)
    s = json.loads(out.read_text())
    assert sent > 500
    assert s["crashed"] == []  # every process survived
    assert s["converged"] and s["collisions"] == 0 and rc == 0
    assert s["processes"] == 4 and s["robots"] == 4  # no spoofed robot was counted
    # every agent and the observer counted what it dropped
    assert s["messages_invalid"] >= sent
