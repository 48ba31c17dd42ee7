"""Fault injection for ``swarm launch``: parsing and the timed schedule.

Network faults (latency, jitter, loss) are applied by each agent to the state
messages it publishes; process faults (drop, freeze, stall: stop a robot for a
while and let it go on, kill the observer or the hub) are carried out by the
launcher at their time; a CPU load (``--cpu-load``: busy processes beside the
robots) lasts the whole run.  Every fault is published as an event
(``{prefix}/event/fault``) and so recorded.  A clock skew
(``--clock-skew``) makes chosen robots' wall clocks wrong from their start: the
swarm's clock must undo it (docs/security.md, "One clock").
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

__all__ = ["NetFault", "TimedFault", "FaultPlan", "parse_fault_args", "FaultError",
           "MAX_CPU_LOAD"]


class FaultError(ValueError):
    """A fault option that cannot be understood (one line)."""


@dataclass(frozen=True)
class NetFault:
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0

    def agent_args(self) -> list[str]:
        out: list[str] = []
        if self.latency_ms or self.jitter_ms:
            out += ["--latency", f"{self.latency_ms}:{self.jitter_ms}"]
        if self.loss:
            out += ["--loss", str(self.loss)]
        return out

    def describe(self) -> str:
        parts = []
        if self.latency_ms or self.jitter_ms:
            parts.append(f"latency {self.latency_ms:g}+-{self.jitter_ms:g} ms")
        if self.loss:
            parts.append(f"loss {self.loss:.0%}")
        return ", ".join(parts) or "none"


#: The words of a fault's description where they are not its action's name.
_VERBS = {"stall-robot": "stall", "resume-robot": "resume"}

#: The most busy processes ``--cpu-load`` starts.
MAX_CPU_LOAD = 64


@dataclass(frozen=True, order=True)
class TimedFault:
    t_s: float
    action: str  # "drop", "freeze", "stall-robot", "resume-robot", "kill-observer", ...
    target: int = -1  # robot id for drop/freeze/stall-robot/resume-robot

    def describe(self) -> str:
        who = f" robot {self.target}" if self.target >= 0 else ""
        return f"{_VERBS.get(self.action, self.action)}{who} at {self.t_s:g} s"


@dataclass
class FaultPlan:
    default_net: NetFault = field(default_factory=NetFault)
    per_robot: dict[int, NetFault] = field(default_factory=dict)
    timed: list[TimedFault] = field(default_factory=list)
    clock_skew: dict[int, float] = field(default_factory=dict)  # robot id -> ms
    cpu_load: int = 0  # busy processes the launcher runs beside the robots (--cpu-load)

    def skew_for(self, rid: int) -> float:
        """The injected error of robot ``rid``'s wall clock, ms (0: none)."""
        return self.clock_skew.get(rid, 0.0)

    def net_for(self, rid: int) -> NetFault:
        return self.per_robot.get(rid, self.default_net)

    def net_descriptions(self) -> list[str]:
        """One line per network fault (what the run announces as "net-fault" events)."""
        out = []
        if self.default_net != NetFault():
            out.append(f"all robots: {self.default_net.describe()}")
        for rid, nf in sorted(self.per_robot.items()):
            out.append(f"robot {rid}: {nf.describe()}")
        for rid, ms in sorted(self.clock_skew.items()):
            out.append(f"robot {rid}: clock skew {ms:+g} ms")
        return out

    def start_events(self) -> list[tuple[str, str]]:
        """(event kind, text) of the faults a run announces at its start: the network
        faults and clock skews ("net-fault"), then the CPU load ("cpu-load")."""
        out = [("net-fault", text) for text in self.net_descriptions()]
        if self.cpu_load:
            k = self.cpu_load
            out.append(("cpu-load", f"cpu-load: {k} busy process{'' if k == 1 else 'es'}"))
        return out

    def describe(self) -> list[str]:
        """Every fault of the plan, one line each (those of the start first, then by
        time)."""
        return [text for _, text in self.start_events()] + \
            [f.describe() for f in sorted(self.timed)]

    @property
    def dropped_ids(self) -> list[int]:
        return sorted({f.target for f in self.timed if f.action == "drop"})


def _num(text: str, what: str, lo: float = 0.0, hi: float = math.inf) -> float:
    try:
        v = float(text)
    except ValueError:
        raise FaultError(f"{what}: expected a number, got {text!r}") from None
    if not (lo <= v <= hi) or not math.isfinite(v):
        raise FaultError(f"{what}: must be in [{lo:g}, {hi:g}], got {text!r}")
    return v


def _latency(text: str, what: str) -> tuple[float, float]:
    lat, _, jit = text.partition(":")
    return _num(lat, what, 0, 60000), _num(jit or "0", what, 0, 60000)


def _robot(text: str, n: int, what: str) -> int:
    if not text.isdigit() or int(text) >= n:
        raise FaultError(f"{what}: robot id must be in 0..{n - 1}, got {text!r}")
    return int(text)


def parse_fault_args(
    n: int,
    seed: int,
    latency: str | None = None,
    loss: str | None = None,
    faults: list[str] | None = None,
    drops: list[str] | None = None,
    freezes: list[str] | None = None,
    kill_observer: list[str] | None = None,
    kill_hub: list[str] | None = None,
    clock_skew: list[str] | None = None,
    stalls: list[str] | None = None,
    cpu_load: str | None = None,
) -> FaultPlan:
    """Turn the launch options into a FaultPlan (raises FaultError, one line).

    ``clock_skew``: ``ID:MS`` (robot ID's wall clock is MS ms off, negative: behind) or
    ``random:K:MS`` (K robots drawn from the seed, their skews alternating +MS and -MS in
    the order drawn, so that both signs are there).

    ``stalls``: ``ID@T:DUR``, robot ID's process stopped at T for DUR s (SIGSTOP, then
    SIGCONT): a "stall-robot" fault at T and a "resume-robot" one at T + DUR.  A stalled
    robot comes back, so it does not count against the robots that must stay.
    ``cpu_load``: K busy processes (0..:data:`MAX_CPU_LOAD`) for the whole run."""
    plan = FaultPlan()
    lat, jit = _latency(latency, "--latency") if latency else (0.0, 0.0)
    los = _num(loss, "--loss", 0, 1) if loss else 0.0
    plan.default_net = NetFault(lat, jit, los)
    for spec in faults or []:
        m = re.fullmatch(r"(\d+):(.+)", spec)
        if not m:
            raise FaultError(f"--fault must be ID:latency=MS[:JITTER],loss=P (got {spec!r})")
        rid = _robot(m.group(1), n, "--fault")
        vals = {"latency": (plan.default_net.latency_ms, plan.default_net.jitter_ms),
                "loss": plan.default_net.loss}
        for item in m.group(2).split(","):
            k, _, v = item.partition("=")
            if k == "latency":
                vals["latency"] = _latency(v, "--fault latency")
            elif k == "loss":
                vals["loss"] = _num(v, "--fault loss", 0, 1)
            else:
                raise FaultError(f"--fault: unknown setting {k!r} (latency, loss)")
        plan.per_robot[rid] = NetFault(vals["latency"][0], vals["latency"][1], vals["loss"])
    rng = np.random.default_rng([seed, 5])
    for spec in drops or []:
        who, at, t = spec.partition("@")
        if not at:
            raise FaultError(f"--drop must be ID@T or random:K@T (got {spec!r})")
        ts = _num(t, "--drop time")
        if who.startswith("random:"):
            k = int(_num(who[7:], "--drop random:K", 1, n - 3))
            already = {f.target for f in plan.timed if f.action == "drop"}
            pool = [i for i in range(n) if i not in already]
            for rid in sorted(rng.choice(pool, size=k, replace=False).tolist()):
                plan.timed.append(TimedFault(ts, "drop", int(rid)))
        else:
            plan.timed.append(TimedFault(ts, "drop", _robot(who, n, "--drop")))
    for spec in freezes or []:
        who, at, t = spec.partition("@")
        if not at:
            raise FaultError(f"--freeze must be ID@T (got {spec!r})")
        plan.timed.append(TimedFault(_num(t, "--freeze time"), "freeze",
                                     _robot(who, n, "--freeze")))
    for name, specs in (("observer", kill_observer), ("hub", kill_hub)):
        for spec in specs or []:
            t, _, down = spec.partition(":")
            ts = _num(t, f"--kill-{name} time")
            plan.timed.append(TimedFault(ts, f"kill-{name}"))
            if down:
                plan.timed.append(TimedFault(ts + _num(down, f"--kill-{name} DOWN", 0),
                                             f"restart-{name}"))
    skew_rng = np.random.default_rng([seed, 11])
    for spec in clock_skew or []:
        m = re.fullmatch(r"random:(\d+):(.+)|(\d+):(.+)", spec)
        if not m:
            raise FaultError(f"--clock-skew must be ID:MS or random:K:MS (got {spec!r})")
        if m.group(1) is not None:
            k = int(m.group(1))
            ms = _num(m.group(2), "--clock-skew MS", 0, 60000)
            pool = [i for i in range(n) if i not in plan.clock_skew]
            if not 1 <= k <= len(pool):
                raise FaultError(f"--clock-skew random:K: K must be in 1..{len(pool)}, got {k}")
            for j, rid in enumerate(skew_rng.choice(pool, size=k, replace=False).tolist()):
                plan.clock_skew[int(rid)] = ms if j % 2 == 0 else -ms
        else:
            plan.clock_skew[_robot(m.group(3), n, "--clock-skew")] = _num(
                m.group(4), "--clock-skew MS", -60000, 60000)
    _stalls(plan, stalls or [], n)
    if cpu_load is not None:
        if not cpu_load.strip().isdigit() or int(cpu_load) > MAX_CPU_LOAD:
            raise FaultError(f"--cpu-load: must be a whole number in 0..{MAX_CPU_LOAD}, "
                             f"got {cpu_load!r}")
        plan.cpu_load = int(cpu_load)
    alive = n - len({f.target for f in plan.timed if f.action in ("drop", "freeze")})
    if alive < 3:
        raise FaultError(f"dropping and freezing leaves {alive} robots; at least 3 must stay")
    plan.timed.sort()
    return plan


def _stalls(plan: FaultPlan, specs: list[str], n: int) -> None:
    """Add the ``--stall ID@T:DUR`` faults to ``plan`` (after its freezes: a stall's
    SIGCONT would let a frozen robot go on, so a robot frozen before its stall ends is
    refused, and so are two stalls of one robot that overlap)."""
    spans: dict[int, list[tuple[float, float, str]]] = {}
    for spec in specs:
        m = re.fullmatch(r"([^@]*)@([^:]*):(.*)", spec)
        if not m:
            raise FaultError(f"--stall must be ID@T:DUR (got {spec!r})")
        rid = _robot(m.group(1), n, "--stall")
        t = _num(m.group(2), "--stall time")
        dur = _num(m.group(3), "--stall DUR")
        if dur <= 0:
            raise FaultError(f"--stall DUR: must be > 0 s, got {m.group(3)!r}")
        for t1, end1, other in spans.get(rid, []):
            if t < end1 and t1 < t + dur:
                raise FaultError(f"--stall: two stalls of robot {rid} overlap "
                                 f"({other} and {spec})")
        for f in plan.timed:
            if f.action == "freeze" and f.target == rid and f.t_s <= t + dur:
                raise FaultError(f"--stall {spec}: robot {rid} is frozen at {f.t_s:g} s, "
                                 f"before its stall ends")
        spans.setdefault(rid, []).append((t, t + dur, spec))
        plan.timed.append(TimedFault(t, "stall-robot", rid))
        plan.timed.append(TimedFault(t + dur, "resume-robot", rid))
