"""How the launcher tells crashed children from ones it stopped (launch/launcher.py)."""

from __future__ import annotations

import subprocess
import sys

from helpers_proc import end_process

from swarm.launch.launcher import Child, Launcher, LaunchOptions, exit_report
from swarm.mission.scenario import load_scenario

CODE = {
    "exits-3": "import sys; sys.exit(3)",
    # ignores SIGTERM: the launcher must kill it at the end and say so
    "deaf": "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "print('ready', flush=True); time.sleep(60)",
    "polite": "import time; print('ready', flush=True); time.sleep(60)",
    "killed-by-fault": "import time; print('ready', flush=True); time.sleep(60)",
}


def test_crashes_stop_timeouts_and_clean_stops_are_told_apart():
    launcher = Launcher(LaunchOptions(scenario=load_scenario("paper-4-robots"), scenario_args=[]))
    try:
        for name, code in CODE.items():
            proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                                    stderr=subprocess.DEVNULL)
            launcher.children.append(Child("agent", name, [], proc))
        for c in launcher.children:
            if c.ident == "exits-3":
                c.proc.wait(30)
            else:  # handlers installed before any signal is sent
                assert c.proc.stdout.readline().strip() == b"ready"
        fault = launcher.children[-1]
        fault.killed_on_purpose = True  # as a drop fault marks it
        fault.proc.kill()
        fault.proc.wait(30)
        launcher.stop_all(grace_s=1.0)
        report = exit_report(launcher.children)
        assert report["crashed"] == ["agent-exits-3"]
        assert report["exit_codes"] == {"agent-exits-3": 3}
        assert report["killed_at_stop"] == ["agent-deaf"]
        assert all(c.proc.poll() is not None for c in launcher.children)
    finally:
        for c in launcher.children:
            end_process(c.proc)


def _paced(robots: int, monkeypatch):
    import threading

    import swarm.launch.launcher as launcher_mod

    sc = load_scenario("paper-20-robots").with_overrides(robots=robots)
    launcher = Launcher(LaunchOptions(scenario=sc, scenario_args=["paper-20-robots"]))
    spawned: list[str] = []
    monkeypatch.setattr(launcher, "spawn", lambda role, ident, args: spawned.append(ident))
    monkeypatch.setattr(launcher_mod, "starting_at_once", lambda: 4)
    alive = [0]
    stop = threading.Event()
    t = threading.Thread(target=launcher.start_agents, args=(lambda: alive[0], stop))
    t.start()
    return spawned, alive, stop, t


def test_robots_start_in_waves_counted_by_their_tokens(monkeypatch):
    import time

    spawned, alive, stop, t = _paced(10, monkeypatch)
    try:
        deadline = time.monotonic() + 5
        while len(spawned) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)  # (no more may come while none of the four is up)
        assert spawned == ["0", "1", "2", "3"]
        alive[0] = 3  # three of them up: three more may start
        while len(spawned) < 7 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)
        assert spawned == [str(i) for i in range(7)]
        alive[0] = 10
        t.join(5)
        assert spawned == [str(i) for i in range(10)] and not t.is_alive()
    finally:
        stop.set()
        t.join(5)


def test_a_wave_that_never_comes_up_does_not_hold_the_start(monkeypatch):
    import time

    import swarm.launch.launcher as launcher_mod

    monkeypatch.setattr(launcher_mod, "WAVE_STALL_S", 0.3)
    t0 = time.monotonic()
    spawned, _alive, stop, t = _paced(9, monkeypatch)
    t.join(10)  # no robot ever comes up: a wave of four every 0.3 s
    stop.set()
    assert not t.is_alive() and len(spawned) == 9
    assert time.monotonic() - t0 >= 0.6  # waves, not all at once


def test_the_start_timeout_grows_with_the_robots():
    from swarm.launch.launcher import START_PER_ROBOT_S, start_timeout_for
    from swarm.nodes.supervisor import START_TIMEOUT_S

    sc = load_scenario("paper-20-robots")
    small = LaunchOptions(scenario=sc, scenario_args=[])
    big = LaunchOptions(scenario=sc.with_overrides(robots=200), scenario_args=[])
    assert start_timeout_for(big) - start_timeout_for(small) == 180 * START_PER_ROBOT_S
    assert start_timeout_for(small) > START_TIMEOUT_S
    given = LaunchOptions(scenario=sc, scenario_args=[], start_timeout_s=7.0)
    assert start_timeout_for(given) == 7.0
