"""``--stall ID@T:DUR`` (a robot's process stopped for a while, then going on) and
``--cpu-load K`` (busy processes beside the robots): parsing, the twin's stall on the
in-memory bus, the launcher's busy processes (swarm/mission/faults.py,
swarm/sim/twin.py, swarm/net/memory.py, launch/launcher.py)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from helpers_proc import EXAMPLES, children_of, end_process, pid_running, swarm_cmd, wait_until

from swarm.launch.cli import build_parser, main
from swarm.launch.common import EXIT_INTERRUPTED, fault_plan
from swarm.launch.launcher import BUSY_CODE, Launcher, LaunchOptions
from swarm.log.summary import FAULT_KINDS, SummaryBuilder
from swarm.mission.faults import FaultError, TimedFault, parse_fault_args
from swarm.mission.scenario import EXAMPLES_DIR, load_scenario
from swarm.net.memory import MemoryBus
from swarm.net.ports import free_port
from swarm.nodes.base import Node, Put, Query, Subscription
from swarm.sim.twin import LEASE_S, run_twin
from swarm.wire import FAULT_EVENTS, check_key, event_msg, keys, validate

PAPER20 = EXAMPLES_DIR / "paper-20-robots.toml"
BUSY_MARK = b"swarm --cpu-load"


# -- parsing ---------------------------------------------------------------------------

def test_a_stall_is_a_stop_and_a_resume_and_leaves_the_robot_counted():
    plan = parse_fault_args(4, 1, stalls=["3@5:2.5", "1@0:1", "3@7.5:1"], drops=["0@4"])
    assert sorted(plan.timed) == plan.timed
    assert [(f.t_s, f.action, f.target) for f in plan.timed] == [
        (0, "stall-robot", 1), (1, "resume-robot", 1), (4, "drop", 0), (5, "stall-robot", 3),
        (7.5, "resume-robot", 3), (7.5, "stall-robot", 3), (8.5, "resume-robot", 3)]
    assert plan.describe()[:2] == ["stall robot 1 at 0 s", "resume robot 1 at 1 s"]
    # stalled robots come back: 4 robots, one dropped, three stalled, still allowed
    parse_fault_args(4, 1, stalls=["1@2:1", "2@2:1", "3@2:1"], drops=["0@1"])
    assert parse_fault_args(20, 1).cpu_load == 0
    plan = parse_fault_args(20, 1, cpu_load="3", latency="10")
    assert plan.cpu_load == 3
    assert plan.start_events() == [("net-fault", "all robots: latency 10+-0 ms"),
                                   ("cpu-load", "cpu-load: 3 busy processes")]
    assert parse_fault_args(20, 1, cpu_load="1").describe() == ["cpu-load: 1 busy process"]
    assert parse_fault_args(20, 1, cpu_load="0").describe() == []


BAD = [
    (["--stall", "3@5"], "--stall must be ID@T:DUR (got '3@5')"),
    (["--stall", "3:5:1"], "--stall must be ID@T:DUR (got '3:5:1')"),
    (["--stall", "4@5:1"], "--stall: robot id must be in 0..3, got '4'"),
    (["--stall", "x@5:1"], "--stall: robot id must be in 0..3, got 'x'"),
    (["--stall", "1@soon:1"], "--stall time: expected a number, got 'soon'"),
    (["--stall", "1@-1:1"], "--stall time: must be in [0, inf], got '-1'"),
    (["--stall", "1@2:0"], "--stall DUR: must be > 0 s, got '0'"),
    (["--stall", "1@2:-3"], "--stall DUR: must be in [0, inf], got '-3'"),
    (["--stall", "1@2:nan"], "--stall DUR: must be in [0, inf], got 'nan'"),
    (["--stall", "1@2:3", "--stall", "1@4:1"],
     "--stall: two stalls of robot 1 overlap (1@2:3 and 1@4:1)"),
    (["--freeze", "1@3", "--stall", "1@2:3"],
     "--stall 1@2:3: robot 1 is frozen at 3 s, before its stall ends"),
    (["--cpu-load", "65"], "--cpu-load: must be a whole number in 0..64, got '65'"),
    (["--cpu-load", "-1"], "--cpu-load: must be a whole number in 0..64, got '-1'"),
    (["--cpu-load", "two"], "--cpu-load: must be a whole number in 0..64, got 'two'"),
]


@pytest.mark.parametrize(("args", "message"), BAD)
@pytest.mark.parametrize("command", ["sim", "launch"])
def test_a_bad_stall_or_cpu_load_is_one_line_and_status_2(capsys, command, args, message):
    # (refused before anything starts: the launch opens no port and starts no process)
    assert main([command, "paper-4-robots", *args]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f"error: {message}"]


def test_the_twin_refuses_a_cpu_load(capsys):
    sc = load_scenario(EXAMPLES_DIR / "paper-4-robots.toml")
    with pytest.raises(FaultError, match="no meaning in the twin"):
        run_twin(sc, faults=parse_fault_args(sc.robots, sc.seed, cpu_load="2"))
    assert main(["sim", "paper-4-robots", "-q", "--cpu-load", "2"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "error: --cpu-load has no meaning in the twin: its nodes run in one process, on a "
        "simulated clock"]
    # no load is no fault: the twin runs
    assert main(["sim", "paper-4-robots", "-q", "--duration", "1", "--cpu-load", "0"]) in (0, 1)


#: One value of every option of the fault group (a new option without one fails below).
EXAMPLE_VALUES = {
    "--latency": ["50:20"], "--loss": ["0.05"], "--fault": ["1:latency=30,loss=0.1"],
    "--drop": ["2@3", "random:1@4"], "--freeze": ["3@4"], "--stall": ["1@2:3"],
    "--kill-observer": ["5:1"], "--kill-hub": ["6:2"], "--clock-skew": ["0:200"],
    "--cpu-load": ["2"],
}


def _fault_group_options(command: str) -> set[str]:
    sub = next(a for a in build_parser()._actions if getattr(a, "choices", None))
    p = sub.choices[command]
    group = next(g for g in p._action_groups if g.title.startswith("fault injection"))
    return {a.option_strings[0] for a in group._group_actions}


def test_every_fault_the_cli_takes_is_announced_and_counted_in_the_summary():
    """Each fault option's events, announced as the launcher and the twin announce them,
    are events the wire lets through on the fault key, and the summary counts every one
    of them in its ``faults``."""
    assert _fault_group_options("launch") == set(EXAMPLE_VALUES)
    assert _fault_group_options("sim") == set(EXAMPLE_VALUES)
    sc = load_scenario(EXAMPLES_DIR / "paper-4-robots.toml")
    key = keys.event("swarm", "fault")
    for option, values in EXAMPLE_VALUES.items():
        for value in values:
            args = build_parser().parse_args(["launch", "paper-4-robots", option, value])
            plan = fault_plan(args, sc)
            events = [event_msg(0, kind, text) for kind, text in plan.start_events()]
            events += [event_msg(round(f.t_s * 1e9), f.action, f.describe(),
                                 **({"robot": f.target} if f.target >= 0 else {}))
                       for f in plan.timed]
            assert events, option
            builder = SummaryBuilder(sc.robot.rho, sc.tolerance, sc.hold_s, 0)
            for m in events:
                assert m["kind"] in FAULT_KINDS and m["kind"] in FAULT_EVENTS, m
                check_key(validate(m, "event"), "event", key)
                builder.feed("event", m)
            s = builder.summary()
            assert s["faults"] == plan.describe(), option
            if option == "--stall":  # it comes back: neither dropped nor frozen
                assert s["dropped"] == [] and s["frozen"] == []


def test_sim_counts_every_fault_it_takes(tmp_path):
    out = tmp_path / "s.json"
    rc = main(["sim", "paper-20-robots", "-q", "--duration", "8", "--latency", "20:5",
               "--fault", "1:loss=0.1", "--drop", "2@3", "--freeze", "3@6", "--stall", "1@1:2",
               "--kill-observer", "4:1", "--json", str(out)])
    assert rc in (0, 1)
    s = json.loads(out.read_text())
    assert s["faults"] == [
        "all robots: latency 20+-5 ms", "robot 1: latency 20+-5 ms, loss 10%",
        "stall robot 1 at 1 s", "drop robot 2 at 3 s", "resume robot 1 at 3 s",
        "kill-observer at 4 s", "restart-observer at 5 s", "freeze robot 3 at 6 s"]
    assert s["dropped"] == [2] and s["frozen"] == [3]


def test_a_recorded_stall_is_read_back_marked_and_shown(tmp_path):
    """The log of a stalled run: the analysis's faults are the run's, the error figure
    marks the stall and its end, the replay dashboard says "stalled" until the resume."""
    from swarm.launch.logs_cli import ReplayView
    from swarm.log.analysis import analyze
    from swarm.log.figures import fault_marks
    from swarm.log.mcaplog import read_messages

    log, out = tmp_path / "run.mcap", tmp_path / "s.json"
    assert main(["sim", "paper-4-robots", "-q", "--duration", "5", "--stall", "1@1:2",
                 "--record", str(log), "--json", str(out)]) in (0, 1)
    run = json.loads(out.read_text())
    summary, traces = analyze(log)[:2]
    assert summary["faults"] == run["faults"] == ["stall robot 1 at 1 s",
                                                  "resume robot 1 at 3 s"]
    assert fault_marks(traces) == [(1.0, "stalled r1"), (3.0, "resumed r1")]
    view, seen = ReplayView(), []
    for _key, kind, m, _lt, _pt in read_messages(log, kinds=ReplayView.KINDS):
        view.feed(kind, m)
        seen.append(view.gone.get(1))
    assert "stalled" in seen and view.gone == {}


# -- the twin's stall ------------------------------------------------------------------

class _Listener(Node):
    def __init__(self, ident: int) -> None:
        super().__init__("listener", ident, watches=("agent",))
        self.got: list = []
        self.alive: list = []

    def subscriptions(self):
        return (Subscription("t/**", "event"),)

    def queryables(self):
        return {"t/ask": "event"}

    def on_message(self, kind, key, msg, recv_ns):
        self.got.append((msg["text"], recv_ns))

    def on_alive(self, role, ident, up, now_ns):
        self.alive.append((ident, up, now_ns))

    def on_query(self, key, request, now_ns):
        return event_msg(now_ns, "x", "here")


def _put(text: str) -> Put:
    return Put("t/a", event_msg(0, "x", text), "event")


def _ask(bus: MemoryBus, now_ns: int) -> list[dict]:
    return bus.query(None, Query(0, "t/ask", event_msg(0, "x", "?"), "event", 1.0), now_ns)


def test_a_suspended_node_gets_what_waited_and_its_token_lapses_and_comes_back():
    bus = MemoryBus()
    ep = bus.attach(_Listener(0), 0)
    other = bus.attach(Node("agent", 1), 0)
    watcher = bus.attach(_Listener(1), 0)
    node = ep.node
    bus.suspend(ep, 10, token_until_ns=100)
    bus.publish(None, _put("while away"), 20)
    assert _ask(bus, 30) == [event_msg(30, "x", "here")]  # the other one answers, only
    bus.detach(other, 50)  # a liveliness change it watches: held for it
    assert watcher.node.alive == [("1", True, 0), ("1", False, 50)]
    assert node.alive == [("1", True, 0)]
    assert bus.next_token_drop_ns() == 100
    bus.expire_tokens(99)
    assert bus.alive_now("listener", ["0"]) == {"0"}
    bus.expire_tokens(100)
    assert bus.alive_now("listener", ["0"]) == set()
    assert bus.next_token_drop_ns() is None
    bus.resume(ep, 150)
    assert node.alive == [("1", True, 0), ("1", False, 150)]
    assert bus.alive_now("listener", ["0"]) == {"0"}
    bus.publish(None, _put("after"), 160)
    bus.deliver(ep, 170)  # what was sent while it was away waited, in order
    assert node.got == [("while away", 170), ("after", 170)]
    assert len(_ask(bus, 180)) == 2
    # a short suspension: the token stays
    bus.suspend(ep, 200, token_until_ns=300)
    bus.resume(ep, 250)
    bus.expire_tokens(400)
    assert bus.alive_now("listener", ["0"]) == {"0"}
    # a node killed while suspended, its token lapsed: the token goes once, not twice
    bus.suspend(ep, 500, token_until_ns=510)
    bus.expire_tokens(510)
    bus.detach(ep, 520)
    assert bus._tokens[("listener", "0")] == 0
    # and one killed before its token lapsed: it goes now, and not again later
    ep2 = bus.attach(_Listener(2), 600)
    bus.suspend(ep2, 600, token_until_ns=700)
    bus.detach(ep2, 650)
    assert bus._tokens[("listener", "2")] == 0 and bus.next_token_drop_ns() is None
    bus.expire_tokens(800)
    assert bus._tokens[("listener", "2")] == 0


def _stalled_run(spec: str, rid: int):
    sc = load_scenario(PAPER20).with_overrides(duration_s=20.0)
    states: list[int] = []

    def sink(key: str, m: dict, recv_ns: int) -> None:
        if key.startswith(f"swarm/robot/{rid}/") and "pose" in m and m.get("id") == rid:
            states.append(m["t_ns"])

    tokens: list[tuple[bool, int]] = []
    orig = MemoryBus._token

    def token(bus, tok, up, now_ns):
        orig(bus, tok, up, now_ns)
        if tok == ("agent", str(rid)):
            tokens.append((bus._tokens[tok] > 0, now_ns))

    MemoryBus._token = token
    try:
        res = run_twin(sc, sink=sink, faults=parse_fault_args(sc.robots, sc.seed,
                                                              stalls=[spec]),
                       stop_when_converged=False)
    finally:
        MemoryBus._token = orig
    return res, states, tokens


def test_a_stalled_robot_is_silent_loses_its_token_and_comes_back_in_the_twin():
    res, states, tokens = _stalled_run("3@5:3", 3)
    s = res.summary
    t5, t8 = 5_000_000_000, 8_000_000_000
    assert states and not [t for t in states if t5 <= t < t8]  # no state during the stall
    assert min(t for t in states if t >= t8) == t8  # its next tick: at the resume
    assert len([t for t in states if t > t8]) > 50  # and it goes on (8 Hz)
    # its token: up at the start, gone once the 2 s lease ran out, back at the resume
    assert tokens == [(True, 0), (False, t5 + round(LEASE_S * 1e9)), (True, t8)]
    assert s["faults"] == ["stall robot 3 at 5 s", "resume robot 3 at 8 s"]
    assert s["dropped"] == [] and s["frozen"] == []
    assert s["collisions_true"] == 0 and s["collisions"] == 0
    # deterministic: the same run again
    again, states2, tokens2 = _stalled_run("3@5:3", 3)
    assert states2 == states and tokens2 == tokens
    assert (again.final_poses == res.final_poses).all()
    assert {k: v for k, v in again.summary.items() if k != "wall_time_s"} == \
        {k: v for k, v in s.items() if k != "wall_time_s"}


def test_a_short_stall_keeps_the_token():
    _, states, tokens = _stalled_run("3@5:1.5", 3)
    assert tokens == [(True, 0)]
    assert not [t for t in states if 5_000_000_000 <= t < 6_500_000_000]


# -- the launcher's busy processes -------------------------------------------------------

def _busy_children(pid: int) -> list[int]:
    out = []
    for k in children_of(pid):
        try:
            if BUSY_MARK in Path(f"/proc/{k}/cmdline").read_bytes():
                out.append(k)
        except OSError:
            pass
    return out


def test_the_launcher_ends_its_busy_processes_by_pid():
    launcher = Launcher(LaunchOptions(scenario=load_scenario("paper-4-robots"), scenario_args=[]))
    pids: list[int] = []
    try:
        pids = launcher.start_busy(2)
        assert len(set(pids)) == 2 and all(pid_running(p) for p in pids)
        assert sorted(_busy_children(os.getpid())) == sorted(pids)
        assert BUSY_MARK.decode() in BUSY_CODE
        launcher.stop_all(grace_s=1.0)
        assert launcher.busy == ()
        assert not any(pid_running(p) for p in pids)
        launcher.stop_all(grace_s=1.0)  # (twice: nothing left to end)
    finally:
        for p in launcher.busy:
            end_process(p)


def _launch(tmp_path: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        swarm_cmd("launch", str(EXAMPLES / "paper-4-robots.toml"), "--headless", "--no-record",
                  "--port", str(free_port()), "--json", str(tmp_path / "s.json"), *args),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)


def _end(proc: subprocess.Popen, pids: list[int]) -> None:
    end_process(proc)
    for p in pids:
        if pid_running(p):
            os.kill(p, signal.SIGKILL)


@pytest.mark.slow
def test_a_launch_with_a_cpu_load_and_a_stall_ends_its_busy_processes(tmp_path):
    proc = _launch(tmp_path, "--duration", "6", "--cpu-load", "1", "--stall", "1@2:1")
    busy: list[int] = []
    try:
        # started once the run starts (after every robot is alive), one of them
        assert wait_until(lambda: _busy_children(proc.pid), 90.0)
        busy = _busy_children(proc.pid)
        assert len(busy) == 1
        assert proc.wait(120) in (0, 1)
        assert not any(pid_running(p) for p in busy)
        s = json.loads((tmp_path / "s.json").read_text())
        assert s["faults"] == ["cpu-load: 1 busy process", "stall robot 1 at 2 s",
                               "resume robot 1 at 3 s"]
        assert s["dropped"] == [] and s["frozen"] == []
        assert s["crashed"] == [] and s["killed_at_stop"] == []
    finally:
        _end(proc, busy)


@pytest.mark.slow
def test_ctrl_c_ends_the_busy_processes(tmp_path):
    proc = _launch(tmp_path, "--duration", "120", "--cpu-load", "2")
    busy: list[int] = []
    try:
        assert wait_until(lambda: len(_busy_children(proc.pid)) == 2, 90.0)
        busy = _busy_children(proc.pid)
        os.kill(proc.pid, signal.SIGINT)
        assert proc.wait(60) == EXIT_INTERRUPTED
        assert not any(pid_running(p) for p in busy)
        s = json.loads((tmp_path / "s.json").read_text())
        assert s["stopped_because"] == "interrupted"
        assert s["faults"] == ["cpu-load: 2 busy processes"]
    finally:
        _end(proc, busy)


def test_a_busy_process_ends_when_its_launcher_is_gone(tmp_path):
    """A launcher killed by SIGKILL ends no child: the loop checks its parent."""
    code = ("import os, subprocess, sys\n"
            f"p = subprocess.Popen([sys.executable, '-c', {BUSY_CODE!r}, str(os.getpid())],\n"
            "                     stdout=subprocess.DEVNULL)\n"
            "print(p.pid, flush=True)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    pid = int(out.stdout.strip())
    try:
        assert wait_until(lambda: not pid_running(pid), 30.0)
    finally:
        if pid_running(pid):
            os.kill(pid, signal.SIGKILL)


def test_timed_faults_of_a_stall_sort_resume_before_a_new_stall():
    a = TimedFault(3.0, "stall-robot", 1)
    b = TimedFault(3.0, "resume-robot", 1)
    assert sorted([a, b]) == [b, a]
