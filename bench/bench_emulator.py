"""Emulator benchmarks: latency, achieved rates, tick punctuality, RSS and CPU per agent.

    python bench/bench_emulator.py                 # the default set below
    python bench/bench_emulator.py --only cpu      # CPU per tick of a robot, N = 20, 20 Hz
    python bench/bench_emulator.py --only profile  # where that CPU goes: by thread and by
                                                   # function (swarm/net/profile.py)
    python bench/bench_emulator.py --only scale    # just the N scan at 10 Hz
    python bench/bench_emulator.py --only twin     # twin vs emulator, time to converge
                                                   # (--repeat K launches each, default 3)
    python bench/bench_emulator.py --only secure   # plain vs --secure, N = 20, 20 Hz, in
                                                   # turns (--repeat K pairs): latency,
                                                   # CPU, start-up
    python bench/bench_emulator.py --only clock    # the offsets the robots estimate under
                                                   # load, with --clock-skew random:5:300

Each row is a real ``swarm launch`` (hub, observer, supervisor, recorder off, N agent
processes) run for a fixed window without stopping at convergence.  Figures:

- one-way network latency robot -> observer and observer -> robot (receive time minus
  the sender's wall clock, medians and p99 of what the observer and the latency probes,
  robots 0, 5, 10, ..., measured), and their sum: the latency of the robot -> observer
  -> robot path without the observer's wait for its next tick;
- achieved rate (min / median / max over robots) and the fraction of ticks within 10 %
  of their period (target >= 95 %);
- RSS per agent (VmRSS, median and max) and CPU per agent (utime + stime over the
  window), read from /proc by PID;
- the whole machine over the window from /proc/stat: busy % of both cores, and steal %,
  the time the hypervisor gave our virtual CPUs to another guest (a noisy neighbour:
  latency figures from a run with steal above a few % are not comparable).

The machine is shared: compare rows of one run, not runs of different days.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from swarm.launch.launcher import LaunchOptions, run_launch  # noqa: E402
from swarm.mission.scenario import load_scenario  # noqa: E402
from swarm.sim.twin import run_twin  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / TICK
    except OSError:
        return float("nan")


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def _cpu_times() -> list[int]:
    """The machine's cpu line of /proc/stat: user nice system idle iowait irq softirq
    steal (in clock ticks)."""
    return [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]


IO_NICE: list[str] = []  # --io-nice N for the agents, when given on the command line


def emulate(n: int, rate: float, window_s: float, scope: str, seed: int = 1,
            estimator: str = "observer", scenario: str = "paper-20-robots",
            secure: str | None = None, faults=None) -> dict:
    sc = load_scenario(scenario).with_overrides(
        robots=n, seed=seed, rate_hz=(rate, rate) if rate else None,
        duration_s=window_s + 5.0, estimator=estimator)
    args = [scenario, "-n", str(n), "--seed", str(seed),
            "--duration", str(window_s + 5.0), "--estimator", estimator]
    if rate:
        args += ["--rate", f"{rate}:{rate}"]
    samples: dict = {"cpu0": None, "cpu1": None, "t0": 0.0, "t1": 0.0, "rss": [],
                     "stat0": None, "stat1": None, "seq0": {}, "seq1": {}, "startup": None,
                     "clock_err": []}
    t_call = time.monotonic()

    def seqs(launcher) -> dict[int, int]:
        """Each agent's latest tick (its state's seq), by PID."""
        mon = launcher.monitor
        with mon.lock:
            return {m["pid"]: m["seq"] for m in mon.robots.values() if "pid" in m}

    def sampler(launcher, elapsed: float) -> None:
        if samples["startup"] is None:  # the first call: the run has just started
            samples["startup"] = time.monotonic() - t_call - elapsed
        if elapsed >= 3.0 and faults is not None:  # each robot's offset against its skew
            mon = launcher.monitor
            with mon.lock:
                samples["clock_err"] += [abs(m["clock_offset_ms"] + faults.skew_for(m["id"]))
                                         for m in mon.robots.values()
                                         if "clock_offset_ms" in m]
        pids = launcher.agent_pids()
        if samples["cpu0"] is None and elapsed >= 3.0:  # after start-up transients
            samples["cpu0"] = {p: _cpu_s(p) for p in pids}
            samples["seq0"] = seqs(launcher)
            samples["t0"] = time.monotonic()
            samples["stat0"] = _cpu_times()
        elif samples["cpu0"] is not None and elapsed <= window_s + 3.0:
            samples["cpu1"] = {p: _cpu_s(p) for p in pids}
            samples["seq1"] = seqs(launcher)
            samples["t1"] = time.monotonic()
            samples["rss"] = [_rss_mb(p) for p in pids]
            samples["stat1"] = _cpu_times()

    from swarm.mission.faults import FaultPlan

    opts = LaunchOptions(scenario=sc, scenario_args=args, headless=True,
                         stop_when_converged=False, sampler=sampler,
                         extra_agent_args=["--scope", scope, *IO_NICE], secure=secure,
                         faults=faults or FaultPlan())
    from rich.console import Console

    s = run_launch(opts, console=Console(file=open(os.devnull, "w")))  # noqa: SIM115
    span = max(1e-9, samples["t1"] - samples["t0"])
    c0, c1 = samples["cpu0"] or {}, samples["cpu1"] or {}  # empty if the run ended early
    cpu = [(c1[p] - c0[p]) / span for p in c0 if p in c1]
    s["cpu_per_agent"] = float(np.median(cpu)) if cpu else float("nan")
    # CPU per tick: all of a robot process's threads (utime + stime of the process) over
    # the window, divided by the ticks it made in that window
    q0, q1 = samples["seq0"], samples["seq1"]
    per_tick = [(c1[p] - c0[p]) / (q1[p] - q0[p]) * 1e3 for p in c0
                if p in c1 and p in q0 and p in q1 and q1[p] > q0[p]]
    s["cpu_ms_per_tick"] = float(np.median(per_tick)) if per_tick else float("nan")
    s["cpu_agents_total"] = float(np.sum(cpu)) if cpu else float("nan")
    s["rss_mb"] = samples["rss"]
    s["startup_s"] = samples["startup"] if samples["startup"] is not None else float("nan")
    s["clock_err_ms"] = samples["clock_err"]
    # the machine's whole load over the window, and the time the hypervisor gave our
    # virtual CPUs to someone else (steal): a noisy neighbour shows up here
    a, b = samples["stat0"], samples["stat1"]
    if a and b:
        d = [y - x for x, y in zip(a, b, strict=True)]
        total = max(1, sum(d))
        s["machine_busy"] = 1.0 - (d[3] + d[4]) / total
        s["steal"] = d[7] / total
    else:
        s["machine_busy"] = s["steal"] = float("nan")
    return s


def _lat(s: dict, key: str, q: str) -> float:
    v = (s.get("net_latency_ms") or {}).get(key)
    return float("nan") if v is None else float(v[q])


def row(label: str, s: dict) -> str:
    r = s.get("achieved_rate_hz") or {}
    rss = [v for v in s["rss_mb"] if v == v]  # NaN: read after the process ended
    rss_med = float(np.median(rss)) if rss else float("nan")
    rss_max = max(rss) if rss else float("nan")
    up, down = _lat(s, "robot_to_observer", "median"), _lat(s, "observer_to_robot", "median")
    up99, down99 = _lat(s, "robot_to_observer", "p99"), _lat(s, "observer_to_robot", "p99")
    return (f"{label:22} {s['processes']:>5} {r.get('min', 0):>6.1f} {r.get('median', 0):>6.1f} "
            f"{r.get('max', 0):>6.1f} {100 * (s.get('ticks_on_time') or 0):>6.1f} "
            f"{up:>6.2f} {down:>6.2f} {up + down:>6.2f} {up99 + down99:>7.2f} "
            f"{rss_med:>6.1f} {rss_max:>6.1f} "
            f"{100 * s['cpu_per_agent']:>6.1f} {s['cpu_ms_per_tick']:>6.2f} "
            f"{s['cpu_agents_total']:>6.2f} "
            f"{s.get('missed_ticks', 0):>6} {100 * s['machine_busy']:>5.0f} "
            f"{100 * s['steal']:>5.1f}"
            + ("" if s.get("stopped_because") == "duration" else
               f"  (stopped: {s.get('stopped_because')})"))


HEAD = (f"{'run':22} {'procs':>5} {'r_min':>6} {'r_med':>6} {'r_max':>6} {'ontime%':>6} "
        f"{'r->o':>6} {'o->r':>6} {'r-o-r':>6} {'p99sum':>7} {'rssMB':>6} {'rssMx':>6} "
        f"{'cpu%':>6} {'ms/tk':>6} {'cores':>6} {'missed':>6} {'busy%':>5} {'steal':>5}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", choices=("latency", "cpu", "profile", "scale", "twin", "secure",
                                       "clock"))
    ap.add_argument("--window", type=float, default=20.0, help="seconds measured per run")
    ap.add_argument("--scan", type=int, nargs="+", default=[20, 50, 75, 100])
    ap.add_argument("--repeat", type=int, default=3, metavar="K",
                    help="launches per scenario and seed for --only twin (default 3): a "
                         "launch's robots start in phases of their own, so one run is a "
                         "draw; the twin is deterministic")
    ap.add_argument("--io-nice", type=int, metavar="N",
                    help="the agents' --io-nice (default: theirs, 5; 0 compares without)")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error("--repeat needs an integer >= 1")
    if args.io_nice is not None:
        IO_NICE[:] = ["--io-nice", str(args.io_nice)]
    if args.only in (None, "latency"):
        print("latency and rates (ms; cpu% of one core per agent; ms/tk: an agent's CPU per "
              "tick, all its threads, median over agents; cores: all agents)")
        print(HEAD)
        print(row("N=20 20Hz all", emulate(20, 20.0, args.window, "all")), flush=True)
        print(row("N=20 20Hz cells", emulate(20, 20.0, args.window, "cells")), flush=True)
        print(row("N=50 10Hz cells", emulate(50, 10.0, args.window, "cells")), flush=True)
        print()
    if args.only == "cpu":
        print("CPU per tick of a robot process, N = 20 at 20 Hz, cells (target <= 0.6 ms)")
        print(HEAD)
        for k in range(args.repeat):
            print(row(f"N=20 20Hz cells #{k + 1}", emulate(20, 20.0, args.window, "cells")),
                  flush=True)
        print()
    if args.only == "profile":
        profile_rows(args.window)
    if args.only == "secure":
        secure_rows(args.repeat, args.window)
    if args.only == "clock":
        clock_rows(args.repeat, args.window)
    if args.only in (None, "scale"):
        print("largest N at 10 Hz with >= 95 % of ticks within 10 % of the period")
        print(HEAD)
        best = 0
        for n in args.scan:
            s = emulate(n, 10.0, args.window, "cells")
            print(row(f"N={n} 10Hz cells", s), flush=True)
            if (s.get("ticks_on_time") or 0) >= 0.95 and s["processes"] == n:
                best = n
        print(f"largest N holding the target: {best}\n")
    if args.only in (None, "twin"):
        print("time to converge, twin vs emulator, same scenario and seed "
              f"(emulator: {args.repeat} launches each; ratio: their median / twin)")
        print(f"{'scenario':18} {'seed':>4} {'twin s':>7} {'emu med':>7} {'emu min':>7} "
              f"{'emu max':>7} {'ratio':>6} {'max r':>6}")
        from rich.console import Console

        for name in ("paper-4-robots", "paper-20-robots"):
            for seed in (1, 2):
                sc = load_scenario(name).with_overrides(seed=seed)
                tw = run_twin(sc).summary["time_to_converge_s"]
                ems = []
                for _ in range(args.repeat):
                    opts = LaunchOptions(scenario=sc, scenario_args=[name, "--seed", str(seed)],
                                         headless=True)
                    em = run_launch(opts, console=Console(file=open(os.devnull, "w")))  # noqa: SIM115
                    ems.append(em["time_to_converge_s"] or float("nan"))  # nan: not converged
                med = float(np.median(ems))
                tw = tw or float("nan")
                print(f"{name:18} {seed:>4} {tw:>7.2f} {med:>7.2f} {min(ems):>7.2f} "
                      f"{max(ems):>7.2f} {med / tw:>6.2f} {max(ems) / tw:>6.2f}", flush=True)

def profile_rows(window: float) -> None:
    """One launch of N = 20 at 20 Hz with every agent profiling itself
    (swarm/net/profile.py): each thread's CPU and each measured function's, per control
    tick, summed over the agents and divided by their ticks."""
    import json
    import tempfile

    from swarm.net.profile import PROFILE_ENV

    out = Path(tempfile.mkdtemp(prefix="bench-profile-"))
    os.environ[PROFILE_ENV] = str(out)
    try:
        s = emulate(20, 20.0, window, "cells")
    finally:
        del os.environ[PROFILE_ENV]
    docs = [json.loads(f.read_text()) for f in sorted(out.glob("*.json"))]
    if not docs:
        print("no agent wrote a profile")
        return
    ticks = sum(d["functions"]["RobotNode.step"][1] for d in docs)
    hz = docs[0]["clock_ticks_per_s"]
    main_ms = sum(d["main_thread_ns"] for d in docs) * 1e-6
    threads: dict[str, float] = {}
    for d in docs:
        for name, t in d["threads"].items():
            threads[name] = threads.get(name, 0.0) + t * 1e3 / hz
    print(f"where a robot's CPU goes, per control tick: N = 20 at 20 Hz, cells, "
          f"{len(docs)} agents, {ticks} ticks; the bench's own figure: "
          f"{s['cpu_ms_per_tick']:.2f} ms a tick (machine busy "
          f"{100 * s['machine_busy']:.0f} %, steal {100 * s['steal']:.1f} %)")
    print(f"  {'thread':28} {'ms/tick':>8}")
    labels = {"main": "main (the control loop)", "python": "other Python threads"}
    for name, ms in sorted(threads.items(), key=lambda kv: -kv[1]):
        print(f"  {labels.get(name, 'Zenoh ' + name):28} {ms / ticks:8.3f}")
    print(f"  {'all threads':28} {sum(threads.values()) / ticks:8.3f}")
    print(f"  {'function (inclusive)':28} {'us/tick':>8} {'calls/tick':>10} {'of main':>8}")
    funcs: dict[str, list[int]] = {}
    for d in docs:
        for name, (ns, calls) in d["functions"].items():
            f = funcs.setdefault(name, [0, 0])
            f[0] += ns
            f[1] += calls
    for name, (ns, calls) in sorted(funcs.items(), key=lambda kv: -kv[1][0]):
        print(f"  {name:28} {ns * 1e-3 / ticks:8.1f} {calls / ticks:10.2f} "
              f"{100 * ns * 1e-6 / main_ms:7.1f}%")
    print()


def _keys(n: int) -> str:
    import tempfile

    from swarm.net.security import create_key_dir

    d = Path(tempfile.mkdtemp(prefix="bench-keys-")) / "keys"
    return str(create_key_dir(d, robots=n).path)


def secure_rows(repeat: int, window: float) -> None:
    """Plain and secure launches of N = 20 at 20 Hz, in turns (the machine is noisy: each
    pair is compared, then the pairs summed up)."""
    keys = _keys(20)
    print("plain vs --secure (mutual TLS + access control), N = 20, 20 Hz, cells; r-o-r: "
          "latency robot -> observer -> robot, ms; start: launch to the run's start, s")
    print(HEAD + f" {'start':>6}")
    d_lat, d_cpu, d_start = [], [], []
    for k in range(repeat):
        pair = {}
        for mode in ("plain", "secure"):
            s = emulate(20, 20.0, window, "cells", secure=keys if mode == "secure" else None)
            pair[mode] = s
            print(row(f"{mode} #{k + 1}", s) + f" {s['startup_s']:>6.2f}", flush=True)
        p, q = pair["plain"], pair["secure"]
        lat = [sum(_lat(x, key, "median") for key in ("robot_to_observer", "observer_to_robot"))
               for x in (p, q)]
        d_lat.append(lat[1] - lat[0])
        d_cpu.append(q["cpu_per_agent"] / p["cpu_per_agent"] - 1.0)
        d_start.append(q["startup_s"] - p["startup_s"])
        print(f"  pair {k + 1}: r-o-r {lat[0]:.2f} -> {lat[1]:.2f} ms ({d_lat[-1]:+.2f}), "
              f"cpu {100 * d_cpu[-1]:+.1f} %, start-up {d_start[-1]:+.2f} s", flush=True)
    print(f"secure - plain over {repeat} pairs: r-o-r median {np.median(d_lat):+.2f} ms "
          f"(min {min(d_lat):+.2f}, max {max(d_lat):+.2f}; target <= +0.3), cpu per robot "
          f"{100 * np.median(d_cpu):+.1f} % (min {100 * min(d_cpu):+.1f}, max "
          f"{100 * max(d_cpu):+.1f}; target <= +10 %), start-up {np.median(d_start):+.2f} s "
          f"(min {min(d_start):+.2f}, max {max(d_start):+.2f}; target <= +1 s)\n")


def clock_rows(repeat: int, window: float) -> None:
    """The offsets robots estimate under the load of N = 20 at 20 Hz, five of them with
    their wall clocks 300 ms ahead or behind: |offset + skew| of every robot, sampled
    about 4 times a second after the first 3 s."""
    from swarm.mission.faults import parse_fault_args

    print("clock offset error |estimate + injected skew|, N = 20, 20 Hz, secure, "
          "--clock-skew random:5:300 (ms; target within 1)")
    keys = _keys(20)
    for k in range(repeat):
        plan = parse_fault_args(20, 1 + k, clock_skew=["random:5:300"])
        s = emulate(20, 20.0, window, "cells", seed=1 + k, secure=keys, faults=plan)
        e = np.asarray(s["clock_err_ms"])
        c = s.get("clock") or {}
        print(f"run {k + 1} (seed {1 + k}): {e.size} samples, median {np.median(e):.3f}, "
              f"p95 {np.percentile(e, 95):.3f}, max {e.max():.3f}; best round trips median "
              f"{c.get('rtt_ms_median')} ms; machine busy {100 * s['machine_busy']:.0f} %, "
              f"steal {100 * s['steal']:.1f} %", flush=True)
    print()


if __name__ == "__main__":
    main()
