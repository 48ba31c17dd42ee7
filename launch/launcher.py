"""``swarm launch``: start the hub, observer, supervisor and N agents, watch, stop.

Children are started with ``subprocess`` (fork + exec; the launcher opens its
own Zenoh session only after they are started and never forks after that
without exec).  Every child is ended by its PID on the way out: SIGTERM, then
SIGKILL after a grace period.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from swarm.core.abstraction import abstract_error
from swarm.core.tick import obstacle_edges
from swarm.launch.common import UsageError
from swarm.launch.load import SAMPLE_S as LOAD_SAMPLE_S
from swarm.launch.load import LoadMeter, LoadStats, empty_summary
from swarm.launch.report import ProgressLine, error_text, fault_status, robot_status
from swarm.log.summary import SummaryBuilder, stopped_because, truth_of
from swarm.mission.faults import FaultError, FaultPlan, TimedFault
from swarm.mission.scenario import Scenario, ScenarioError
from swarm.net.clock import WallClock
from swarm.net.errors import ZenohConfigError
from swarm.net.host import open_clocked
from swarm.net.ports import free_port, wait_for_port
from swarm.net.sched import lower_priority, nice_at_least, nice_of
from swarm.net.security import KeyDir, SecurityError
from swarm.net.signals import install_stop_handlers
from swarm.net.zenoh_bus import Bus, load_zenoh_config
from swarm.nodes.supervisor import START_TIMEOUT_S
from swarm.wire import event_msg, keys, kind_of_key

__all__ = ["LaunchOptions", "Launcher", "run_launch"]


@dataclass
class LaunchOptions:
    scenario: Scenario
    scenario_args: list[str]  # scenario path and overrides, passed on to every child
    port: int | None = None
    prefix: str = "swarm"
    headless: bool = False
    start_timeout_s: float = START_TIMEOUT_S
    extra_agent_args: list[str] = field(default_factory=list)
    log_dir: Path | None = None
    faults: FaultPlan = field(default_factory=FaultPlan)
    stop_when_converged: bool = True
    sampler: Callable[[Launcher, float], None] | None = None  # called ~4 Hz while running
    record: str | None = None  # MCAP file the recorder writes (None: no recorder)
    viewer: bool = True  # the recorder writes the viewer file beside the raw log
    live: tuple[str, int] | None = None  # (host, port) of the live Foxglove view
    probe_every: int = 5  # robots 0, K, 2K, ... are latency probes (swarm agent --latency-probe)
    secure: str | None = None  # key directory (swarm keys init): TLS, identities, ACL
    zenoh_config: str | None = None  # a user's Zenoh settings, for every process


@dataclass
class Child:
    role: str
    ident: str
    argv: list[str]
    proc: subprocess.Popen | None = None
    log: object | None = None
    log_path: Path | None = None
    killed_on_purpose: bool = False
    killed_at_stop: bool = False  # it did not end within the grace time after SIGTERM


#: The loop of a ``--cpu-load`` process (its argument: the launcher's PID): it takes a
#: core, and ends on its own once the launcher that started it is gone (a launcher killed
#: by SIGKILL ends no child).
BUSY_CODE = ("import os, sys  # swarm --cpu-load\n"
             "parent = int(sys.argv[1])\n"
             "while os.getppid() == parent:\n"
             "    for _ in range(1_000_000):\n"
             "        pass\n")


#: How many nice levels below the hub, the observer, the supervisor and the recorder the
#: robots run (Linux; swarm/net/sched.py).  The shared processes serve every robot: when
#: the machine holds fewer robots than were started, a starved hub lets the tokens' leases
#: run out and delays every state, and a starved observer or supervisor every group.  So
#: the robots wait first (docs/architecture.md, "Priorities and load").
ROBOT_NICE = 5
#: How many nice levels below its control loop a launched robot runs its Zenoh threads
#: (``swarm agent --io-nice``, relative to the loop), as a robot started alone does.
#: Measured past the machine's load (bench/bench_overload.py, docs/architecture.md,
#: "Priorities and load"): with 100 robots at 10 Hz on 2 cores, seeds 1-3, 5 below kept
#: 60-75 % of ticks on time and no pair closer than 0.512 m; level with the loop, 39-45 %,
#: and pairs 0.46-0.49 m apart in 2 of 4 launches.  Level with it, what the robots hear is
#: fresher at 150 robots and 20 Hz, but ticks on time matter more here.
ROBOT_IO_NICE = 5


class Launcher:
    """Owns the child processes of one launch."""

    #: The ``--cpu-load`` processes (:meth:`start_busy`), ended by :meth:`stop_busy`.
    busy: tuple[subprocess.Popen, ...] = ()

    def __init__(self, opts: LaunchOptions) -> None:
        self.opts = opts
        self.port = opts.port or free_port()
        self.keys = None if opts.secure is None else KeyDir.load(opts.secure)
        # the launcher's own session: its identity and the user's Zenoh settings
        self.identity = None if self.keys is None else self.keys.identity("launcher")
        self.zenoh_overrides = load_zenoh_config(opts.zenoh_config) if opts.zenoh_config \
            else None
        self.endpoint = f"{'tls' if self.keys else 'tcp'}/127.0.0.1:{self.port}"
        self.security: dict = {"mode": "plain"}  # what the probe found (a secure launch)
        self.children: list[Child] = []
        self._stopping = False
        self.monitor: _Monitor | None = None  # what run_launch learns from the bus

    # -- processes ------------------------------------------------------------------
    def _cmd(self, *args: str) -> list[str]:
        return [sys.executable, "-m", "swarm", *args]

    def spawn(self, role: str, ident: str, args: list[str]) -> Child:
        if role == "agent" and args[:1] == ["agent"]:
            # its Zenoh threads ROBOT_IO_NICE below its loop (a later --io-nice wins)
            args = [args[0], "--io-nice", str(ROBOT_IO_NICE), *args[1:]]
        child = Child(role, ident, self._cmd(*args))
        out = subprocess.DEVNULL
        if self.opts.log_dir is not None:
            self.opts.log_dir.mkdir(parents=True, exist_ok=True)
            # appended: a restarted observer or hub keeps its predecessor's output
            child.log_path = self.opts.log_dir / f"{role}-{ident}.log"
            child.log = open(child.log_path, "ab")  # noqa: SIM115
            out = child.log
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        child.proc = subprocess.Popen(child.argv, stdin=subprocess.DEVNULL, stdout=out,
                                      stderr=subprocess.STDOUT, env=env)
        if role == "agent":
            # The robots run ROBOT_NICE below the shared processes.  Popen returns once
            # the child has exec'd, before its interpreter has made a thread: each thread
            # it makes, Zenoh's among them, starts from this value (no preexec_fn: that
            # runs Python in a forked child, unsafe once the launcher has threads).
            lower_priority(ROBOT_NICE, child.proc.pid)
        self.children.append(child)
        return child

    def security_args(self) -> list[str]:
        """``--secure`` and ``--zenoh-config`` for a child."""
        out = [] if self.opts.secure is None else ["--secure", str(self.opts.secure)]
        return out + ([] if not self.opts.zenoh_config else
                      ["--zenoh-config", str(self.opts.zenoh_config)])

    def start_all(self) -> None:
        o = self.opts
        common = ["--connect", self.endpoint, "--prefix", o.prefix, *self.security_args()]
        self.spawn("hub", "0", ["hub", "--port", str(self.port), "--prefix", o.prefix,
                                *self.security_args()])
        if not wait_for_port("127.0.0.1", self.port, 15.0):
            raise RuntimeError(f"the hub did not listen on port {self.port} within 15 s")
        if self.keys is not None:  # before any other process: nobody else hears the probe
            from swarm.launch.probe import probe_rights

            self.security = probe_rights(self.endpoint, o.prefix, self.identity,
                                         overrides=self.zenoh_overrides)
        if o.record or o.live:
            from swarm.launch.recording import recorder_args, wait_for_recorder
            rec = self.spawn("recorder", "0", recorder_args(o.record, o.scenario, o.prefix, common,
                                                            viewer=o.viewer, live=o.live))
            wait_for_recorder(rec.proc, o.record, 15.0, live=o.live)
        self.spawn("observer", "0", ["observer", *o.scenario_args, *common])
        self.spawn("supervisor", "0", ["supervisor", *o.scenario_args, *common,
                                       "--start-timeout", str(o.start_timeout_s)])
        for i in range(o.scenario.robots):
            probe = ["--latency-probe"] if i % max(1, o.probe_every) == 0 else []
            skew = o.faults.skew_for(i)
            self.spawn("agent", str(i), ["agent", *o.scenario_args, "--id", str(i), *common,
                                         *o.faults.net_for(i).agent_args(), *probe,
                                         *(["--clock-skew", str(skew)] if skew else []),
                                         *o.extra_agent_args])
        # once more, now that every robot has started: one set just after its exec was
        # seen at the launcher's priority (1 launch in 4 of the SIGINT test)
        base = nice_of(threading.get_native_id()) if sys.platform.startswith("linux") else 0
        for c in self.children:
            if c.role == "agent" and c.proc is not None and c.proc.poll() is None:
                nice_at_least(base + ROBOT_NICE, c.proc.pid)

    def find(self, role: str, ident: str) -> Child | None:
        """The newest child of that role and id."""
        for c in reversed(self.children):
            if c.role == role and c.ident == ident:
                return c
        return None

    def signal_child(self, role: str, ident: str, sig: int) -> bool:
        c = self.find(role, ident)
        if c is None or c.proc is None or c.proc.poll() is not None:
            return False
        if sig in (signal.SIGKILL, signal.SIGSTOP):
            c.killed_on_purpose = True
        c.proc.send_signal(sig)
        if sig == signal.SIGKILL:
            c.proc.wait(5)
        return True

    def respawn(self, role: str, ident: str) -> Child | None:
        """Start a child again with the same command line (observer or hub restart)."""
        c = self.find(role, ident)
        if c is None:
            return None
        args = c.argv[3:]  # drop "python -m swarm.launch.cli"
        new = self.spawn(role, ident, args)
        if role == "hub":
            wait_for_port("127.0.0.1", self.port, 15.0)
        return new

    def pause_child(self, role: str, ident: str, pause: bool) -> bool:
        """SIGSTOP (``pause``) or SIGCONT a child: a stall, not an end on purpose as a
        freeze is (the child goes on; if it dies after, that is a crash)."""
        c = self.find(role, ident)
        if c is None or c.proc is None or c.proc.poll() is not None:
            return False
        try:
            c.proc.send_signal(signal.SIGSTOP if pause else signal.SIGCONT)
        except ProcessLookupError:
            return False
        return True

    def start_busy(self, k: int) -> list[int]:
        """Start ``k`` busy processes (``--cpu-load``), each a loop that takes a core, at
        the launcher's own priority (as another program of the machine would run); the
        PIDs of all of them."""
        procs = list(self.busy)
        try:
            for _ in range(k):
                procs.append(subprocess.Popen([sys.executable, "-c", BUSY_CODE,
                                               str(os.getpid())],
                                              stdin=subprocess.DEVNULL,
                                              stdout=subprocess.DEVNULL,
                                              stderr=subprocess.DEVNULL))
        finally:
            self.busy = tuple(procs)
        return [p.pid for p in procs]

    def stop_busy(self) -> None:
        """End the busy processes by PID: SIGKILL, then wait for each."""
        procs, self.busy = self.busy, ()
        for p in procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
        for p in procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=5)

    def agent_pids(self) -> list[int]:
        return [c.proc.pid for c in self.children if c.role == "agent" and c.proc]

    def dead_children(self) -> list[Child]:
        return [c for c in self.children if c.proc is not None and c.proc.poll() is not None]

    def stop_all(self, grace_s: float = 5.0) -> None:
        """End the busy processes, then SIGTERM every child (agents first, hub last),
        then SIGKILL what remains."""
        self._stopping = True
        self.stop_busy()
        for c in self.children:  # a frozen (SIGSTOPped) child must run to handle SIGTERM
            if c.proc is not None and c.proc.poll() is None:
                try:
                    c.proc.send_signal(signal.SIGCONT)
                except ProcessLookupError:
                    pass
        order = {"agent": 0, "supervisor": 1, "observer": 2, "recorder": 3, "hub": 4}
        ordered = sorted(self.children, key=lambda c: order.get(c.role, 5))
        for stage in sorted(set(order.get(c.role, 5) for c in ordered)):
            group = [c for c in ordered if order.get(c.role, 5) == stage]
            for c in group:
                if c.proc is not None and c.proc.poll() is None:
                    try:
                        c.proc.send_signal(signal.SIGTERM)
                    except ProcessLookupError:
                        pass
            end = time.monotonic() + grace_s
            for c in group:
                if c.proc is None:
                    continue
                try:
                    c.proc.wait(timeout=max(0.05, end - time.monotonic()))
                except subprocess.TimeoutExpired:
                    c.killed_at_stop = True
                    c.proc.kill()
                    c.proc.wait(timeout=5)
        for c in self.children:
            if c.log is not None:
                c.log.close()


def exit_report(children: list[Child]) -> dict:
    """How the children ended: ``crashed`` (ended on their own with an error, not killed
    on purpose by a fault), their ``exit_codes`` (negative: the signal), and
    ``killed_at_stop`` (still running 5 s after SIGTERM at the end)."""
    ended = [c for c in children if c.proc is not None and not c.killed_on_purpose]
    crashed = [c for c in ended if not c.killed_at_stop
               and c.proc.returncode not in (0, -signal.SIGTERM, None)]
    from swarm.launch.recording import tail_lines

    out = {"crashed": [f"{c.role}-{c.ident}" for c in crashed],
           "exit_codes": {f"{c.role}-{c.ident}": c.proc.returncode for c in crashed},
           "killed_at_stop": [f"{c.role}-{c.ident}" for c in ended if c.killed_at_stop]}
    tails = {f"{c.role}-{c.ident}": {"output": str(c.log_path), "last_lines":
                                     tail_lines(c.log_path)}
             for c in crashed if c.log_path is not None}
    if tails:
        out["crash_output"] = tails
    return out


class _Monitor:
    """What the launcher learns from the bus: the summary (:class:`SummaryBuilder`, fed
    from the start event on) and the dashboard's latest messages."""

    def __init__(self, sc: Scenario) -> None:
        self.sc = sc
        self.clock: WallClock = WallClock()  # the launcher's, on the swarm's time
        self.lock = threading.Lock()
        self.builder: SummaryBuilder | None = None
        self.pending: list[tuple[str, dict]] = []
        self.robots: dict[int, dict] = {}
        self.groups: dict[int, dict] = {}
        self.goals: dict[int, list[float]] = {}
        self.started = threading.Event()
        self.t0_ns = 0
        self.alive: set[str] = set()
        self.stalled: set[int] = set()  # groups whose L has stopped falling (stall events)
        self.gone: dict[int, str] = {}  # robots dropped or frozen: "dropped", "frozen"
        self.monitor_errors = 0  # messages the bookkeeping failed on (a bug if ever > 0)
        self.monitor_last_error = ""
        #: The t_ns of the launcher's stop event: what was sent later is not the run's (as
        #: ``swarm analyze`` reads the log, so that the two agree).
        self.stop_ns: int | None = None
        self.after_stop: set = set()  # robot ids and kinds heard from after the stop
        #: What the machine holds (launch/load.py): fed with every robot state of the run
        #: up to the stop, sampled by the monitor thread (:meth:`sample_load`).
        self.load = LoadMeter()
        #: The processes whose CPU the load counts, as (role, id, pid): set by the launch.
        self.processes: Callable[[], list[tuple[str, str, int]]] = list
        self._load_due = 0.0

    def sample_load(self, force: bool = False) -> None:
        """Sample the processes' CPU and the machine, at most every
        :data:`swarm.launch.load.SAMPLE_S` (``force``: now); cheap, a /proc read a
        process."""
        now = time.monotonic()
        if not force and now < self._load_due:
            return
        self._load_due = now + LOAD_SAMPLE_S
        cpu = self.load.cpu_by_role(self.processes())  # (outside the lock: file reads)
        with self.lock:
            self.load.sample(time.monotonic(), cpu)

    def load_now(self) -> LoadStats | None:
        """The load of the last few seconds (None before two samples)."""
        with self.lock:
            return self.load.latest

    def on_start(self, m: dict) -> None:
        """The supervisor's start event, heard on its own subscription (Zenoh's thread):
        the summary begins there even when the monitor's drain lags behind the traffic of
        an overloaded machine (its ring would drop the start first)."""
        with self.lock:
            self._begin(m)

    def _begin(self, m: dict) -> None:
        if self.builder is not None:
            return
        self.t0_ns = m["t_ns"]
        self.builder = SummaryBuilder(self.sc.robot.rho, self.sc.tolerance,
                                      self.sc.hold_s, self.t0_ns,
                                      obstacle_edges(self.sc.obstacles),
                                      truth_of(self.sc.estimator))
        for k, pm in self.pending:
            if pm["t_ns"] >= self.t0_ns:
                self.builder.feed(k, pm)
        self.pending.clear()
        self.started.set()
        self.load.mark_start()

    def on_message(self, key: str, m: dict, recv_ns: int) -> None:
        kind = kind_of_key(key)
        if kind is None:
            return
        with self.lock:
            if kind == "event" and m["kind"] == "start":
                self._begin(m)
            if kind == "robot_state":
                self.robots[m["id"]] = m
                if self.stop_ns is None or m["t_ns"] <= self.stop_ns:
                    self.load.on_state(m)
            elif kind == "abstract":
                self.groups[m["group"]] = m
            elif kind == "goal":
                self.goals[m["group"]] = m["x"]
            elif kind == "event":
                k = m["kind"]
                if k == "stall":
                    self.stalled.add(m.get("group", -1))
                elif k == "stall-end":
                    self.stalled.discard(m.get("group", -1))
                elif k in ("drop", "freeze", "stall-robot") and m.get("robot") is not None:
                    self.gone[m["robot"]] = fault_status(k)
                elif k == "resume-robot" and m.get("robot") is not None:
                    self.gone.pop(m["robot"], None)  # it runs again
            if self.stop_ns is not None and m["t_ns"] > self.stop_ns:
                # (sent after the stop: the run's messages of that sender are all in)
                self.after_stop.add(m["id"] if kind == "robot_state" else kind)
                return
            if self.builder is None:
                if kind in ("goal", "event", "members"):
                    self.pending.append((kind, m))
            elif m["t_ns"] >= self.t0_ns or kind == "event":
                self.builder.feed(kind, m)

    def on_alive(self, ident: str, up: bool) -> None:
        with self.lock:
            (self.alive.add if up else self.alive.discard)(ident)


def _dashboard(mon: _Monitor, sc: Scenario, elapsed: float):
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    gt = Table(title=f"{sc.name}: t = {elapsed:5.1f} s    groups: error x_des - x",
               title_justify="left")
    for col in ("group", "n", "err mu1 m", "err mu2 m", "err theta", "err s1 m2", "err s2 m2",
                "|err|", "state"):
        gt.add_column(col, justify="right")
    with mon.lock:
        groups = dict(mon.groups)
        goals = dict(mon.goals)
        robots = dict(mon.robots)
        stalled = set(mon.stalled)
        gone = dict(mon.gone)
    for g, m in sorted(groups.items()):
        if g in goals:
            e = abstract_error(np.asarray(goals[g]), np.asarray(m["x"]))
            gt.add_row(str(g), str(m["n"]), *(f"{v:+.3f}" for v in e),
                       f"{float(np.linalg.norm(e)):.3f}", "stalled" if g in stalled else "")
    rt = Table(title="robots", title_justify="left")
    for col in ("id", "rate Hz", "mode", "stuck s", "qp", "nbrs", "abs age ms"):
        rt.add_column(col, justify="right")
    now = mon.clock()
    for rid, m in sorted(robots.items())[:40]:
        rate = 1.0 / m["dt_s"] if m["dt_s"] > 0 else 0.0
        mode = robot_status(m, now, gone.get(rid))
        stuck = m.get("stuck_s", 0.0)
        rt.add_row(str(rid), f"{rate:5.1f}", mode, f"{stuck:4.1f}" if stuck else "",
                   m["qp"]["status"], str(m["neighbours"]),
                   f"{m['age_abstract_s'] * 1e3:5.0f}" if m["age_abstract_s"] >= 0 else "-")
    if len(robots) > 40:
        rt.caption = f"{len(robots) - 40} more robots not shown"
    load = mon.load_now()
    if load is None:
        return Group(gt, rt)
    # said plainly when the rate asked is not held (launch/load.py)
    return Group(gt, Text(load.line(), style="bold red" if load.overloaded else ""), rt)


def _inject(f: TimedFault, launcher: Launcher, bus: Bus, prefix: str, console) -> None:
    """Carry out one timed fault and publish it as an event (recorded like any message)."""
    details = {"robot": f.target} if f.target >= 0 else {}
    # publish before acting: after a hub kill nothing would get through
    bus.put(keys.event(prefix, "fault"), event_msg(bus.clock(), f.action, f.describe(),
                                                   **details))
    if f.action == "drop":
        launcher.signal_child("agent", str(f.target), signal.SIGKILL)
    elif f.action == "freeze":
        launcher.signal_child("agent", str(f.target), signal.SIGSTOP)
    elif f.action in ("stall-robot", "resume-robot"):
        launcher.pause_child("agent", str(f.target), f.action == "stall-robot")
    elif f.action in ("kill-observer", "kill-hub"):
        launcher.signal_child(f.action[5:], "0", signal.SIGKILL)
    elif f.action in ("restart-observer", "restart-hub"):
        launcher.respawn(f.action[8:], "0")
    logging.getLogger("swarm.launch").info("fault: %s", f.describe())


#: How much lower the launcher's bookkeeping runs than the launcher: not at all.  It is a
#: shared part like the hub: the summary needs every state of the run, and below the
#: robots (ROBOT_NICE) it fell so far behind on an overloaded machine that its ring
#: dropped the start, and the summary came out empty.
MONITOR_NICE = 0
#: How long the end of a run may spend on the monitor's backlog.
BACKLOG_S = 30.0


#: The part of the key of a robot's estimate message (swarm.wire.keys.robot_estimate).
ESTIMATE_PART = "/estimate"


def _monitor(inbox, mon: _Monitor, halt: threading.Event,
             render: Callable[[], None] | None = None) -> None:
    """Drain the launcher's subscription into the monitor a few times a second, and
    redraw the dashboard (``render``) after each drain, until ``halt``.

    It runs on a thread of its own at :data:`MONITOR_NICE` (the launcher's priority,
    above the robots': the summary's bookkeeping, a thousand robot states a second at
    N = 100, must keep up with the run, as the hub must).
    """
    lower_priority(MONITOR_NICE)
    while True:
        try:
            # the robots' estimate messages (consensus mode, 30 a second each) are for
            # their neighbours: their states carry the same estimate for the summary
            inbox.drain(mon.on_message, budget_s=0.5, skip=ESTIMATE_PART)
            mon.sample_load()  # (what the machine holds: launch/load.py)
            if render is not None:
                render()
        except Exception as exc:  # a bug in the bookkeeping: say so, keep monitoring
            mon.monitor_errors += 1
            mon.monitor_last_error = f"{type(exc).__name__}: {exc}"
        if halt.wait(0.25):
            return


def _load_summary(meter: LoadMeter, t_s: float, cpu: dict[str, float]) -> dict:
    """The summary's ``load`` (docs/summary.md): the whole run's, up to the stop (``t_s``,
    the processes' ``cpu`` then); the last window's if the run never started."""
    try:
        meter.final(t_s, cpu)
        stats = meter.whole() or meter.recent()
        return stats.summary() if stats is not None else empty_summary(meter.cores)
    except Exception as exc:  # (a bug: the rest of the summary must not be lost)
        return {**empty_summary(meter.cores), "error": f"{type(exc).__name__}: {exc}"}


def _clock_report(robots: dict[int, dict], faults: FaultPlan) -> dict:
    """The summary's ``clock``: the offsets the robots last reported (their swarm clock
    minus their own wall clock), the round trips those rest on, and ``error_ms``, the
    largest |offset + injected skew|: on one machine every process shares the kernel's
    clock, so the true offset of a robot is minus its skew."""
    offs = {rid: m["clock_offset_ms"] for rid, m in robots.items() if "clock_offset_ms" in m}
    if not offs:
        return {}
    errs = [abs(v + faults.skew_for(rid)) for rid, v in offs.items()]
    rtts = sorted(m["clock_rtt_ms"] for m in robots.values() if "clock_rtt_ms" in m)
    return {"robots": len(offs), "offset_ms_min": round(min(offs.values()), 3),
            "offset_ms_max": round(max(offs.values()), 3),
            "rtt_ms_median": round(rtts[len(rtts) // 2], 3) if rtts else None,
            "error_ms_max": round(max(errs), 3)}


def run_launch(opts: LaunchOptions, console=None) -> dict:
    """Run one launch to the end; returns the summary dict.

    The phases: start the processes and the launcher's own session (the monitor, the
    dashboard), wait for the run's start, run it (faults, the stop test, the progress
    line), stop it (the stop event, the monitor halted), drain what was still on its way,
    and report (the summary with what only the launcher knows).

    A launch that falls apart still returns the summary of what it saw, with its
    ``load``: a start that times out or loses a process (``stopped_because`` says so), or
    an exception while starting, running or stopping (``failed: TYPE: what``, logged
    with its traceback; :func:`launch_failed`).  Only the errors a command line tells in
    one line, raised before the launcher's session opened (:data:`_TOLD_AT_START`), are
    raised as they are."""
    from rich.console import Console

    console = console or Console(stderr=True)
    stop = threading.Event()
    restore_signals = install_stop_handlers(stop)
    run = _Run(opts, console, stop)
    try:
        try:
            summary = run.go()
        except Exception as exc:
            if run.bus is None and isinstance(exc, _TOLD_AT_START):
                raise  # (told in one line, exit status 2, as any start that cannot be)
            run.failed(exc)  # the launch fell apart: the summary of what it saw
            run.halt_monitor()  # (the monitor and the dashboard may still run)
            summary = run.summary()
    finally:
        run.halt_monitor()
        run.launcher.stop_all()
        restore_signals()
    return run.report(summary)


def launch_failed(summary: dict) -> bool:
    """The launch fell apart (an exception, :func:`run_launch`): its exit status is 1."""
    return str(summary.get("stopped_because", "")).startswith("failed")


#: Errors the command line tells in one line (exit status 2) when they stop a launch
#: before its session opens: a key, a refused hub, a Zenoh setting, a bad option.
_TOLD_AT_START = (ConnectionError, SecurityError, ZenohConfigError, ScenarioError, FaultError,
                  UsageError)


class _Run:
    """One launch's state between its phases (:func:`run_launch`)."""

    def __init__(self, opts: LaunchOptions, console, stop: threading.Event) -> None:
        self.opts, self.sc, self.console, self.stop = opts, opts.scenario, console, stop
        self.launcher = Launcher(opts)
        # (a sampler reads it: the robots' latest states)
        self.mon = self.launcher.monitor = _Monitor(self.sc)
        self.wall0 = time.monotonic()
        self.reason = "duration"
        self.clock_report: dict = {}
        self.line = ProgressLine()
        self.dashboard = None  # rich's Live, unless headless
        self.t_run_at: list[float] = []  # when the run began (the dashboard's clock)
        self.bus: Bus | None = None  # the launcher's session, once open (watch)
        self.halt: threading.Event | None = None  # halts the monitor thread
        self.failure: str | None = None  # what made the launch fall apart (failed)
        self.cpu_at_stop: tuple[float, dict[str, float]] | None = None  # (the load's)
        # the processes whose CPU the load counts (launch/load.py)
        self.mon.processes = lambda: [(c.role, c.ident, c.proc.pid)
                                      for c in list(self.launcher.children)
                                      if c.proc is not None]

    def go(self) -> dict:
        """Start, run, stop and drain; the summary (:func:`run_launch`).  An exception in
        the run, or in the stop, still stops the run and drains it: the summary says
        ``failed: ...``."""
        opts = self.opts
        self.launcher.start_all()
        if opts.live is not None:
            self.console.print(f"live view: open ws://{opts.live[0]}:{opts.live[1]} in "
                               "Foxglove or Lichtblick", highlight=False)
        bus, clock, sync = open_clocked(opts.prefix, [self.launcher.endpoint],
                                        self.launcher.identity, self.launcher.zenoh_overrides)
        self.mon.clock = clock
        with contextlib.closing(bus):
            self.watch(bus, clock)
            reason = "duration"  # (what the stop event says if the run is interrupted)
            try:
                reason = self.await_start() or self.run()
            except Exception as exc:  # the run fell apart: stopped, drained, summed all the same
                reason = self.failed(exc)
            finally:
                # the processes' CPU at the stop, for the load (the ticks: up to the stop)
                self.cpu_at_stop = (time.monotonic(),
                                    self.mon.load.cpu_by_role(self.mon.processes()))
                self.stop_run(reason)
            self.drain()
            summary = self.summary()
            sync.stop()
        return summary

    def failed(self, exc: BaseException) -> str:
        """An exception made the launch fall apart: logged with its traceback; the reason
        the summary gives (``failed: TYPE: what``), the first one if there were several."""
        text = " ".join(f"{type(exc).__name__}: {exc}".split())
        logging.getLogger("swarm.launch").error("the launch failed: %s", text, exc_info=exc)
        if self.failure is None:
            self.failure = f"failed: {text}"
        self.reason = self.failure
        return self.failure

    def halt_monitor(self) -> None:
        """Halt the monitor thread and close the dashboard (idempotent)."""
        if self.halt is not None and not self.halt.is_set():
            self.line.done()
            self.halt.set()
            self.monitor.join(5.0)
        if self.dashboard is not None:
            with contextlib.suppress(Exception):
                self.dashboard.stop()
            self.dashboard = None

    # -- start ----------------------------------------------------------------------
    def watch(self, bus, clock) -> None:
        """The launcher's subscriptions, the monitor thread and the dashboard."""
        opts, mon = self.opts, self.mon
        self.bus, self.clock = bus, clock
        # the monitor drains its queue a few times a second: no wake-up per message
        self.inbox = bus.subscribe_drained(keys.everything(opts.prefix), None, capacity=1 << 17)
        # the start of the run, seen at once: the monitor, at its lower priority, can lag
        # behind the traffic of a saturated machine, and the wait for the start must not
        self.start_seen = threading.Event()
        bus.subscribe(keys.event(opts.prefix, "start"),
                      lambda _k, m, _t: (mon.on_start(m), self.start_seen.set()), "event")
        bus.watch_alive("agent", mon.on_alive)
        self.halt = threading.Event()
        render = None
        if not opts.headless:
            from rich.live import Live

            # drawn by the monitor thread, at its lower priority, not by rich's own
            self.dashboard = Live(console=self.console, auto_refresh=False, transient=False)
            self.dashboard.start()
            render = self._render
        self.monitor = threading.Thread(target=_monitor, args=(self.inbox, mon, self.halt,
                                                                render),
                                        name="monitor", daemon=True)
        self.monitor.start()

    def _render(self) -> None:
        if self.t_run_at:
            self.dashboard.update(_dashboard(self.mon, self.sc,
                                             time.monotonic() - self.t_run_at[0]),
                                  refresh=True)

    def await_start(self) -> str | None:
        """Wait for the supervisor's start; the reason the launch ends instead, or None."""
        t0 = time.monotonic()
        while not (self.start_seen.wait(0.1) or self.mon.started.is_set()):
            if self.stop.is_set():
                return "interrupted"
            if self.launcher.dead_children():
                return "a process died during start-up"
            if time.monotonic() - t0 > self.opts.start_timeout_s + 15:
                return "start-up timed out"
            if self.opts.headless:
                with self.mon.lock:
                    n = len(self.mon.alive)
                    load = self.mon.load.latest
                # (a start too big for the machine: said as the run's progress says it)
                self.line.show(f"starting: {n}/{self.sc.robots} robots alive"
                               + (f"  {load.verdict}" if load is not None and load.overloaded
                                  else ""))
        return None

    # -- run ------------------------------------------------------------------------
    def run(self) -> str:
        """Run until converged (if asked), the duration, or a stop; returns the reason."""
        opts, mon, sc = self.opts, self.mon, self.sc
        t_run = time.monotonic()
        self.t_run_at.append(t_run)
        for kind, text in opts.faults.start_events():  # recorded with the run
            self.bus.put(keys.event(opts.prefix, "fault"),
                         event_msg(self.clock(), kind, text))
        schedule = list(opts.faults.timed)
        try:
            # the CPU load, from the start (every robot is alive: it did not slow their
            # start-up) to the end of the run, however it ends (stop_all too ends it)
            if opts.faults.cpu_load:
                pids = self.launcher.start_busy(opts.faults.cpu_load)
                logging.getLogger("swarm.launch").info("cpu-load: busy processes %s", pids)
            while True:
                if self.stop.wait(0.25):
                    return "interrupted"
                elapsed = time.monotonic() - t_run
                with mon.lock:
                    done = mon.builder is not None and mon.builder.converged()
                if opts.sampler is not None:
                    opts.sampler(self.launcher, elapsed)
                if done and opts.stop_when_converged:
                    return "converged"
                if elapsed >= sc.duration_s:
                    return "duration"
                while schedule and schedule[0].t_s <= elapsed:
                    _inject(schedule.pop(0), self.launcher, self.bus, opts.prefix,
                            self.console)
                if self.dashboard is None:  # (else the monitor thread draws the dashboard)
                    self._progress(elapsed)
        finally:
            self.launcher.stop_busy()

    def _progress(self, elapsed: float) -> None:
        mon = self.mon
        with mon.lock:
            gid = max(mon.groups, default=None)
            g = mon.groups.get(gid)
            goal = mon.goals.get(gid)
            n = len(mon.alive)
            stalled = bool(mon.stalled)
            load = mon.load.latest
        txt = "waiting for the abstract state"
        if g is not None and goal is not None:
            txt = error_text(abstract_error(np.asarray(goal), np.asarray(g["x"])))
        # the rate asked not held: said plainly (launch/load.py)
        self.line.show(f"t={elapsed:6.1f} s  {n} robots  {txt}"
                       + ("  STALLED" if stalled else "")
                       + (f"  {load.verdict}" if load is not None and load.overloaded else ""))

    # -- stop -----------------------------------------------------------------------
    def stop_run(self, reason: str) -> None:
        """The end of the run, recorded like any message (an analysis of the log stops
        here, before the processes are ended one by one); the monitor halted."""
        self.reason = reason
        self.line.done()
        t_stop = self.clock()
        with self.mon.lock:
            self.mon.stop_ns = t_stop
        self.bus.put(keys.event(self.opts.prefix, "stop"),
                     event_msg(t_stop, "stop", f"launcher stopping: {reason}"))
        self.halt.set()
        self.monitor.join(5.0)
        if self.dashboard is not None:
            self.dashboard.stop()

    def drain(self) -> None:
        """What arrived since the last look, and what was still on its way at the stop:
        each sender's messages come in order, so once every live robot's state, an
        abstract state and a goal sent after the stop are in, so is the run."""
        mon = self.mon
        # first the backlog of a monitor that fell behind (an overloaded machine: the
        # summary must see every state of the run), then what is still on its way
        backlog_end = time.monotonic() + BACKLOG_S
        while self.inbox.drain(mon.on_message, budget_s=2.0) and \
                time.monotonic() < backlog_end:
            pass
        end_wait = time.monotonic() + 1.0
        while True:
            self.inbox.drain(mon.on_message, budget_s=2.0)
            with mon.lock:
                alive_ids = {int(i) for i in mon.alive if i.isdigit()}
                done = alive_ids <= mon.after_stop and {"abstract", "goal"} <= mon.after_stop
            if done or time.monotonic() >= end_wait:
                return
            time.sleep(0.02)

    # -- report ---------------------------------------------------------------------
    def summary(self) -> dict:
        """The monitor's summary of the messages, with what the launcher dropped and what
        the machine held (``load``).  After a failure too: what was seen (or, if even the
        summary fails, the same keys, all empty)."""
        mon, sc, bus = self.mon, self.sc, self.bus
        # the load's last sample: the CPU read at the stop, or now if the run fell apart
        t_cpu = self.cpu_at_stop or (time.monotonic(), mon.load.cpu_by_role(mon.processes()))
        with mon.lock:
            builder = mon.builder
            if builder is None:  # the run never started: the same keys, all empty
                builder = SummaryBuilder(sc.robot.rho, sc.tolerance, sc.hold_s, time.time_ns())
            try:
                summary = builder.summary()
            except Exception as exc:  # (a bug: say so, and keep what the launcher knows)
                self.failed(exc)
                summary = SummaryBuilder(sc.robot.rho, sc.tolerance, sc.hold_s,
                                         time.time_ns()).summary()
            summary["load"] = _load_summary(mon.load, *t_cpu)
            if bus is not None and bus.invalid.total:  # what the launcher itself dropped
                by = summary.setdefault("messages_invalid_by", {})
                by["launcher"] = bus.invalid.total
                by["launcher_last"] = bus.invalid.last_error
                summary["messages_invalid"] = summary.get("messages_invalid", 0) + \
                    bus.invalid.total
            if mon.monitor_errors:
                summary["monitor_errors"] = {"count": mon.monitor_errors,
                                             "last": mon.monitor_last_error}
            self.clock_report = _clock_report(mon.robots, self.opts.faults)
        return summary

    def report(self, summary: dict) -> dict:
        """What only the launcher knows: its processes, why it stopped, its files."""
        opts, launcher, sc = self.opts, self.launcher, self.sc
        summary["agents_started"] = len(set(launcher.agent_pids()))
        summary.update(exit_report(launcher.children))
        summary["stopped_because"] = stopped_because(self.reason, summary)
        summary["security"] = launcher.security
        if self.clock_report:
            summary["clock"] = self.clock_report
        if opts.record:
            summary["record"] = opts.record
            if opts.viewer:
                from swarm.log.viewer import viewer_path_for

                summary["viewer"] = viewer_path_for(opts.record)
        if opts.log_dir is not None:
            summary["output"] = str(opts.log_dir)
        if opts.live is not None:
            summary["live_view"] = f"ws://{opts.live[0]}:{opts.live[1]}"
        summary["wall_time_s"] = round(time.monotonic() - self.wall0, 3)
        summary["port"] = launcher.port
        summary["seed"] = sc.seed
        summary["scenario"] = sc.name
        t = summary.get("time_to_converge_s")
        if t is not None and not math.isfinite(t):
            summary["time_to_converge_s"] = None
        return summary


