"""What the machine holds (launch/load.py): the overload verdict and the estimate of the
robots a machine holds, on fixed numbers (no timing); and, with real processes, that a
launch's robots run below its hub."""

from __future__ import annotations

import subprocess
import sys

import pytest
from helpers_proc import children_of, end_process, swarm_cmd, wait_until

from swarm.launch.load import (
    CPU_SHARE,
    MIN_TICKS,
    ON_TIME_MIN,
    RATE_MIN,
    LoadMeter,
    LoadSample,
    empty_summary,
    is_overloaded,
    robots_held,
    verdict,
    window_stats,
)

S = 1_000_000_000  # ns


def test_robots_held_is_cores_times_the_share_over_the_cost_of_the_rate():
    # 2 cores, 80 % of them, 1.6 ms of CPU (all processes) a robot tick, at 20 Hz:
    # 2 * 0.8 / (0.0016 * 20) = 50 robots
    assert CPU_SHARE == 0.8
    assert robots_held(2, 0.0016, 20.0) == 50
    assert robots_held(2, 0.0016, 10.0) == 100
    assert robots_held(4, 0.0016, 20.0, share=0.5) == 62  # floor(62.5)
    assert robots_held(2, 0.0017, 20.0) == 47  # floor(47.06)
    assert robots_held(2, None, 20.0) is None and robots_held(2, 0.0, 20.0) is None
    assert robots_held(2, 0.001, None) is None


def test_overloaded_when_ticks_are_late_or_the_rate_falls_short():
    assert not is_overloaded(0.99, 1.0)
    assert not is_overloaded(ON_TIME_MIN, RATE_MIN)  # at the limits: held
    assert is_overloaded(ON_TIME_MIN - 0.001, 1.0)  # late ticks
    assert is_overloaded(0.99, RATE_MIN - 0.001)  # the rate falls short
    assert is_overloaded(None, 0.5) and not is_overloaded(None, 0.95)
    assert is_overloaded(None, None) is None


def test_the_verdict_says_it_plainly():
    txt = verdict(True, 20.0, 6.1, 0.69, 640.0, 45)
    assert txt == ("OVERLOAD: robots tick at 6.1 Hz of 20 Hz asked (31 % late), states "
                   "640 ms old; this machine holds about 45 robots at 20 Hz")
    held = verdict(False, 10.0, 9.98, 0.991, 35.0, 120)
    assert held.startswith("rate held: robots tick at 10.0 Hz of 10 Hz asked (99.1 % on time)")
    assert verdict(True, 20.0, 6.1, 0.69, None, None) == \
        "OVERLOAD: robots tick at 6.1 Hz of 20 Hz asked (31 % late)"
    assert "too little" in verdict(None, 20.0, 6.1, 0.69, 1.0, 1)
    # the robots stopped, no neighbour state used: the age of their group states
    a, b = _samples(150, 6.0, 0.05, 5.0, 0.69, {}, {})
    st = window_stats(a, b, [], 2, abs_ages=[0.9, 0.9, 1.0])
    assert st.state_age_ms is None and st.abstract_age_ms["median"] == 900.0
    assert "(31 % late), group states 900 ms old" in st.verdict


def _samples(n_robots: int, rate_hz: float, period_s: float, secs: float,
             on_time: float, cpu_a: dict, cpu_b: dict) -> tuple[LoadSample, LoadSample]:
    """Two samples ``secs`` apart in which each robot ticked at ``rate_hz``."""
    ticks = round(rate_hz * secs)
    a = LoadSample(100.0, {i: (10, 50 * S, period_s) for i in range(n_robots)}, 1000, 1000,
                   cpu=cpu_a, machine=(1000, 0, 2000))
    timed = n_robots * ticks
    b = LoadSample(100.0 + secs, {i: (10 + ticks, 50 * S + int(secs * S), period_s)
                                  for i in range(n_robots)},
                   1000 + timed, 1000 + round(on_time * timed),
                   cpu=cpu_b, machine=(1010, 20, 3000), loadavg=150.0)
    return a, b


def test_window_stats_of_an_overloaded_machine():
    # 150 robots asked for 20 Hz, ticking at 6 Hz for 5 s (4500 ticks), 69 % on time; the
    # robots spent 9 s of CPU, the hub 2 s, the observer 0.25 s: 2.5 ms a robot tick in all
    a, b = _samples(150, 6.0, 0.05, 5.0, 0.69,
                    {"agent": 100.0, "hub": 10.0, "observer": 5.0},
                    {"agent": 109.0, "hub": 12.0, "observer": 5.25})
    st = window_stats(a, b, [0.6, 0.64, 0.7], n_cores=2)
    assert st.robots == 150 and st.robot_ticks == 4500
    assert st.requested_rate_hz == 20.0 and st.achieved_rate_hz == 6.0
    assert st.rate_ratio == 0.3 and st.ticks_on_time == 0.69
    assert st.state_age_ms == {"median": 640.0, "p99": pytest.approx(698.8, abs=0.1)}
    assert st.cpu_cores == {"agent": 1.8, "hub": 0.4, "observer": 0.05}
    assert st.cpu_per_robot_tick_ms == {"robots": 2.0, "all": 2.5}
    assert st.machine_busy == 0.99 and st.steal == 0.02 and st.loadavg_1m == 150.0
    assert st.other_cores == 0.0  # (ours, 2.25 cores, more than the 1.98 seen busy: 0)
    # 2 cores * 0.8 / (0.0025 s * 20 Hz) = 32
    assert st.robots_held == 32
    assert st.overloaded is True
    assert st.verdict == ("OVERLOAD: robots tick at 6.0 Hz of 20 Hz asked (31 % late), "
                          "states 640 ms old; this machine holds about 32 robots at 20 Hz")
    s = st.summary()
    assert s["hub_cpu"] == 0.4 and s["cores"] == 2 and s["overloaded"] is True
    assert s["verdict"] == st.verdict and s["window_s"] == 5.0
    assert set(s) == set(empty_summary(2))


def test_window_stats_of_a_machine_that_holds_the_rate():
    a, b = _samples(20, 20.0, 0.05, 5.0, 0.99, {"agent": 0.0, "hub": 0.0},
                    {"agent": 2.0, "hub": 0.5})
    st = window_stats(a, b, [0.03], n_cores=2)
    assert st.achieved_rate_hz == 20.0 and st.ticks_on_time == 0.99
    assert st.cpu_per_robot_tick_ms == {"robots": 1.0, "all": 1.25}
    assert st.robots_held == 64  # 2 * 0.8 / (0.00125 * 20)
    assert st.other_cores == 1.48  # 2 * 0.99 busy, 0.5 of it ours
    assert st.overloaded is False and st.verdict.startswith("rate held")


def test_too_little_to_judge():
    # fewer robot ticks than MIN_TICKS: no verdict either way
    a, b = _samples(1, 5.0, 0.05, 5.0, 0.5, {}, {})
    st = window_stats(a, b, [], n_cores=2)
    assert st.robot_ticks < MIN_TICKS and st.overloaded is None
    assert st.cpu_per_robot_tick_ms is None and st.robots_held is None
    e = empty_summary(2)
    assert e["overloaded"] is None and e["robots"] == 0 and "too little" in e["verdict"]


def test_the_rate_counts_the_robots_ticks_not_the_states_that_arrived():
    # robot 0 lost half of its states on the way: its seq still counts every tick
    a = LoadSample(0.0, {0: (0, 0, 0.1), 1: (0, 0, 0.1)})
    b = LoadSample(10.0, {0: (100, 10 * S, 0.1), 1: (50, 10 * S, 0.1), 2: (5, 10 * S, 0.1),
                          3: (0, 9 * S, 0.1)},
                   first={0: (0, 0), 1: (0, 0), 2: (0, 5 * S), 3: (0, 9 * S)})
    st = window_stats(a, b, None, n_cores=1)
    # robot 2 was first heard of after the earlier sample: its window starts at its first
    # state (5 ticks in 5 s); robot 3 has ticked once: no rate yet
    assert st.robots == 3 and st.robot_ticks == 155
    assert st.achieved_rate_hz == 5.0  # median of 10, 5 and 1
    assert st.requested_rate_hz == 10.0


def test_the_meter_counts_states_and_keeps_a_whole_run():
    meter = LoadMeter(n_cores=2)

    def state(rid: int, seq: int, t_s: float, dt: float) -> dict:
        return {"id": rid, "seq": seq, "t_ns": int(t_s * S), "period_s": 0.1, "dt_s": dt,
                "neighbours": 3, "age_neighbour_s": 0.05, "age_abstract_s": 0.2}

    meter.sample(0.0, {"agent": 0.0})
    meter.mark_start()
    for k in range(4):  # four samples 1 s apart, 10 robots at 10 Hz, one in ten late
        for seq in range(10 * k, 10 * k + 10):
            for rid in range(10):
                meter.on_state(state(rid, seq, seq * 0.1, 0.2 if seq % 10 == 0 else 0.1))
        meter.sample(1.0 + k, {"agent": 0.1 * (k + 1)})
    whole = meter.whole()
    assert whole is not None and whole.window_s == 3.0
    assert whole.robot_ticks == 300 and whole.achieved_rate_hz == 10.0
    assert whole.ticks_on_time == 0.9 and whole.overloaded is True
    assert whole.state_age_ms["median"] == pytest.approx(50.0, rel=0.02)
    assert whole.abstract_age_ms["median"] == pytest.approx(200.0, rel=0.02)
    assert whole.cpu_per_robot_tick_ms["robots"] == 1.0
    # the last sample at the stop: the monitor's later one is left out
    meter.sample(10.0, {"agent": 5.0})
    meter.final(4.5, {"agent": 0.45})
    assert [s.t_s for s in meter.samples] == [4.0, 4.5]
    assert meter.whole().window_s == 3.5 and meter.latest.window_s == 0.5


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="nice values per thread: Linux")
def test_a_launchs_robots_run_below_its_hub(tmp_path):
    from swarm.launch.launcher import ROBOT_IO_NICE, ROBOT_NICE
    from swarm.net.ports import free_port
    from swarm.net.sched import nice_of, thread_names

    proc = subprocess.Popen(
        swarm_cmd("launch", "paper-4-robots", "--headless", "--no-record", "--port",
                  str(free_port()), "--duration", "120", "-q"),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
    try:
        def cmdline(pid: int) -> list[str]:
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    return f.read().decode().split("\0")
            except OSError:
                return []

        def roles() -> dict[str, list[int]]:
            out: dict[str, list[int]] = {}
            for pid in children_of(proc.pid):
                argv = cmdline(pid)
                if "swarm" in argv:
                    role = argv[argv.index("swarm") + 1]
                    out.setdefault(role, []).append(pid)
            return out

        def zenoh_up() -> bool:
            r = roles()
            return len(r.get("agent", [])) == 4 and bool(r.get("hub")) and all(
                any(n.startswith("app-") for n in thread_names(p).values())
                for p in r["agent"])

        def nice(tid: int) -> int | None:  # (a thread may end meanwhile)
            try:
                return nice_of(tid)
            except OSError:
                return None

        assert wait_until(zenoh_up, 90.0), roles()
        r = roles()
        hub = nice_of(r["hub"][0])
        for role in ("observer", "supervisor"):
            assert nice_of(r[role][0]) == hub, role
        for pid in r["agent"]:
            loop = nice_of(pid)
            assert loop == min(19, hub + ROBOT_NICE), (pid, loop, hub)
            # every thread of the robot starts from its loop's value; Zenoh's, ROBOT_IO_NICE
            # more below once the robot has lowered them (at start, and every few seconds)
            assert wait_until(lambda p=pid, lp=loop: all(
                nice(t) in (None, *range(lp, 20)) for t in thread_names(p)) and all(
                nice(t) in (None, min(19, lp + ROBOT_IO_NICE))
                for t, n in thread_names(p).items()
                if n.partition("-")[0] in ("app", "rx", "tx", "acc", "net")
                and n.partition("-")[2].isdigit()), 30.0), pid
    finally:
        end_process(proc, grace_s=20.0)


def _launch(tmp_path, **kw):
    """A launch of paper-4-robots on a free port, run in this process: its summary."""
    import io

    from rich.console import Console

    from swarm.launch.launcher import LaunchOptions, run_launch
    from swarm.mission.scenario import load_scenario

    sc = load_scenario("paper-4-robots").with_overrides(duration_s=60.0)
    opts = LaunchOptions(scenario=sc, scenario_args=["paper-4-robots", "--duration", "60"],
                         headless=True, stop_when_converged=False, log_dir=tmp_path / "out",
                         **kw)
    return run_launch(opts, console=Console(file=io.StringIO()))


@pytest.mark.slow
def test_a_run_that_raises_still_sums_up_what_it_saw(tmp_path):
    from swarm.launch.launcher import launch_failed

    def sampler(launcher, elapsed: float) -> None:
        # once the robots have ticked for a while (a condition, not a time)
        with launcher.monitor.lock:
            load = launcher.monitor.load.latest
        if load is not None and load.robot_ticks >= 60:
            raise RuntimeError("boom in the run")

    s = _launch(tmp_path, sampler=sampler)
    assert s["stopped_because"] == "failed: RuntimeError: boom in the run"
    assert launch_failed(s)
    assert s["robots"] == 4 and s["agents_started"] == 4 and not s["crashed"]
    load = s["load"]
    assert load["robot_ticks"] > 0 and load["requested_rate_hz"] > 0
    assert load["cores"] >= 1 and "verdict" in load


@pytest.mark.slow
def test_a_start_that_loses_its_robots_still_sums_up(tmp_path):
    from swarm.launch.launcher import launch_failed

    s = _launch(tmp_path, extra_agent_args=["--no-such-option"])  # every robot exits 2
    assert s["stopped_because"] == "a process died during start-up"
    assert not launch_failed(s) and not s["converged"]  # (exit status 1: not converged)
    assert s["crashed"] and s["exit_codes"]["agent-0"] == 2
    assert set(s["load"]) >= {"overloaded", "verdict", "cores", "robots_held"}


def test_the_dashboard_says_overload_plainly():
    import io

    from rich.console import Console

    from swarm.launch.launcher import _dashboard, _Monitor
    from swarm.mission.scenario import load_scenario

    sc = load_scenario("paper-4-robots")
    mon = _Monitor(sc)
    a, b = _samples(150, 6.0, 0.05, 5.0, 0.69, {"agent": 0.0, "hub": 0.0},
                    {"agent": 9.0, "hub": 2.25})
    mon.load.latest = window_stats(a, b, [0.64], n_cores=2)
    out = io.StringIO()
    Console(file=out, width=300, color_system=None).print(_dashboard(mon, sc, 3.0))
    text = out.getvalue()
    assert "OVERLOAD: robots tick at 6.0 Hz of 20 Hz asked (31 % late), states 640 ms old; " \
           "this machine holds about 32 robots at 20 Hz" in text
    assert "hub 45 % of a core" in text


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc")
def test_a_robot_counts_its_cpu_from_its_first_state():
    import os

    meter = LoadMeter(n_cores=2)
    me = os.getpid()
    procs = [("agent", "0", me), ("hub", "0", me)]
    first = meter.cpu_by_role(procs)
    assert "agent" not in first and first["hub"] > 0  # robot 0 is still starting
    meter.on_state({"id": 0, "seq": 0, "t_ns": 0, "period_s": 0.1, "dt_s": 0.0,
                    "neighbours": 0, "age_neighbour_s": -1.0, "age_abstract_s": -1.0})
    then = meter.cpu_by_role(procs)
    assert then["agent"] == 0.0  # its start-up is not counted
    assert meter.cpu_by_role(procs)["agent"] >= 0.0


def test_a_monitor_that_reads_the_states_late_does_not_skew_the_cost_of_a_tick():
    # the samples are 5 s apart, but the monitor, behind, read only 1 s of the robots'
    # states in between (20 ticks each, at 20 Hz): the cost is the CPU rate over the tick
    # rate, 1 core / (50 robots * 20 Hz) = 1 ms
    a = LoadSample(0.0, {i: (10, 50 * S, 0.05) for i in range(50)}, cpu={"agent": 0.0})
    b = LoadSample(5.0, {i: (30, 51 * S, 0.05) for i in range(50)}, cpu={"agent": 5.0})
    st = window_stats(a, b, None, n_cores=2)
    assert st.robot_ticks == 1000 and st.achieved_rate_hz == 20.0
    assert st.cpu_per_robot_tick_ms == {"robots": 1.0, "all": 1.0}
    assert st.robots_held == 80  # 2 * 0.8 / (0.001 * 20)


def test_a_launch_that_failed_writes_prints_and_exits_1(tmp_path, monkeypatch, capsys):
    # the command line's side of a launch that fell apart (run_launch, stood in for here):
    # the summary is written with --json and printed, its verdict under the table, and
    # the exit status is 1 even for a run that had converged before it failed
    import json

    import swarm.launch.launcher as launcher
    from swarm.launch.cli import main

    load = {**empty_summary(2), "overloaded": True,
            "verdict": "OVERLOAD: robots tick at 6.1 Hz of 20 Hz asked (31 % late)"}
    monkeypatch.setattr(launcher, "run_launch", lambda opts: {
        "robots": 4, "converged": True, "collisions": 0, "crashed": [], "load": load,
        "stopped_because": "failed: RuntimeError: boom"})
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "s.json"
    assert main(["launch", "paper-4-robots", "--headless", "--no-record", "--json",
                 str(out), "-q"]) == 1
    s = json.loads(out.read_text())
    assert s["stopped_because"] == "failed: RuntimeError: boom" and s["load"] == load
    printed = capsys.readouterr().out
    assert "failed: RuntimeError: boom" in printed
    assert printed.count("OVERLOAD: robots tick at 6.1 Hz") == 1  # once: under the table
