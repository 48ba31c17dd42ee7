"""Helpers for swarms over several hubs: the README's two-machine recipe, on loopback or in
two network namespaces joined by a veth pair, and a watcher that says when such a swarm
(started without the launcher) has converged.

Also a script, so that the watcher can run inside a namespace:

    ip netns exec NS python tests/helpers_hubs.py watch SCENARIO --connect EP [--secure DIR]
        [--prefix P] [--timeout S] [-n N]

prints the summary as JSON on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def swarm(*args: str, ns: str | None = None) -> list[str]:
    cmd = [sys.executable, "-m", "swarm", *args]
    return (["ip", "netns", "exec", ns] if ns else []) + cmd


def spawn(cmd: list[str], log_dir: Path, name: str) -> subprocess.Popen:
    log = open(log_dir / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                            env=env)
    proc._log = log  # type: ignore[attr-defined]
    return proc


def stop_all(procs: list[subprocess.Popen]) -> None:
    """SIGTERM every process we started (robots first, hubs last), then SIGKILL."""
    from helpers_proc import end_process

    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        end_process(p, grace_s=5.0)
        p._log.close()  # type: ignore[attr-defined]


# --- network namespaces --------------------------------------------------------------------

@dataclass
class Machines:
    """Two network namespaces joined by a veth pair: machine A at ``addr_a``, B at
    ``addr_b``."""

    ns_a: str
    ns_b: str
    addr_a: str
    addr_b: str


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)


def netns_unavailable() -> str | None:
    """Why namespaces cannot be made here (None: they can)."""
    if shutil.which("ip") is None:
        return "no 'ip' command (iproute2)"
    if os.geteuid() != 0:
        return "not root: network namespaces need CAP_SYS_ADMIN"
    probe = f"sw17p{os.getpid() % 100000}"
    r = _ip("netns", "add", probe)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    _ip("netns", "del", probe)
    return None


@contextmanager
def two_machines(tag: str = "") -> Iterator[Machines]:
    """Make two namespaces joined by a veth pair (10.x.y.1 and .2 /24, loopback up in
    each); remove them, and every process in them, on the way out."""
    k = os.getpid() % 10000
    a, b = f"sw{k}a{tag}", f"sw{k}b{tag}"
    va, vb = f"v{k}a{tag}"[:15], f"v{k}b{tag}"[:15]
    net = f"10.{177 + (k % 50)}.{k % 250}"
    addr_a, addr_b = f"{net}.1", f"{net}.2"
    made: list[str] = []
    try:
        for ns in (a, b):
            r = _ip("netns", "add", ns)
            if r.returncode != 0:
                raise RuntimeError(f"ip netns add {ns}: {r.stderr.strip()}")
            made.append(ns)
        steps = [("link", "add", va, "type", "veth", "peer", "name", vb),
                 ("link", "set", va, "netns", a), ("link", "set", vb, "netns", b),
                 ("-n", a, "addr", "add", f"{addr_a}/24", "dev", va),
                 ("-n", b, "addr", "add", f"{addr_b}/24", "dev", vb),
                 ("-n", a, "link", "set", va, "up"), ("-n", b, "link", "set", vb, "up"),
                 ("-n", a, "link", "set", "lo", "up"), ("-n", b, "link", "set", "lo", "up")]
        for s in steps:
            r = _ip(*s)
            if r.returncode != 0:
                raise RuntimeError(f"ip {' '.join(s)}: {r.stderr.strip()}")
        yield Machines(a, b, addr_a, addr_b)
    finally:
        for ns in made:
            pids = _ip("netns", "pids", ns).stdout.split()
            for pid in pids:  # only processes this test started run in its namespaces
                try:
                    os.kill(int(pid), 9)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", ns)
        _ip("link", "del", va)  # gone with its namespace, normally


# --- the recipe ------------------------------------------------------------------------------

def _wait_log(path: Path, text: str, deadline_s: float, proc: subprocess.Popen) -> None:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise RuntimeError(f"{path.name}: exited with {proc.returncode}: "
                               f"{path.read_text(errors='replace')[-500:]}")
        time.sleep(0.05)
    raise RuntimeError(f"{path.name}: no {text!r} within {deadline_s} s")


def run_two_hubs(log_dir: Path, keys: str | None, scenario: str, robots: int, on_b: list[int],
                 machines: Machines | None = None, timeout_s: float = 120.0,
                 extra: list[str] | None = None, skew_b_ms: float = 0.0) -> dict:
    """The README's two-machine recipe: hub A with the observer, the supervisor and the
    robots not in ``on_b``; hub B linked to A (``swarm hub --connect``) with the robots of
    ``on_b``, each process connected to its own machine's hub.  With ``machines`` A and B
    are two network namespaces, else two hubs on this machine's loopback.  ``on_b`` empty:
    one hub, every process on A (the reference run).  ``skew_b_ms``: hub B's own wall
    clock is that far off (it must take A's).  Returns the watcher's summary."""
    proto = "tls" if keys else "tcp"
    sec = ["--secure", keys] if keys else []
    ns_a = machines.ns_a if machines else None
    ns_b = machines.ns_b if machines else None
    from swarm.net.ports import free_port

    port_a = free_port()
    port_b = port_a if machines else free_port()  # two namespaces: the same port on each
    host = "0.0.0.0" if machines else "127.0.0.1"
    up_a = f"{proto}/{machines.addr_a if machines else '127.0.0.1'}:{port_a}"
    procs: list[subprocess.Popen] = []
    sc = [scenario, "-n", str(robots), *(extra or [])]
    try:
        hub_a = spawn(swarm("hub", "--host", host, "--port", str(port_a), *sec, ns=ns_a),
                      log_dir, "hub-a")
        procs.append(hub_a)
        _wait_log(log_dir / "hub-a.log", "listening on", 20.0, hub_a)
        if on_b:
            hub_b = spawn(swarm("hub", "--host", host, "--port", str(port_b), *sec,
                                "--hub-id", "1", "--connect", up_a, "--clock-skew",
                                str(skew_b_ms), ns=ns_b), log_dir, "hub-b")
            procs.append(hub_b)
            _wait_log(log_dir / "hub-b.log", "listening on", 20.0, hub_b)
        ep_a = f"{proto}/127.0.0.1:{port_a}"
        ep_b = f"{proto}/127.0.0.1:{port_b}"
        watcher_cmd = [sys.executable, str(Path(__file__).resolve()), "watch", scenario,
                       "-n", str(robots), "--connect", ep_a, "--timeout", str(timeout_s),
                       *sec]
        if ns_a:
            watcher_cmd = ["ip", "netns", "exec", ns_a, *watcher_cmd]
        wlog = open(log_dir / "watcher.log", "wb")  # noqa: SIM115 - closed by stop_all
        watcher = subprocess.Popen(watcher_cmd, stdout=subprocess.PIPE, stderr=wlog)
        watcher._log = wlog  # type: ignore[attr-defined]
        procs.append(watcher)
        # subscribed before anything can start the run
        _wait_log(log_dir / "watcher.log", "watching", 20.0, watcher)
        for role in ("observer", "supervisor"):
            procs.append(spawn(swarm(role, *sc, "--connect", ep_a, *sec, ns=ns_a), log_dir,
                               role))
        for i in range(robots):
            b = i in on_b
            procs.append(spawn(swarm("agent", *sc, "--id", str(i), "--connect",
                                     ep_b if b else ep_a, *sec, ns=ns_b if b else ns_a),
                               log_dir, f"agent-{i}"))
        out, _ = watcher.communicate(timeout=timeout_s + 60)
        if watcher.returncode != 0 or not out.strip():
            raise RuntimeError(f"watcher failed: "
                               f"{(log_dir / 'watcher.log').read_text()[-1500:]}")
        return json.loads(out)
    finally:
        stop_all(procs)


# --- the watcher ----------------------------------------------------------------------------

def watch_swarm(scenario: str, connect: str, prefix: str = "swarm", secure: str | None = None,
                timeout_s: float = 120.0, robots: int | None = None,
                hold_after_s: float = 0.0, on_ready=None) -> dict:
    """Follow a swarm from outside (the launcher's bookkeeping) until it has converged or
    ``timeout_s`` passed; its summary, plus ``wall_s`` and ``clock_offset_ms``."""
    sys.path.insert(0, str(ROOT))
    from swarm.launch.launcher import _clock_report, _Monitor
    from swarm.mission.faults import FaultPlan
    from swarm.mission.scenario import load_scenario
    from swarm.net.host import open_clocked
    from swarm.net.security import KeyDir
    from swarm.wire import keys

    sc = load_scenario(scenario)
    if robots:
        sc = sc.with_overrides(robots=robots)
    identity = None if secure is None else KeyDir.load(secure).identity("launcher")
    t0 = time.monotonic()
    bus, clock, sync = open_clocked(prefix, [connect], identity)
    try:
        mon = _Monitor(sc)
        mon.clock = clock
        inbox = bus.subscribe_drained(keys.everything(prefix), None, capacity=1 << 17)
        if on_ready is not None:
            on_ready()
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            inbox.drain(mon.on_message)
            with mon.lock:
                if mon.builder is not None and mon.builder.converged():
                    break
            time.sleep(0.2)
        time.sleep(hold_after_s)
        inbox.drain(mon.on_message)
        with mon.lock:
            s = mon.builder.summary() if mon.builder is not None else {"converged": False}
            s["clock"] = _clock_report(mon.robots, FaultPlan())
            s["robots_seen"] = sorted(mon.robots)
    finally:
        sync.stop()
        bus.close()
    s["wall_s"] = round(time.monotonic() - t0, 2)
    s["watcher_clock_offset_ms"] = clock.offset_ns * 1e-6
    return s


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("watch")
    w.add_argument("scenario")
    w.add_argument("--connect", required=True)
    w.add_argument("--prefix", default="swarm")
    w.add_argument("--secure")
    w.add_argument("--timeout", type=float, default=120.0)
    w.add_argument("-n", "--robots", type=int)
    a = ap.parse_args()
    s = watch_swarm(a.scenario, a.connect, a.prefix, a.secure, a.timeout, a.robots,
                    on_ready=lambda: print("watching", file=sys.stderr, flush=True))
    print(json.dumps(s))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    main()
