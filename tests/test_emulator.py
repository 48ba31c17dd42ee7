"""The asynchronous emulator: N agent processes over Zenoh on loopback."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers_proc import (
    EXAMPLES,
    children_of,
    end_process,
    launch_summary,
    pid_running,
    swarm_cmd,
    wait_until,
)

from swarm.launch.common import EXIT_INTERRUPTED
from swarm.net.ports import free_port
from swarm.net.sched import thread_names

pytestmark = pytest.mark.slow


def _launch(tmp_path, name: str, *extra: str) -> tuple[int, dict]:
    return launch_summary(tmp_path, str(EXAMPLES / f"{name}.toml"), "--no-record", *extra)


def test_four_robots_converge_as_separate_processes(tmp_path):
    # every robot receives every robot's state here; the other launches use the default
    # scope, cells
    rc, s = _launch(tmp_path, "paper-4-robots", "--duration", "60", "--scope", "all")
    assert s["scope"] == "all"
    assert s["converged"], s
    assert rc == 0
    assert s["collisions"] == 0
    assert s["min_separation_m"] >= 0.5
    # every robot published from its own OS process
    assert s["processes"] == 4
    assert s["agents_started"] == 4
    assert s["robots"] == 4
    assert s["crashed"] == []
    assert s["qp"]["ticks"] > 100
    # robot 0 is a latency probe (every 5th robot by default): the hop is timed, a
    # loopback hop of a millisecond or so, stamped on arrival (not at the robot's tick,
    # which would add half a period: 30 ms and more)
    lat = s["net_latency_ms"]["observer_to_robot"]
    assert 0 < lat["median"] < 15, lat
    # each tick's computation, as the robots measured it: more than nothing, well
    # within the shortest period (robots run at 8 to 15 Hz: 67 ms)
    assert 0 < s["tick_ms"]["median"] <= s["tick_ms"]["p99"] < 60


def test_a_profiled_launch_writes_where_each_robots_cpu_went(tmp_path, monkeypatch):
    """With SWARM_PROFILE_DIR set (bench/bench_emulator.py --only profile), every robot
    writes its profile at exit: its control ticks, the functions measured in them, and
    its threads, of which Zenoh's are the one runtime pool a robot asks for (app)."""
    from swarm.net.profile import PROFILE_ENV

    out = tmp_path / "profiles"
    monkeypatch.setenv(PROFILE_ENV, str(out))
    monkeypatch.setenv(PROFILE_ENV + "_WARMUP_S", "1")
    rc, s = _launch(tmp_path, "paper-4-robots", "--duration", "8")
    assert rc in (0, 1), s  # converged or not within 8 s: both write their profiles
    docs = [json.loads(f.read_text()) for f in out.glob("*.json")]
    assert len(docs) == 4
    for d in docs:
        f = d["functions"]
        steps = f["RobotNode.step"][1]
        assert steps > 20  # 8-15 Hz for several seconds
        assert f["control_tick"][1] + 5 >= steps  # (a stopped tick makes no control tick)
        assert f["SafetyQP.solve"][1] <= f["control_tick"][1]
        assert 0 < f["control_tick"][0] <= f["RobotNode.step"][0] <= d["main_thread_ns"]
        zenoh = {name.split("-")[0] for name in d["threads"]} - {"main", "python"}
        assert zenoh == {"app"}, d["threads"]


def test_only_latency_probes_time_the_abstract_state(tmp_path):
    from swarm.log.mcaplog import read_messages

    log = tmp_path / "run.mcap"
    rc, s = launch_summary(tmp_path, str(EXAMPLES / "paper-4-robots.toml"), "--record",
                           str(log), "--probe-every", "2", "--duration", "8")
    assert s["processes"] == 4 and s["crashed"] == []
    timed: dict[int, int] = {}
    for _, _kind, m, _, _ in read_messages(log, kinds={"robot_state"}):
        timed[m["id"]] = timed.get(m["id"], 0) + (m.get("lat_abstract_ms", -1.0) >= 0)
    assert set(timed) == {0, 1, 2, 3}
    assert timed[0] > 10 and timed[2] > 10  # probes: robots 0 and 2
    assert timed[1] == 0 and timed[3] == 0  # the others read it at their tick
    assert 0 < s["net_latency_ms"]["observer_to_robot"]["median"] < 15


def test_a_robot_state_is_its_body_at_the_moment_of_sending(tmp_path):
    """A state's pose is the body at its t_ns, the moment of sending, not at the start of
    the tick that computed it: from one state the next is the exact arc of the old
    command until the next tick and of the new one for the tick's computation
    (tick_ms).  Stamped at the start of the tick, each state would be off by v * tick_ms."""
    from swarm.core.drive import body_state_after
    from swarm.log.mcaplog import read_messages
    from swarm.mission.scenario import load_scenario

    log = tmp_path / "run.mcap"
    rc, s = launch_summary(tmp_path, str(EXAMPLES / "paper-4-robots.toml"), "--record",
                           str(log), "--duration", "8")
    assert s["processes"] == 4 and s["crashed"] == []
    off = load_scenario(EXAMPLES / "paper-4-robots.toml").robot.offset_m
    last: dict[int, dict] = {}
    errors, shifts = [], []
    for _, _kind, m, _, _ in read_messages(log, kinds={"robot_state"}):
        a = last.get(m["id"])
        last[m["id"]] = m
        if a is None or m["seq"] != a["seq"] + 1 or a["seq"] < 2:
            continue
        tick_s = m["tick_ms"] * 1e-3
        assert 0.0 <= tick_s < 0.5
        at_tick, _, _ = body_state_after(a["pose"], a["v_mps"], a["omega_radps"], off,
                                         (m["t_ns"] - a["t_ns"]) * 1e-9 - tick_s)
        pose, p, u = body_state_after(at_tick, m["v_mps"], m["omega_radps"], off, tick_s)
        errors.append(max(abs(pose[0] - m["pose"][0]), abs(pose[1] - m["pose"][1]),
                          abs(p[0] - m["p"][0]), abs(p[1] - m["p"][1]),
                          abs(u[0] - m["u"][0]), abs(u[1] - m["u"][1])))
        shifts.append(abs(m["v_mps"]) * tick_s)
    assert len(errors) > 100
    # two clock reads side by side per tick: now and then a preemption between them
    # (microseconds, at <= 0.3 m/s) is the whole error
    assert float(np.percentile(errors, 90)) < 2e-6
    assert float(np.median(errors)) < 5e-7
    # states stamped at the start of their tick would be off by this much, each
    assert float(np.median(shifts)) > 2e-5


def test_twenty_robots_converge_without_collision(tmp_path):
    rc, s = _launch(tmp_path, "paper-20-robots", "--duration", "80")
    # by default spatially scoped: each robot hears only the cells around it
    assert s["scope"] == "cells"
    assert s["converged"], s
    assert rc == 0
    assert s["collisions"] == 0
    assert s["processes"] == 20
    lo = s["achieved_rate_hz"]["min"]
    hi = s["achieved_rate_hz"]["max"]
    assert 7.0 <= lo < hi <= 16.0  # heterogeneous rates drawn from 8..15 Hz


def test_two_launches_on_different_ports_do_not_interfere(tmp_path):
    outs = [tmp_path / "a.json", tmp_path / "b.json"]
    procs = [subprocess.Popen(
        swarm_cmd("launch", str(EXAMPLES / "paper-4-robots.toml"), "--headless", "--no-record",
                  "--json", str(o), "--port", str(free_port()), "--seed", str(seed),
                  "--duration", "60"),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
        for o, seed in zip(outs, (1, 2), strict=True)]
    try:
        for p in procs:
            p.wait(240)
    finally:
        for p in procs:
            end_process(p)
    a, b = (json.loads(o.read_text()) for o in outs)
    # same prefix, different hubs: each saw only its own four robots
    assert a["robots"] == 4 and b["robots"] == 4
    assert a["processes"] == 4 and b["processes"] == 4
    # both drove their robots (whether four robots sort themselves out near the goal within
    # 60 s on a loaded machine is not what this test is about: see test_twin's convergence)
    assert a["qp"]["ticks"] > 100 and b["qp"]["ticks"] > 100
    assert a["collisions"] == 0 and b["collisions"] == 0
    assert a["port"] != b["port"]


def _nice(tid: int) -> int:
    """The nice value of a thread or process (Linux /proc stat, field 19)."""
    with open(f"/proc/{tid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[16])


def _thread_nices(pid: int) -> list[int]:
    out = []
    for t in thread_names(pid):
        try:
            out.append(_nice(t))
        except OSError:
            pass
    return out


def test_sigint_to_the_launcher_leaves_no_process_behind(tmp_path):
    proc = subprocess.Popen(
        swarm_cmd("launch", str(EXAMPLES / "paper-4-robots.toml"), "--headless", "--no-record",
                  "--port", str(free_port()), "--duration", "120", "--json",
                  str(tmp_path / "s.json")),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
    kids: list[int] = []
    try:
        # hub + observer + supervisor + 4 agents
        assert wait_until(lambda: len(children_of(proc.pid)) >= 7, 60.0), children_of(proc.pid)
        kids = children_of(proc.pid)
        assert all(pid_running(k) for k in kids)
        # the launcher's bookkeeping (its monitor thread) and the shared processes it
        # started keep the launcher's priority; the robots run ROBOT_NICE below them
        from swarm.launch.launcher import MONITOR_NICE, ROBOT_IO_NICE, ROBOT_NICE

        base = _nice(proc.pid)
        if base <= 9:
            assert MONITOR_NICE == 0
            assert wait_until(lambda: set(_thread_nices(proc.pid)) == {base}, 30.0), \
                _thread_nices(proc.pid)
            agents = [k for k in kids if b"agent" in Path(f"/proc/{k}/cmdline").read_bytes()]
            assert len(agents) == 4
            assert all(_nice(k) == base for k in kids if k not in agents), \
                [_nice(k) for k in kids]
            assert wait_until(lambda: all(_nice(a) == base + ROBOT_NICE for a in agents),
                              10.0), [_nice(a) for a in agents]
            base += ROBOT_NICE  # (a robot's control loop)
            # in each robot, Zenoh's workers (rx-0, tx-0, ...) run ROBOT_IO_NICE below its
            # control loop (its blocking threads come and go, and are lowered every 2 s)

            def zenoh_nices(pid: int) -> list[int]:
                return [_nice(t) for t, name in thread_names(pid).items()
                        if name in ("rx-0", "tx-0", "app-0", "net-0")]

            zenoh = base + ROBOT_IO_NICE
            assert wait_until(lambda: all(zenoh_nices(a) and set(zenoh_nices(a)) == {zenoh}
                                          for a in agents), 30.0), \
                [zenoh_nices(a) for a in agents]
        os.kill(proc.pid, signal.SIGINT)
        assert proc.wait(30) == EXIT_INTERRUPTED  # 130, as a shell reports Ctrl-C
        assert wait_until(lambda: not any(pid_running(k) for k in kids), 10.0)
        s = json.loads((tmp_path / "s.json").read_text())
        assert s["stopped_because"] == "interrupted"
    finally:
        end_process(proc)
        for k in kids:
            if pid_running(k):
                os.kill(k, signal.SIGKILL)


def test_the_dashboard_is_drawn_while_the_robots_run():
    """The monitor thread draws the dashboard (groups, robots, the run's clock) as the run
    goes, not only at the end, and its bookkeeping fails on no message."""
    import io

    from rich.console import Console

    from swarm.launch.launcher import LaunchOptions, run_launch
    from swarm.mission.scenario import load_scenario

    path = str(EXAMPLES / "paper-4-robots.toml")
    sc = load_scenario(path).with_overrides(duration_s=60.0)
    buf = io.StringIO()
    s = run_launch(LaunchOptions(scenario=sc, scenario_args=[path, "--duration", "60"]),
                   console=Console(file=buf, force_terminal=True, width=120))
    assert s["converged"], s
    assert "monitor_errors" not in s
    out = buf.getvalue()
    clocks = {float(t) for t in re.findall(r"paper-4-robots: t = +([0-9.]+) s", out)}
    assert len(clocks) >= 10  # redrawn a few times a second, with the time running
    assert max(clocks) >= 0.8 * s["time_to_converge_s"]
    assert "abs age ms" in out and "|err|" in out
