"""One clock for the swarm (docs/security.md, "One clock"): the NTP-style estimate against
a real hub, a hub that takes its clock from the hub it links to, and a swarm whose robots'
wall clocks are 300 ms off, which must behave as one whose clocks are right."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from helpers_proc import EXAMPLES, end_process, launch_summary, swarm_cmd

from swarm.mission.faults import FaultError, parse_fault_args
from swarm.net.clock import MAX_RTT_S, ClockSample, ClockSync, WallClock, best_offset
from swarm.net.ports import free_port, wait_for_port
from swarm.net.zenoh_bus import Bus


def test_the_estimate_keeps_the_shortest_round_trip():
    samples = [ClockSample(0, 1_000_600, 1000), ClockSample(0, 1_000_150, 200),
               ClockSample(0, 1_000_900, 3000)]
    best = best_offset(samples)
    assert best.rtt == 200 and best.offset == 1_000_050
    assert best_offset([]) is None


def test_a_skewed_clock_is_brought_onto_the_swarms_time():
    truth = 0  # the "hub" below reads the kernel's wall clock, like a hub on this machine
    clock = WallClock(skew_ns=-300_000_000)
    import time

    assert clock.offset_ns == 0 and abs(clock.local() - time.time_ns() + 300_000_000) < 5e6
    calls = []

    def sample(c: WallClock, _timeout: float) -> ClockSample:
        t1 = c.local()
        hub = time.time_ns() + truth
        t4 = c.local()
        calls.append(t4 - t1)
        return ClockSample(t1, hub, t4)


    sync = ClockSync(clock, sample, samples=4)
    best = sync.estimate()
    assert len(calls) == 4 and sync.synced
    assert abs(clock.offset_ns - 300_000_000) <= best.rtt // 2 + 50_000
    assert abs(clock() - time.time_ns()) < 1_000_000
    # a round whose best round trip is too long (a loaded moment) changes nothing
    slow = ClockSync(clock, lambda c, t: ClockSample(c.local(), 0, c.local() + int(
        2 * MAX_RTT_S * 1e9)), samples=2)
    slow.synced = True
    before = clock.offset_ns
    assert slow.estimate() is None and clock.offset_ns == before


def test_a_busy_round_does_not_displace_a_better_one():
    """The filter keeps the best samples of recent rounds: a round of long round trips (a
    busy machine) is worse than an older round of short ones, unless that one is old."""
    clock = WallClock()
    rounds = iter([(200_000, 1_000_000), (8_000_000, 5_000_000)])  # (rtt, offset) per round

    def sample(c: WallClock, _t: float) -> ClockSample:
        rtt, off = current
        t1 = c.local()
        return ClockSample(t1, t1 + rtt // 2 + off, t1 + rtt)

    sync = ClockSync(clock, sample, samples=2)
    current = next(rounds)
    sync.estimate()
    assert clock.offset_ns == 1_000_000 and clock.rtt_ns == 200_000
    current = next(rounds)
    sync.estimate()
    assert clock.offset_ns == 1_000_000  # the busy round is worse than the earlier one
    # charged for its age, the earlier sample loses to the later one some minutes on
    sync._kept[0] = (sync._kept[0][0] - 600_000_000_000, sync._kept[0][1])
    sync.estimate()
    assert clock.offset_ns == 5_000_000


def test_clock_skew_options_parse_and_the_twin_refuses_them():
    plan = parse_fault_args(20, 1, clock_skew=["3:300", "random:4:250"])
    assert plan.skew_for(3) == 300.0
    drawn = {r: v for r, v in plan.clock_skew.items() if r != 3}
    assert len(drawn) == 4 and sorted(drawn.values()) == [-250.0, -250.0, 250.0, 250.0]
    assert parse_fault_args(20, 1, clock_skew=["random:4:250"]).clock_skew == \
        parse_fault_args(20, 1, clock_skew=["random:4:250"]).clock_skew  # from the seed
    assert parse_fault_args(20, 1, clock_skew=["2:-40.5"]).skew_for(2) == -40.5
    for bad in ("3", "x:3", "25:10", "random:0:3", "3:1e9"):
        with pytest.raises(FaultError, match="--clock-skew"):
            parse_fault_args(20, 1, clock_skew=[bad])
    r = subprocess.run(swarm_cmd("sim", "paper-4-robots", "--clock-skew", "1:300"),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert "no meaning in the twin" in r.stderr


def _hub(*args: str) -> tuple[subprocess.Popen, int]:
    port = free_port()
    proc = subprocess.Popen(swarm_cmd("hub", "--port", str(port), *args),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    assert wait_for_port("127.0.0.1", port, 15.0)
    return proc, port


def _estimate(port: int, skew_ns: int) -> tuple[int, int]:
    """(offset error, round trip) of a client with a skewed wall clock against a hub on
    this machine, whose true offset is minus the skew."""
    clock = WallClock(skew_ns=skew_ns)
    with Bus(connect=[f"tcp/127.0.0.1:{port}"]) as bus:
        sync = ClockSync(clock, bus.hub_time_sample)
        assert sync.wait_synced(10.0)
    return clock.offset_ns + skew_ns, clock.rtt_ns


def test_a_hubs_clock_gives_the_offset_to_within_half_a_round_trip():
    hub, port = _hub()
    try:
        errs, rtts = [], []
        for skew in (5_000_000_000, -300_000_000, 0):
            err, rtt = _estimate(port, skew)
            errs.append(err)
            rtts.append(rtt)
            # the hub read its clock between the send and the receive of the best query
            assert abs(err) <= rtt // 2 + 50_000, (skew, err, rtt)
        assert np.median(np.abs(errs)) < 1_000_000
    finally:
        end_process(hub)


def test_a_linked_hub_takes_its_clock_from_the_hub_it_connects_to():
    root, port_a = _hub()
    # hub B's own wall clock is 2 s off; linked to A it must answer with A's time
    linked, port_b = _hub("--connect", f"tcp/127.0.0.1:{port_a}", "--clock-skew", "2000")
    try:
        err, rtt = _estimate(port_b, 0)
        assert abs(err) < 5_000_000, (err, rtt)  # not 2 s: B is on A's clock
    finally:
        end_process(linked)
        end_process(root)


@pytest.mark.slow
def test_robots_with_wrong_clocks_behave_as_robots_with_right_ones(tmp_path):
    """A quarter of the robots 300 ms ahead or behind: the swarm converges without a
    collision, its latencies agree with an unskewed run's, and every robot's states carry
    times on the swarm's clock (the recorder's receive time minus t_ns is a network hop,
    not 300 ms).  The run is secure and recorded: the recording is the whole run."""
    from swarm.log.mcaplog import read_messages
    from swarm.net.security import create_key_dir

    kd = create_key_dir(tmp_path / "keys", robots=8)
    common = [str(EXAMPLES / "paper-20-robots.toml"), "-n", "8", "--duration", "60",
              "--secure", str(kd.path), "--probe-every", "2"]
    log = tmp_path / "skewed.mcap"
    rc, s = launch_summary(tmp_path, *common, "--record", str(log),
                           "--clock-skew", "0:300", "--clock-skew", "3:-300")
    rc0, s0 = launch_summary(tmp_path, *common, "--no-record")
    for run in (s, s0):
        assert run["converged"] and run["collisions"] == 0 and run["crashed"] == [], run
        assert run["security"]["ok"], run["security"]
    assert rc == 0 and rc0 == 0
    # the offsets the robots estimated undo the skews
    assert s["clock"]["robots"] == 8 and s["clock"]["error_ms_max"] < 5.0, s["clock"]
    assert s["clock"]["offset_ms_min"] < -290 and s["clock"]["offset_ms_max"] > 290
    for path in ("robot_to_observer", "observer_to_robot"):
        a, b = s["net_latency_ms"][path]["median"], s0["net_latency_ms"][path]["median"]
        assert abs(a - b) < 1.0, (path, a, b)
    # the recording is whole: every robot, the goals, abstract states, start and stop
    hops: dict[int, list[float]] = {}
    kinds: set[str] = set()
    events: set[str] = set()
    for _, kind, m, log_ns, _ in read_messages(log):
        kinds.add(kind)
        if kind == "robot_state":
            hops.setdefault(m["id"], []).append((log_ns - m["t_ns"]) * 1e-6)
        elif kind == "event":
            events.add(m["kind"])
    assert kinds >= {"robot_state", "abstract", "goal", "members", "event"}
    assert {"start", "stop", "net-fault"} <= events
    assert sorted(hops) == list(range(8))
    for rid, h in hops.items():  # without the common clock robots 0 and 3 show -300, +300
        assert 0 <= float(np.median(h)) < 20.0, (rid, float(np.median(h)))
    r = subprocess.run([sys.executable, "-m", "swarm", "analyze", str(log), "--json",
                        str(tmp_path / "a.json")], capture_output=True, timeout=120)
    assert r.returncode in (0, 1)
    import json

    a = json.loads((tmp_path / "a.json").read_text())
    assert a["converged"] and a["robots"] == 8
    assert abs(a["time_to_converge_s"] - s["time_to_converge_s"]) <= 0.1
