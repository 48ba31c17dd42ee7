"""The neighbour brief on the bus: read from the attachment, the payload when there is
none, dropped and counted when bad (swarm/net/zenoh_bus.py, swarm/wire/brief.py)."""

from __future__ import annotations

import math
import subprocess
import threading
import time

import pytest
from helpers_proc import end_process, swarm_cmd, wait_until

from swarm.net.ports import free_port, wait_for_port
from swarm.net.zenoh_bus import Bus
from swarm.wire import BRIEF, SCHEMA_VERSION, encode_brief, keys

pytestmark = pytest.mark.slow


@pytest.fixture
def hub_endpoint():
    """A hub on a free port; its endpoint list.  Ended by its PID afterwards."""
    port = free_port()
    hub = subprocess.Popen(swarm_cmd("hub", "--port", str(port)), stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    try:
        assert wait_for_port("127.0.0.1", port, 20.0)
        yield [f"tcp/127.0.0.1:{port}"]
    finally:
        end_process(hub)


@pytest.mark.parametrize("reader", ["drain", "drain_briefs"])
def test_states_are_read_from_their_brief_or_else_their_payload(hub_endpoint, reader):
    """Both readers of a drained subscription: message dicts (``drain``) and the agents'
    plain fields (``drain_briefs``) keep and drop the same samples."""
    ep = hub_endpoint
    with Bus("t", connect=ep) as rx, Bus("t", connect=ep) as tx:
        got: dict[int, dict] = {}
        inbox = rx.subscribe_drained(keys.robot_states("t"), "robot_state_brief")

        def drain() -> None:
            if reader == "drain":
                inbox.drain(lambda _k, m, _t: got.__setitem__(m["id"], m))
            else:
                inbox.drain_briefs(lambda f: got.__setitem__(
                    f[0], {"id": f[0], "group": f[1], "t_ns": f[2], "p": [f[3], f[4]],
                           "u": [f[5], f[6]]}))

        def state(rid: int, p: list[float]) -> dict:
            return {"schema": SCHEMA_VERSION, "id": rid, "t_ns": time.time_ns(),
                    "group": 0, "p": p, "u": [0.0, 0.0]}

        # a handshake: publish until the subscription is seen to deliver
        assert wait_until(lambda: (tx.put(keys.robot_state("t", 9), state(9, [0.0, 0.0])),
                                   drain(), 9 in got)[-1], 20.0)
        bad_before = rx.invalid.total
        # 1: a payload that is not even msgpack, with a good brief: the brief is read
        tx.put_bytes(keys.robot_state("t", 1, (0, 0)), b"\xc1garbage",
                     encode_brief(1, 0, time.time_ns(), (1.5, -2.5), (0.1, 0.0)))
        # 2: a good payload with a NaN brief: dropped, not read from the payload
        tx.put(keys.robot_state("t", 2), state(2, [4.0, 4.0]),
               BRIEF.pack(SCHEMA_VERSION, 2, 0, 1, math.nan, 0.0, 0.0, 0.0))
        # 3: a good payload and no brief (a replayed log): the payload is read
        tx.put(keys.robot_state("t", 3), state(3, [7.0, 8.0]))
        # 4: a brief under another robot's key: dropped
        tx.put_bytes(keys.robot_state("t", 4), b"",
                     encode_brief(5, 0, time.time_ns(), (0.0, 0.0), (0.0, 0.0)))
        assert wait_until(lambda: (drain(), 3 in got and
                                   rx.invalid.total - bad_before >= 2)[-1], 20.0)
        assert got[1]["p"] == [1.5, -2.5] and got[1]["u"] == [0.1, 0.0]
        assert got[3]["p"] == [7.0, 8.0]
        assert 2 not in got and 4 not in got and 5 not in got
        assert rx.invalid.total - bad_before == 2
        assert rx.invalid.invalid["robot_state_brief"] >= 2


def test_a_direct_handler_runs_on_the_thread_that_read_the_sample(hub_endpoint):
    """direct=True: no hand-over to a Python thread of zenoh-python's own (one more
    wake-up per message on the latency path), the handler runs on Zenoh's receive
    thread; by default it is handed over."""
    ep = hub_endpoint
    with Bus("t", connect=ep) as rx, Bus("t", connect=ep) as tx:
        threads: dict[int, list[str]] = {1: [], 2: []}

        def handler(_k: str, m: dict, _t: int) -> None:
            tid = threading.get_native_id()
            with open(f"/proc/self/task/{tid}/comm") as f:
                threads[m["id"]].append(f.read().strip())

        rx.subscribe(keys.robot_state("t", 1), handler, "robot_state_brief", direct=True)
        rx.subscribe(keys.robot_state("t", 2), handler, "robot_state_brief")
        msg = {"schema": SCHEMA_VERSION, "t_ns": 0, "group": 0,
               "p": [0.0, 0.0], "u": [0.0, 0.0]}

        def send_both() -> bool:
            for rid in (1, 2):
                tx.put(keys.robot_state("t", rid), {**msg, "id": rid,
                                                    "t_ns": time.time_ns()})
            return bool(threads[1]) and bool(threads[2])

        assert wait_until(send_both, 20.0)
        # Zenoh names its receive runtime's workers rx-0, rx-1, ...
        assert all(name.startswith("rx-") for name in threads[1]), threads
        assert not any(name.startswith("rx-") for name in threads[2]), threads
